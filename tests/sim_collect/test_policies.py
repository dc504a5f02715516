"""The shipped policies on real MuJoCo: success rates, action sources, and what information they use."""

from __future__ import annotations

import re

import numpy as np
import pytest

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource
from shield_data.sim_collect.collector import episode_seed, run_episode
from shield_data.sim_collect.policies import (
    DemonstratorConfig,
    ScriptedDemonstrator,
    SpiralConfig,
    SpiralSearch,
    is_scripted,
    make_scripted_policy,
)
from shield_data.sim_collect.tasks import get_task

EPISODES = 20
SEED = 11  # a run seed none of the other tests collect with


def success_count(env, policy, episodes: int = EPISODES, seed: int = SEED) -> int:
    return sum(run_episode(env, policy, seed=episode_seed(seed, i), index=i).success for i in range(episodes))


def run_actions(env, policy, seed: int, *, hide: tuple[str, ...] = ()) -> tuple[np.ndarray, bool]:
    """Run one episode by hand, deleting the ``hide`` keys from every info the policy sees."""
    obs, info = env.reset(seed=seed)
    for key in hide:
        del info[key]
    policy.reset(np.random.default_rng([seed, 1]), info)
    actions = []
    while True:
        a, _ = policy.act(obs, info)
        actions.append(a)
        obs, _, term, trunc, info = env.step(a)
        for key in hide:
            del info[key]
        if term or trunc:
            return np.array(actions), bool(info["success"])


def test_make_scripted_policy(task) -> None:
    demo, spiral = make_scripted_policy("scripted", task), make_scripted_policy("spiral", task)
    assert isinstance(demo, ScriptedDemonstrator) and demo.name == "scripted"
    assert demo.cfg.max_lin_speed == task.max_lin_speed
    assert isinstance(spiral, SpiralSearch) and spiral.name == "spiral"
    assert spiral.cfg.control_hz == task.control_hz
    with pytest.raises(ConfigError, match="teleop"):
        make_scripted_policy("teleop", task)


def test_a_spec_overrides_the_tasks_tuning_field_by_field() -> None:
    task = get_task("nist-usb")
    tuned = make_scripted_policy("spiral", task).cfg
    wide = make_scripted_policy("spiral:pitch=0.0007, spiral_speed=0.015,max_radius=0.006,tare=false", task).cfg
    assert (wide.pitch, wide.spiral_speed, wide.max_radius, wide.tare) == (0.0007, 0.015, 0.006, False)
    assert wide.target_force == tuned.target_force == 10.0  # the task's tuning stays where not overridden
    assert wide.max_lin_speed == task.max_lin_speed
    assert make_scripted_policy("spiral:stall_force=none", get_task("nist-dsub")).cfg.stall_force is None
    demo = make_scripted_policy("scripted:settle_steps=5,hole_noise=0.001", task).cfg
    assert demo.settle_steps == 5 and isinstance(demo.settle_steps, int) and demo.hole_noise == 0.001
    assert is_scripted("spiral:pitch=0.001") and not is_scripted("runs/spiral") and not is_scripted("spirals")


def test_a_wider_faster_spiral_reaches_the_corners_the_tuned_one_cannot() -> None:
    """The tuned spiral's reach is bound by the 10 s episode (10 mm/s, restart past 5 mm): at a +-4 mm
    square's corner (5.6 mm out) it times out, where a spec sized to the square inserts."""
    from shield_data.sim_collect.env import InsertionEnv

    task = get_task("nist-usb")
    env = InsertionEnv(task, "pose-ft", robot="floating", sensor_noise=False)
    corner = {"offset": (0.004, 0.004, 0.0, 0.0)}
    tuned = run_episode(env, make_scripted_policy("spiral", task), seed=1, options=corner)
    wide = run_episode(env, make_scripted_policy("spiral:pitch=0.0007,spiral_speed=0.015,max_radius=0.006", task),
                       seed=1, options=corner)
    assert not tuned.success and tuned.steps == task.max_steps
    assert wide.success and wide.steps < task.max_steps


@pytest.mark.parametrize("spec, why", [
    ("spiral:foo=1", "'foo=1': want key=value"), ("spiral:pitch", "want key=value"),
    ("spiral:pitch=wide", "pitch='wide': must be a number"), ("spiral:tare=2", "must be true or false"),
    ("scripted:hover=0.001", "hover is not a scalar field"), ("spiral:max_lin_speed=1", "is the env's"),
    ("spiral:pitch=-0.001", "spiral.pitch=-0.001: must be a positive number"),
])
def test_a_bad_spec_names_its_field(spec: str, why: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(why)):
        make_scripted_policy(spec, get_task("nist-usb"))


def test_scripted_demonstrator_success_rate(make_env) -> None:
    assert success_count(make_env(), make_scripted_policy("scripted", make_env().spec_task)) >= 18


def test_spiral_baseline_success_rate(make_env) -> None:
    assert success_count(make_env(), make_scripted_policy("spiral", make_env().spec_task)) >= 16


def test_spiral_uses_no_privileged_info(make_env, task) -> None:
    """Without ``hole_rel`` the spiral search acts exactly as with it, and still inserts."""
    env = make_env()
    ok = 0
    for i in range(5):
        seed = episode_seed(SEED, i)
        hidden, success = run_actions(env, SpiralSearch(SpiralConfig()), seed, hide=("hole_rel",))
        full, _ = run_actions(env, SpiralSearch(SpiralConfig()), seed)
        np.testing.assert_array_equal(hidden, full)
        ok += success
    assert ok >= 4


def test_demonstrator_is_the_one_that_reads_the_hole(make_env) -> None:
    env = make_env()
    _, info = env.reset(seed=0)
    del info["hole_rel"]
    with pytest.raises(KeyError, match="hole_rel"):
        ScriptedDemonstrator(DemonstratorConfig()).reset(np.random.default_rng(0), info)


@pytest.mark.parametrize("name, source", [("scripted", ActionSource.DEMO), ("spiral", ActionSource.DEMO)])
def test_actions_are_normalised_and_labelled(make_env, task, name, source) -> None:
    env, policy = make_env(), make_scripted_policy(name, task)
    obs, info = env.reset(seed=3)
    policy.reset(np.random.default_rng(3), info)
    for _ in range(30):
        a, src = policy.act(obs, info)
        assert a.dtype == np.float32 and a.shape == (4,) and np.all(np.abs(a) <= 1.0)
        assert src is source
        obs, _, term, trunc, info = env.step(a)
        if term or trunc:
            break


def test_demonstrator_noise_comes_from_the_episode_generator(make_env, task) -> None:
    env = make_env()
    a1, _ = run_actions(env, make_scripted_policy("scripted", task), seed=7)
    a2, _ = run_actions(env, make_scripted_policy("scripted", task), seed=7)
    a3, _ = run_actions(env, make_scripted_policy("scripted", task), seed=8)
    np.testing.assert_array_equal(a1, a2)
    assert a1.shape != a3.shape or not np.array_equal(a1, a3)


def test_spiral_starts_searching_at_contact(make_env, task) -> None:
    """Approach until the tared normal force passes ``contact_force``, then spiral around the contact point."""
    env = make_env()
    env.task.nominal = np.array([0.0015, 0.0, 0.0, 0.0, 0.0, 0.0])  # off the hole: contact on the panel
    obs, info = env.reset(seed=0, options={"epsilon": (0.0, 0.0, 0.0, 0.0)})
    policy = SpiralSearch(SpiralConfig(max_lin_speed=task.max_lin_speed))
    policy.reset(np.random.default_rng(0), info)
    phases = []
    for _ in range(60):
        a, _ = policy.act(obs, info)
        phases.append(policy.phase)
        obs, *_, info = env.step(a)
    first = phases.index("spiral")
    assert phases[:first] == ["approach"] * first and first > 5
    assert np.abs(policy.center).max() < 1e-4  # it touched down straight below the reset pose


def test_spiral_regulates_the_tared_normal_force(make_env) -> None:
    """On the panel, far from the hole, the spiral holds the true press force (F/T minus the rest reading)."""
    env = make_env()
    env.task.nominal = np.array([0.008, 0.0, 0.0, 0.0, 0.0, 0.0])  # beyond the spiral's reach of the hole
    obs, info = env.reset(seed=0, options={"epsilon": (0.0, 0.0, 0.0, 0.0)})
    rest = info["state"][14]
    cfg = SpiralConfig()
    policy = SpiralSearch(cfg)
    policy.reset(np.random.default_rng(0), info)
    pressed = []
    for _ in range(120):
        a, _ = policy.act(obs, info)
        obs, _, term, trunc, info = env.step(a)
        assert not (term or trunc)
        pressed.append(rest - info["state"][14])
    assert policy.phase == "spiral"
    assert abs(np.mean(pressed[40:]) - cfg.target_force) < 0.1


# ---------------------------------------------------------------------------------- the task suite
SUITE = [("nist-usb", "rot45"), ("nist-usb", "moving"), ("nist-dsub", "perturbation"), ("nist-dsub", "rot45"),
         ("nist-dsub", "moving"), ("nist-waterproof", "perturbation"), ("nist-waterproof", "rot45"),
         ("nist-waterproof", "moving"), ("hdmi-moving", "perturbation"), ("key-lock", "perturbation")]


@pytest.mark.parametrize("name, condition", SUITE)
def test_scripted_demonstrator_success_rate_every_task(name: str, condition: str) -> None:
    """>= 95% on every task and condition (20 episodes here; 100 per task in the report)."""
    from shield_data.sim_collect.env import InsertionEnv

    env = InsertionEnv(name, condition=condition)
    assert success_count(env, make_scripted_policy("scripted", env.spec_task)) >= 19


def test_demonstrator_is_human_like_not_an_oracle(task) -> None:
    """It misjudges the hole (noise on its estimate) and jitters, so its actions differ from a perfect
    servo and some episodes need a search on contact."""
    from shield_data.sim_collect.env import InsertionEnv

    env = InsertionEnv("nist-dsub")
    searched = 0
    for i in range(10):
        pol = make_scripted_policy("scripted", env.spec_task)
        obs, info = env.reset(seed=episode_seed(SEED, i))
        pol.reset(np.random.default_rng([i, 1]), info)
        assert np.abs(pol.est - info["hole_rel"]).max() > 0  # a noisy estimate, not the truth
        phases = set()
        while True:
            a, _ = pol.act(obs, info)
            phases.add(pol.phase)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        searched += "search" in phases
    assert searched >= 1


def test_hdmi_demonstrator_is_about_as_fast_as_a_person() -> None:
    """Paper Sec. VI-B: a person takes 1,041 ms on average (the agent 1,093 ms); the stand-in is close."""
    from shield_data.sim_collect.env import InsertionEnv

    env = InsertionEnv("hdmi-moving", "vision-ft")
    pol = make_scripted_policy("scripted", env.spec_task)
    times = [run_episode(env, pol, seed=episode_seed(SEED, i)).insertion_time_s for i in range(10)]
    assert all(t is not None for t in times)
    assert 0.7 < float(np.mean(times)) < 2.0
