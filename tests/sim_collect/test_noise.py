"""Sensor noise: statistics against the configured levels, exact signals when off, seeds, metadata, latency."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from shield_data.errors import ConfigError
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.noise import NoiseProcess, SensorNoise

HZ = 20.0
WHITE_ONLY = dataclasses.replace(SensorNoise(), force_bias_std=0.0, torque_bias_std=0.0, force_drift=0.0,
                                 torque_drift=0.0)
BIAS_ONLY = dataclasses.replace(SensorNoise.none(), force_bias_std=0.3, torque_bias_std=0.007)
NO_YAW = {"epsilon": (0.002, 0.002, 0.001, 0.0)}


def _scripted_actions(seed: int, steps: int = 60) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, 4).astype(np.float32) for _ in range(steps)]


# ------------------------------------------------------------------------------------------- config
@pytest.mark.parametrize("field, value", [("force_std", -0.1), ("pos_std", math.nan), ("torque_drift", math.inf),
                                          ("action_latency", 2), ("action_latency", True)])
def test_sensor_noise_rejects_bad_values(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=f"sensor_noise.{field}"):
        SensorNoise(**{field: value})


def test_defaults_are_on_and_none_is_off() -> None:
    assert SensorNoise().enabled and not SensorNoise.none().enabled
    assert SensorNoise().action_latency == 0  # latency is opt-in
    assert InsertionEnv("nist-usb").sensor_noise == SensorNoise()
    with pytest.raises(ConfigError, match="sensor_noise"):
        InsertionEnv("nist-usb", sensor_noise="on")  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------- statistics
def test_white_noise_matches_the_configured_std() -> None:
    """In the env (plug at rest in free space), measured - true has the configured std on every channel."""
    env = InsertionEnv("nist-usb", sensor_noise=WHITE_ONLY)
    diffs = []
    for seed in range(4):
        _, info = env.reset(seed=seed, options=NO_YAW)
        diffs.append(info["state"] - info["true_state"])
        for _ in range(150):
            _, _, term, trunc, info = env.step(np.zeros(4, np.float32))
            assert not (term or trunc)
            diffs.append(info["state"] - info["true_state"])
    d = np.array(diffs)  # 604 samples x 18 channels
    c = WHITE_ONLY
    want = np.array([c.pos_std] * 3 + [c.rot_std] * 3 + [c.lin_vel_std] * 3 + [c.ang_vel_std] * 3
                    + [c.force_std] * 3 + [c.torque_std] * 3)
    np.testing.assert_allclose(d.std(axis=0), want, rtol=0.12)
    np.testing.assert_allclose(d.mean(axis=0) / want, 0.0, atol=0.15)  # no bias, no drift


def test_bias_spread_across_episodes_matches_the_configured_std() -> None:
    env = InsertionEnv("nist-usb", sensor_noise=BIAS_ONLY)
    biases, first = [], None
    for seed in range(300):
        _, info = env.reset(seed=seed)
        b = info["state"][12:18] - info["true_state"][12:18]
        biases.append(b)
        if seed == 0:
            first = b
    *_, info = env.step(np.zeros(4, np.float32))  # constant within the episode: no white noise or drift here
    np.testing.assert_allclose(info["state"][12:18] - info["true_state"][12:18], biases[-1], atol=1e-12)
    np.testing.assert_allclose(info["state"][:12], info["true_state"][:12], atol=0)
    b = np.array(biases)
    np.testing.assert_allclose(b[:, :3].std(), BIAS_ONLY.force_bias_std, rtol=0.1)
    np.testing.assert_allclose(b[:, 3:].std(), BIAS_ONLY.torque_bias_std, rtol=0.1)
    assert first is not None and np.all(first != 0)


def test_drift_grows_as_a_random_walk() -> None:
    """Drift std after k control periods is drift * sqrt(k / hz): doubling from 25 to 100 steps."""
    cfg = dataclasses.replace(SensorNoise.none(), force_drift=0.05, torque_drift=0.001)
    row, w = [0.0] * 12, [0.0] * 6
    at = {25: [], 100: []}
    for i in range(600):
        proc = NoiseProcess(cfg, np.random.default_rng([i, 7]), HZ)
        proc.measure(row, w)  # the reset sample: no drift yet
        for k in range(1, 101):
            _, m = proc.measure(row, w)
            if k in at:
                at[k].append(m)
    for k, samples in at.items():
        s = np.array(samples)
        np.testing.assert_allclose(s[:, :3].std(), cfg.force_drift * math.sqrt(k / HZ), rtol=0.08)
        np.testing.assert_allclose(s[:, 3:].std(), cfg.torque_drift * math.sqrt(k / HZ), rtol=0.08)
    ratio = np.array(at[100])[:, :3].std() / np.array(at[25])[:, :3].std()
    assert 1.8 < ratio < 2.2


# ------------------------------------------------------------------------------ exactness and seeds
def test_noise_off_is_exact_and_noise_never_touches_the_physics() -> None:
    """sensor_noise=False, options noise=False and the noisy env's true_state all give the exact signals."""
    acts = _scripted_actions(3)
    exact, off_opt, noisy = (InsertionEnv("nist-usb", sensor_noise=False), InsertionEnv("nist-usb"),
                             InsertionEnv("nist-usb"))
    o1, i1 = exact.reset(seed=11)
    o2, i2 = off_opt.reset(seed=11, options={"noise": False})
    o3, i3 = noisy.reset(seed=11)
    np.testing.assert_array_equal(o1, o2)
    np.testing.assert_array_equal(i1["state"], i1["true_state"])
    np.testing.assert_array_equal(i1["state"], i3["true_state"])
    np.testing.assert_array_equal(exact.tcp_pose_abs(), off_opt.tcp_pose_abs())
    assert not np.array_equal(i1["state"], i3["state"])
    for a in acts:
        o1, *_, i1 = exact.step(a)
        o2, *_, i2 = off_opt.step(a)
        o3, *_, i3 = noisy.step(a)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(i1["state"], i2["state"])
        np.testing.assert_array_equal(i1["state"], i3["true_state"])  # same physics under noise
        np.testing.assert_array_equal(exact.physics.qpos, noisy.physics.qpos)
    assert np.abs(i3["state"] - i3["true_state"]).max() > 0


def test_noise_on_the_arm_is_observation_only() -> None:
    """The iiwa arm: the same exact-physics guarantee, and the noise reaches its observations."""
    acts = _scripted_actions(8, steps=15)
    exact, noisy = InsertionEnv("nist-usb", robot="iiwa", sensor_noise=False), InsertionEnv("nist-usb", robot="iiwa")
    _, i1 = exact.reset(seed=5)
    _, i2 = noisy.reset(seed=5)
    np.testing.assert_array_equal(i1["state"], i2["true_state"])
    for a in acts:
        *_, i1 = exact.step(a)
        *_, i2 = noisy.step(a)
        np.testing.assert_array_equal(i1["state"], i2["true_state"])
    assert np.abs(i2["state"] - i2["true_state"]).max() > 0
    assert noisy.episode_meta()["sensor_noise"]["enabled"] and noisy.episode_meta()["robot"] == "iiwa"


def test_noise_is_reproducible_for_a_seed_and_differs_between_seeds() -> None:
    acts = _scripted_actions(5, steps=20)

    def run(seed: int) -> np.ndarray:
        env = InsertionEnv("nist-usb")
        obs, _ = env.reset(seed=seed)
        seq = [obs]
        for a in acts:
            seq.append(env.step(a)[0])
        return np.array(seq)

    np.testing.assert_array_equal(run(4), run(4))
    assert not np.array_equal(run(4), run(5))


def test_reset_perturbation_is_unchanged_by_noise() -> None:
    """The physics' random stream is the same with noise on or off, seeded or continuing unseeded."""
    on, off = InsertionEnv("nist-dsub"), InsertionEnv("nist-dsub", sensor_noise=False)
    opts = {"epsilon": (0.002, 0.002, 0.001, math.radians(2.0))}
    for seed in (0, 1, None, None, 7, None):
        on.reset(seed=seed, options=opts)
        off.reset(seed=seed, options=opts)
        np.testing.assert_array_equal(on.task.reset_q, off.task.reset_q)
        assert on.episode_meta()["reset_pose"] == off.episode_meta()["reset_pose"]


def test_measured_absolute_pose_matches_the_relative_pose_noise() -> None:
    env = InsertionEnv("nist-usb", condition="rot45")
    _, info = env.reset(seed=2)
    true_pose = env.physics.tcp_pose_abs()
    meas = env.tcp_pose_abs()
    d = info["state"][:3] - info["true_state"][:3]  # reset frame
    c, s = math.cos(env.task.reset_q[3]), math.sin(env.task.reset_q[3])
    np.testing.assert_allclose(meas[:3] - true_pose[:3], [c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]], atol=1e-15)
    assert abs(np.linalg.norm(meas[3:]) - 1.0) < 1e-12
    angle = 2 * math.acos(min(1.0, abs(float(np.dot(meas[3:], true_pose[3:])))))
    np.testing.assert_allclose(angle, np.linalg.norm(info["state"][3:6] - info["true_state"][3:6]), rtol=1e-6)


# ------------------------------------------------------------------------------------------ metadata
def test_metadata_records_the_noise_settings(tmp_path) -> None:
    from shield_data.logs import read_episode
    from shield_data.sim_collect.collector import run_episode
    from shield_data.sim_collect.policies import make_scripted_policy

    env = InsertionEnv("nist-usb")
    env.reset(seed=0)
    meta = env.episode_meta()["sensor_noise"]
    assert meta == {"enabled": True, **dataclasses.asdict(SensorNoise())}
    env.reset(seed=0, options={"noise": False})
    assert env.episode_meta()["sensor_noise"]["enabled"] is False
    assert InsertionEnv("nist-usb", sensor_noise=False).episode_meta()["sensor_noise"]["force_std"] == 0
    res = run_episode(env, make_scripted_policy("scripted", env.spec_task), seed=3, out_path=tmp_path / "e.mcap")
    logged = read_episode(res.path).meta["sensor_noise"]
    assert logged == meta
    with pytest.raises(ConfigError, match="options.noise"):
        env.reset(seed=0, options={"noise": 1})


# ---------------------------------------------------------------------------------- latency and yaw
def test_one_step_action_latency_applies_the_previous_action() -> None:
    env = InsertionEnv("nist-usb", sensor_noise=dataclasses.replace(SensorNoise.none(), action_latency=1))
    assert env.sensor_noise.enabled
    env.reset(seed=0)
    down = np.array([0, 0, -1, 0], np.float32)
    env.step(down)
    np.testing.assert_array_equal(env.last_cmd, 0.0)  # nothing applied yet
    env.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(env.last_cmd, [0, 0, -env.spec_task.max_lin_speed, 0, 0, 0])
    env.step(np.zeros(4, np.float32))
    np.testing.assert_array_equal(env.last_cmd, 0.0)


def test_yaw_error_in_the_reset_is_bounded_and_reported() -> None:
    env = InsertionEnv("nist-usb", sensor_noise=False)
    bound = math.radians(2.0)
    yaws = []
    for seed in range(200):
        _, info = env.reset(seed=seed, options={"epsilon": (0.002, 0.002, 0.001, bound)})
        yaw = env.task.reset_q[3] - env.task.nominal[3]
        assert abs(yaw) <= bound
        assert info["hole_yaw_rel"] == pytest.approx(-yaw, abs=1e-15)
        yaws.append(yaw)
    assert max(yaws) > 0.9 * bound and min(yaws) < -0.9 * bound
