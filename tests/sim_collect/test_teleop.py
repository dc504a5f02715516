"""Teleoperation through the device protocol: demos from a scripted device, interventions over an agent,
and the keyboard device's key handling (the viewer itself needs a display and is not tested here)."""

from __future__ import annotations

import numpy as np
import pytest

from shield_data.errors import ConfigError
from shield_data.logs import read_episode
from shield_data.schema import ActionSource
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.teleop import (
    DEFAULT_KEYMAP,
    KEY_PAGE_DOWN,
    KEY_RIGHT,
    KEY_SPACE,
    KeyboardDevice,
    ScriptedDevice,
    TeleopDevice,
    TeleopPolicy,
)

DOWN = (0.0, 0.0, -1.0, 0.0)


def test_scripted_device_teleop_demo_inserts_and_is_logged_as_demo(tmp_path) -> None:
    env = InsertionEnv("nist-usb")
    device = ScriptedDevice([(DOWN, True)] * 60)
    assert isinstance(device, TeleopDevice)
    policy = TeleopPolicy(device)
    res = run_episode(env, policy, seed=0, out_path=tmp_path / "t.mcap", options={"epsilon": (0, 0, 0, 0)})
    assert res.success
    ep = read_episode(tmp_path / "t.mcap")
    assert ep.source_counts() == {"agent": 0, "demo": ep.num_steps, "correction": 0}
    np.testing.assert_array_equal(ep.action[0], np.array(DOWN, np.float32))
    assert ep.meta["policy"] == "teleop"


def test_disengaged_device_holds_still() -> None:
    policy = TeleopPolicy(ScriptedDevice([(DOWN, False)]))
    policy.reset(np.random.default_rng(0), {})
    a, src = policy.act(None, {})
    np.testing.assert_array_equal(a, np.zeros(4, np.float32))
    assert src is ActionSource.DEMO


def test_engaging_overrides_the_agent_and_labels_corrections() -> None:
    env = InsertionEnv("nist-dsub")
    agent = make_scripted_policy("scripted", env.spec_task)
    script = [((0.0, 0.0, 0.0, 0.0), False)] * 3 + [((0.5, 0.0, 0.3, 0.0), True)] * 4  # then idle
    policy = TeleopPolicy(ScriptedDevice(script), agent)
    obs, info = env.reset(seed=1)
    policy.reset(np.random.default_rng(1), info)
    sources, actions = [], []
    for _ in range(12):
        a, src = policy.act(obs, info)
        sources.append(src)
        actions.append(a)
        obs, *_, info = env.step(a)
    assert sources == [ActionSource.DEMO] * 3 + [ActionSource.CORRECTION] * 4 + [ActionSource.DEMO] * 5
    np.testing.assert_array_equal(actions[3], np.array([0.5, 0.0, 0.3, 0.0], np.float32))
    assert policy.engaged_steps == 4 and policy.name == "scripted+teleop"


def test_scripted_device_from_a_function_and_rewinds() -> None:
    dev = ScriptedDevice(lambda k: ((0.1 * k, 0, 0, 0), k % 2 == 0))
    assert dev.read()[1] and not dev.read()[1]
    assert dev.read()[0][0] == pytest.approx(0.2)
    dev.reset()
    assert dev.read()[0][0] == 0.0
    with pytest.raises(ConfigError, match="twist"):
        ScriptedDevice([((1, 2, 3), True)]).read()


def test_keyboard_device_maps_keys_holds_and_toggles() -> None:
    now = [100.0]
    kb = KeyboardDevice(speed=0.5, hold_s=0.25, control_hz=0, clock=lambda: now[0])
    assert kb.read() == (pytest.approx(np.zeros(4)), False)
    kb.on_key(KEY_RIGHT)
    kb.on_key(KEY_PAGE_DOWN)
    twist, engaged = kb.read()
    np.testing.assert_array_equal(twist, [0.5, 0.0, -0.5, 0.0])
    assert not engaged
    now[0] += 0.3  # the press has run out
    np.testing.assert_array_equal(kb.read()[0], np.zeros(4))
    kb.on_key(KEY_SPACE)
    assert kb.read()[1] is True
    kb.on_key(KEY_SPACE)
    assert kb.read()[1] is False
    assert len({axis for axis, _ in DEFAULT_KEYMAP.values()}) == 4
    with pytest.raises(ConfigError):
        KeyboardDevice(speed=0.0)


def test_keyboard_teleop_imports_without_a_display() -> None:
    from shield_data.sim_collect import teleop

    assert callable(teleop.keyboard_teleop)  # mujoco.viewer (GLFW) is imported only when it is opened
