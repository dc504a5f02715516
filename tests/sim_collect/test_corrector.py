"""The scripted on-policy corrector: it takes over a stuck policy, guides the plug back, and releases."""

from __future__ import annotations

import numpy as np
import pytest

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.corrector import Corrector, CorrectorConfig, make_corrector
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.tasks import get_task


class Constant:
    """A stand-in agent that always proposes the same action (and counts its calls)."""

    def __init__(self, action, name: str = "const") -> None:
        self.action, self.name, self.calls = np.asarray(action, np.float32), name, 0

    def reset(self, rng, info) -> None:
        self.calls = 0

    def act(self, obs, info):
        self.calls += 1
        return self.action, ActionSource.AGENT


def run(env, policy, *, options, steps: int, seed: int = 0):
    obs, info = env.reset(seed=seed, options=options)
    policy.reset(np.random.default_rng(seed), info)
    sources, phases = [], []
    for _ in range(steps):
        a, src = policy.act(obs, info)
        assert a.dtype == np.float32 and a.shape == (4,) and np.all(np.abs(a) <= 1.0)
        sources.append(src)
        phases.append(getattr(policy, "phase", ""))
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break
    return sources, phases, info


def spans(sources) -> list[tuple[ActionSource, int]]:
    out: list[list] = []
    for s in sources:
        if out and out[-1][0] is s:
            out[-1][1] += 1
        else:
            out.append([s, 1])
    return [tuple(x) for x in out]


@pytest.mark.parametrize("name", ["nist-usb", "nist-dsub", "nist-waterproof"])
def test_takes_over_a_jam_and_releases_above_the_hole(name: str) -> None:
    """Pushing straight down 1.5 mm off the hole jams; the corrector lifts, re-aligns, hands back, and the
    same straight-down agent then inserts."""
    env = InsertionEnv(name)
    agent = Constant([0.0, 0.0, -0.8, 0.0])
    policy = make_corrector(agent, env.spec_task)
    sources, _, info = run(env, policy, options={"offset": (0.0015, 0.0, 0.0, 0.0)}, steps=200)
    assert info["success"], spans(sources)
    s = spans(sources)
    assert [k for k, _ in s] == [ActionSource.AGENT, ActionSource.CORRECTION, ActionSource.AGENT]
    assert policy.takeovers == 1 and policy.reason == "jammed" and not policy.active
    assert s[1][1] == policy.corrected_steps and s[1][1] < 60
    assert agent.calls == len(sources)  # the agent proposed every step, also while overridden


def test_no_progress_takes_over_a_hovering_policy() -> None:
    env = InsertionEnv("nist-usb")
    policy = make_corrector(Constant([0.0, 0.0, 0.0, 0.0]), env.spec_task, stall_steps=20)
    sources, _, info = run(env, policy, options={"offset": (0.0015, -0.001, 0.0, 0.0)}, steps=80)
    assert ActionSource.CORRECTION in sources and policy.reason == "no_progress"
    first = sources.index(ActionSource.CORRECTION)
    assert first == 20  # stall_steps + 1 readings without progress
    assert ActionSource.AGENT in sources[first:]  # it hands back
    assert abs(info["hole_rel"][0] - info["state"][0]) < 0.001  # ... above the hole


def test_plug_behind_the_side_wall_is_brought_back() -> None:
    """Beside the small HDMI block, below the mouth: lift above it, come back over the hole, release."""
    spec = get_task("hdmi-moving").replace(motion=None, nominal_height=0.005, workspace_xy=0.06,
                                           max_lin_speed=0.02, max_target_gap=0.005)
    env = InsertionEnv(spec)
    agent = Constant([0.0, 0.0, -0.6, 0.0])
    policy = make_corrector(agent, spec)
    sources, phases, info = run(env, policy, options={"offset": (0.0, 0.035, 0.0, 0.0)}, steps=400)
    assert policy.takeovers >= 1 and policy.reason == "beside_wall"
    assert info["success"], spans(sources)
    first = sources.index(ActionSource.CORRECTION)
    assert "lift" in phases[first:] and "move" in phases[first:]


def test_moving_socket_corrections_follow_it() -> None:
    env = InsertionEnv("nist-usb", condition="moving")
    policy = make_corrector(Constant([0.0, 0.0, -0.8, 0.0]), env.spec_task)
    sources, _, info = run(env, policy, options={"offset": (0.0015, 0.0, 0.0, 0.0)}, steps=200, seed=3)
    assert ActionSource.CORRECTION in sources and info["success"]


def test_key_lock_jam_is_corrected_and_released() -> None:
    """The key pushed straight down 3 mm off the keyway jams; the corrector re-aligns it and hands back."""
    env = InsertionEnv("key-lock")
    agent = Constant([0.0, 0.0, -0.8, 0.0])
    policy = make_corrector(agent, env.spec_task)
    sources, _, info = run(env, policy, options={"offset": (0.003, 0.0, 0.0, 0.0)}, steps=300)
    assert info["success"] and policy.reason == "jammed" and not policy.active
    assert [k for k, _ in spans(sources)] == [ActionSource.AGENT, ActionSource.CORRECTION, ActionSource.AGENT]


def test_circling_hdmi_socket_is_followed_and_released() -> None:
    """The HDMI socket moves on its circle: the corrector feeds its velocity forward, so it catches up,
    releases over the hole, and the straight-down agent inserts into the moving socket."""
    env = InsertionEnv("hdmi-moving", "pose-ft")
    policy = make_corrector(Constant([0.0, 0.0, -0.8, 0.0]), env.spec_task)
    assert policy.cfg.track
    sources, _, info = run(env, policy, options=None, steps=300, seed=1)
    assert env.task.motion["speed"] > 0.005  # really moving
    assert info["success"] and policy.takeovers >= 1 and not policy.active, spans(sources)
    assert sources[-1] is ActionSource.AGENT


def test_corrections_are_logged_as_correction_steps(tmp_path) -> None:
    from shield_data.logs import read_episode

    env = InsertionEnv("nist-usb")
    policy = make_corrector(Constant([0.0, 0.0, -0.8, 0.0]), env.spec_task)
    res = run_episode(env, policy, seed=0, out_path=tmp_path / "c.mcap", options={"offset": (0.0015, 0, 0, 0)})
    ep = read_episode(tmp_path / "c.mcap")
    counts = ep.source_counts()
    assert res.success and counts["correction"] == policy.corrected_steps > 0 and counts["agent"] > 0
    assert ep.meta["policy"] == "const+corrector"


def test_a_good_policy_is_left_alone() -> None:
    from shield_data.sim_collect.policies import make_scripted_policy

    env = InsertionEnv("nist-dsub")
    policy = make_corrector(make_scripted_policy("scripted", env.spec_task), env.spec_task)
    for seed in range(5):
        sources, _, info = run(env, policy, options=None, steps=200, seed=seed)
        assert info["success"] and ActionSource.CORRECTION not in sources


def test_max_takeovers_and_config_validation() -> None:
    env = InsertionEnv("nist-usb")
    policy = Corrector(Constant([0.0, 0.0, 0.0, 0.0]), CorrectorConfig(stall_steps=5, max_takeovers=1))
    run(env, policy, options={"offset": (0.0015, 0.0, 0.0, 0.0)}, steps=150)
    assert policy.takeovers == 1
    with pytest.raises(ConfigError, match="jam_steps"):
        CorrectorConfig(jam_steps=0)
