"""The insertion env on real MuJoCo: gymnasium API, determinism, reset distribution, geometry, F/T, limits."""

from __future__ import annotations

import warnings

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shield_data  # noqa: F401  (registers the gymnasium ids)
from shield_data import schema
from shield_data.errors import ConfigError, UnknownTaskError
from shield_data.geometry import rotvec_to_quat
from shield_data.sim_collect import policies
from shield_data.sim_collect.env import InsertionEnv, InsertionPhysics

GYM_ID = "shield_data/NistUsb-v0"
DOWN = np.array([0.0, 0.0, -1.0, 0.0], np.float32)
NO_EPS = {"epsilon": (0.0, 0.0, 0.0, 0.0)}


def action_sequence(n: int, seed: int = 0) -> np.ndarray:
    """Random actions that descend on average, so the rollout makes contact."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    a[:, 2] = rng.uniform(-1, 0.2, n)
    return a


def rollout(env: InsertionEnv, seed: int, actions: np.ndarray) -> dict[str, np.ndarray]:
    obs, info = env.reset(seed=seed)
    out = {"obs": [obs], "state": [info["state"]], "reward": [], "terminated": [], "truncated": []}
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out["obs"].append(obs)
        out["state"].append(info["state"])
        out["reward"].append(r)
        out["terminated"].append(term)
        out["truncated"].append(trunc)
        if term or trunc:
            break
    return {k: np.array(v) for k, v in out.items()}


def drive(env: InsertionEnv, action: np.ndarray, steps: int | None = None):
    """Apply one action until the episode ends (or ``steps`` steps); returns the last step's outputs."""
    n = 0
    while True:
        obs, r, term, trunc, info = env.step(action)
        n += 1
        if term or trunc or (steps is not None and n >= steps):
            return obs, r, term, trunc, info, n


def press(state: np.ndarray) -> float:
    """Force pushing the plug down its axis (N), tared by the plug's weight at rest."""
    return float(policies.GRAVITY_FZ - state[14])


# ------------------------------------------------------------------------------------------ gym API
def test_gymnasium_make_and_check_env() -> None:
    env = gymnasium.make(GYM_ID)
    assert isinstance(env.unwrapped, InsertionEnv)
    assert env.observation_space.shape == (len(schema.STATE_NAMES),)
    assert env.action_space.shape == (len(schema.ACTION_NAMES_XYZRZ),)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # The state is unbounded by design (poses, velocities, forces); every other warning is a failure.
        warnings.filterwarnings("ignore", message=r".*Box observation space (minimum|maximum) value is")
        check_env(env.unwrapped)
    obs, info = env.reset(seed=1)
    assert obs.dtype == np.float32 and env.observation_space.contains(obs)
    obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and isinstance(term, bool) and isinstance(trunc, bool)
    assert {"state", "step", "success", "sim_fault", "hole_rel", "is_success"} <= set(info)
    env.close()


def test_modality_selects_state_components() -> None:
    env = gymnasium.make(GYM_ID, modality="pose")
    assert env.observation_space.shape == (12,)
    obs, _ = env.reset(seed=0)
    obs, *_, info = env.step(DOWN)
    np.testing.assert_array_equal(obs, info["state"][:12].astype(np.float32))


def test_unknown_task_raises(task) -> None:
    with pytest.raises(UnknownTaskError, match="nope"):
        InsertionEnv("nope")


# ------------------------------------------------------------------------------------------ determinism
def test_same_seed_same_actions_is_bit_identical(make_env) -> None:
    actions = action_sequence(80)
    a, b = rollout(make_env(), 123, actions), rollout(make_env(), 123, actions)
    assert a["obs"].shape[0] > 20
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert np.abs(a["state"][:, 12:15]).max() > 1.0  # the rollout made contact, so F/T is compared too


def test_env_reset_reproduces_its_own_episode(make_env) -> None:
    env, actions = make_env(), action_sequence(40, seed=1)
    np.testing.assert_array_equal(rollout(env, 5, actions)["state"], rollout(env, 5, actions)["state"])


def test_different_seeds_give_different_reset_poses(make_env) -> None:
    env = make_env()
    poses = []
    for seed in range(5):
        env.reset(seed=seed)
        poses.append(env.episode_meta()["reset_pose"])
    assert len({tuple(p) for p in poses}) == 5


def test_relative_observation_starts_at_zero_pose(make_env) -> None:
    env = make_env()
    for seed in range(5):
        obs, info = env.reset(seed=seed)
        np.testing.assert_allclose(obs[:6], 0.0, atol=1e-12)  # pose relative to the reset pose
        np.testing.assert_array_equal(obs[6:12], 0.0)  # at rest
        assert info["step"] == 0 and not info["success"]


def test_reset_offsets_stay_within_epsilon(make_env, task) -> None:
    env = make_env()
    eps = np.array(task.epsilon)
    for seed in range(20):
        env.reset(seed=seed)
        off = env.task.reset_q[:4] - env.task.nominal[:4]
        assert np.all(np.abs(off) <= eps), (seed, off)
        yaw = env.task.reset_q[3]  # the reset frame's yaw (the NIST tasks' yaw error included)
        c, s = np.cos(yaw), np.sin(yaw)
        np.testing.assert_allclose(env.task.hole_rel()[:2], np.array([[c, s], [-s, c]]) @ -off[:2], atol=1e-15)


def test_relative_pose_matches_the_simulated_tcp_orientation(make_env, task) -> None:
    """pose_abs = reset pose (*) pose_rel, with the reset pose the log's metadata records."""
    env = make_env(task.replace(epsilon=(0.002, 0.002, 0.001, 0.2), socket_yaw=0.3))
    env.reset(seed=4)
    meta = env.episode_meta()
    ph = env.physics
    ph.data.qpos[3:6] = [meta["reset_pose"][5] - 0.3 + 0.1, 0.15, -0.2]  # yaw, pitch and roll all non-zero
    ph.data.qpos[:3] += [0.001, -0.002, 0.0005]
    mujoco.mj_forward(ph.model, ph.data)
    rel, pose_abs = env.task.relative_pose(ph.qpos), ph.tcp_pose_abs()
    yaw = meta["reset_pose"][5]
    c, s = np.cos(yaw), np.sin(yaw)
    np.testing.assert_allclose(
        pose_abs[:3],
        np.array(meta["reset_pose"][:3]) + np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ rel[:3],
        atol=1e-12,
    )
    q = np.empty(4)
    mujoco.mju_mulQuat(
        q, np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]), np.array(rotvec_to_quat(rel[3:]))
    )
    np.testing.assert_allclose(q * np.sign(q[0]), pose_abs[3:] * np.sign(pose_abs[3]), atol=1e-12)


# ------------------------------------------------------------------------------------------ options
def test_epsilon_option_takes_effect(make_env, task) -> None:
    env = make_env()
    env.reset(seed=3, options=NO_EPS)
    meta = env.episode_meta()
    assert meta["epsilon"] == [0.0, 0.0, 0.0, 0.0]
    np.testing.assert_allclose(meta["reset_pose"], meta["nominal_pose"], atol=1e-15)
    np.testing.assert_array_equal(env.task.hole_rel(), [0.0, 0.0, -task.nominal_height])

    wide = (0.003, 0.0, 0.0, 0.0)
    offs = []
    for seed in range(20):
        env.reset(seed=seed, options={"epsilon": wide})
        offs.append(env.task.reset_q[:4].copy())
    offs = np.array(offs)
    assert np.abs(offs[:, 0]).max() > task.epsilon[0]  # wider than the task's own bound
    assert np.abs(offs[:, 0]).max() <= wide[0]
    np.testing.assert_array_equal(offs[:, 1:], 0.0)
    # Options last one episode: a plain reset goes back to the task's bound.
    env.reset(seed=0)
    assert env.episode_meta()["epsilon"] == list(task.epsilon)


def test_action_scale_option_takes_effect(make_env, task) -> None:
    env = make_env()
    z = {}
    for scale in (1.0, 0.5):
        env.reset(seed=1, options={**NO_EPS, "action_scale": scale})
        assert env.episode_meta()["action_scale"] == scale
        obs, *_ = drive(env, DOWN, steps=3)
        np.testing.assert_allclose(env.last_cmd, [0, 0, -scale * task.max_lin_speed, 0, 0, 0])
        z[scale] = obs[2]
    assert z[1.0] < 0
    np.testing.assert_allclose(z[0.5], 0.5 * z[1.0], rtol=1e-4)  # free space: the dynamics are linear


@pytest.mark.parametrize(
    "options, field",
    [
        ({"epsilon": (0.001, 0.001, 0.001)}, "options.epsilon"),
        ({"epsilon": (0.001, -0.001, 0.0, 0.0)}, "options.epsilon"),
        ({"action_scale": 0.0}, "options.action_scale"),
        ({"action_scale": 1.5}, "options.action_scale"),
        ({"curriculum": 3}, "options"),
    ],
)
def test_bad_reset_options_raise_config_error(make_env, options, field) -> None:
    with pytest.raises(ConfigError) as err:
        make_env().reset(seed=0, options=options)
    assert err.value.field == field
    assert str(err.value).startswith(f"{field}=")


def test_bad_task_spec_raises_config_error(task) -> None:
    with pytest.raises(ConfigError, match="epsilon"):
        task.replace(epsilon=(0.001, 0.001))
    with pytest.raises(ConfigError, match="control_hz"):
        task.replace(control_hz=30.0)


# ------------------------------------------------------------------------------------------ physics
def test_control_period_is_mj_step_and_wrench_is_its_average(make_env) -> None:
    """One control period equals ``nstep`` mj_step calls, and the F/T is their per-step average."""
    env = make_env()
    env.reset(seed=2)
    drive(env, DOWN, steps=6)  # in contact with the socket
    ph = env.physics
    m = ph.model
    ref = mujoco.MjData(m)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, ph.data, state, spec)
    mujoco.mj_setState(m, ref, state, spec)
    ref.qacc_warmstart[:] = ph.data.qacc_warmstart
    ctrl = np.array([0.002, -0.001, -0.02, 0.05, 0.0, 0.0])
    ref.ctrl[:] = ctrl
    readings = []
    for _ in range(env.nstep):
        mujoco.mj_step(m, ref)
        readings.append(ref.sensordata[:6].copy())
    wrench = ph.step(ctrl, env.nstep)
    np.testing.assert_array_equal(ph.data.qpos, ref.qpos)
    np.testing.assert_array_equal(ph.data.qvel, ref.qvel)
    np.testing.assert_allclose(wrench, np.mean(readings, axis=0), rtol=1e-12, atol=1e-12)
    assert np.abs(wrench[:3]).max() > 1.0


def test_wrench_mean_is_the_in_order_sum_of_the_history_bit_for_bit(make_env) -> None:
    """The per-step F/T mean (mju_mulMatTVec of the history blocks by ones, for speed) equals summing each
    slot's samples in order then scaling by 1/n, bit for bit, as the golden trajectory needs."""
    env = make_env()
    env.reset(seed=2)
    ph = env.physics
    for a in action_sequence(30, seed=3):
        env.step(a)
        samples = ph._ft_samples
        want = []
        for sensor in range(2):
            for k in range(3):
                acc = 0.0
                for i in range(samples.shape[1]):
                    acc += float(samples[sensor, i, k])
                want.append(acc * ph._inv_n)
        assert env._wrench == want
        assert env._wrench == [x * ph._inv_n for x in np.add.reduce(samples, axis=1).ravel().tolist()]
    assert ph.data.ncon > 0


def test_moving_board_float_views_match_mjdata() -> None:
    env = InsertionEnv("hdmi-moving", "pose-ft", sensor_noise=False)
    env.reset(seed=0)
    ph = env.physics
    for _ in range(3):
        env.step(np.zeros(4, np.float32))
        q, act = ph.board_lists()
        assert q == ph.data.qpos[ph._bq].tolist() == ph.board_qpos.tolist()
        assert act == ph.data.act[6:8].tolist()


def test_ft_reads_the_plug_weight_at_rest(make_env) -> None:
    """The baselines tare the F/T by the plug's weight; at rest the tared press force is zero."""
    env = make_env()
    _, info = env.reset(seed=0)
    assert abs(press(info["state"])) < 1e-3
    np.testing.assert_allclose(info["state"][[12, 13, 15, 16, 17]], 0.0, atol=1e-9)


def test_physics_accessors(make_env, task) -> None:
    env = make_env()
    env.reset(seed=0, options=NO_EPS)
    ph: InsertionPhysics = env.physics
    np.testing.assert_allclose(ph.socket_pose_abs(), [*task.socket_pos, 1, 0, 0, 0], atol=1e-12)
    tcp = ph.tcp_pose_abs()
    np.testing.assert_allclose(tcp[:3], np.array(task.socket_pos) + [0, 0, task.nominal_height], atol=1e-12)
    assert ph.max_penetration() == 0.0


# ------------------------------------------------------------------------------------------ geometry
def test_aligned_plug_driven_down_inserts(make_env, task) -> None:
    env = make_env()
    env.reset(seed=0, options=NO_EPS)
    obs, r, term, trunc, info, n = drive(env, DOWN)
    assert (r, term, trunc) == (1.0, True, False)
    assert info["success"] and info["is_success"] and not info["sim_fault"]
    assert n < 40  # ~15 mm at 20 mm/s
    assert -obs[2] - task.nominal_height >= task.socket.depth - task.success_tol


def test_plug_offset_by_1p5mm_jams_on_the_panel(make_env, task) -> None:
    """1.5 mm off in x, the 11.8 mm plug cannot enter the 12 mm hole: it presses on the panel all episode."""
    env = make_env()
    env.task.nominal = np.array([0.0015, 0.0, 0.0, 0.0, 0.0, 0.0])
    obs, info = env.reset(seed=0, options=NO_EPS)
    np.testing.assert_allclose(info["hole_rel"], [-0.0015, 0.0, -task.nominal_height], atol=1e-15)
    rewards, wrench = [], []
    for _ in range(task.max_steps):
        obs, r, term, trunc, info = env.step(DOWN)
        rewards.append(r)
        wrench.append(info["state"][12:18])
        if term or trunc:
            break
    assert not any(rewards) and not info["success"]
    assert trunc and not term and info["step"] == task.max_steps and not info["sim_fault"]
    # Stopped on the panel top, i.e. the tip at the socket mouth height, not inside.
    assert abs(obs[2] + task.nominal_height) < 2e-4
    # Steady contact: the averaged F/T reads the actuator's press, which the impedance target gap bounds.
    wrench = np.array(wrench)
    tail = wrench[-50:]
    assert np.all(policies.GRAVITY_FZ - tail[:, 2] > 5.0)
    force = press(info["state"])
    actuator = -float(env.physics.data.actuator_force[2])
    np.testing.assert_allclose(force, actuator, rtol=0.01)
    np.testing.assert_allclose(force, task.kp_lin * task.max_target_gap, rtol=0.02)
    assert force < task.f_lin and force < task.force_limit
    assert np.abs(tail[:, :2]).max() < 0.05 * force  # pressing straight down: little lateral force


def test_time_limit_truncates_not_terminates(make_env, task) -> None:
    short = task.replace(episode_s=1.0)
    env = make_env(short)
    env.reset(seed=0)
    for k in range(1, short.max_steps + 1):
        _, r, term, trunc, info = env.step(np.zeros(4, np.float32))
        assert not term and r == 0.0
        assert trunc == (k == short.max_steps)
    assert info["step"] == short.max_steps == 20
    assert env.t_ns == 20 * 50_000_000
