"""The task suite on real MuJoCo: registration, check_env, determinism, connector geometry, conditions
(rot45 really turned and moved, moving really moving), the moving HDMI socket, the key-lock knobs, faults."""

from __future__ import annotations

import math
import warnings

import gymnasium
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shield_data  # noqa: F401  (registers the gymnasium ids)
from shield_data.errors import ConfigError
from shield_data.logs import read_episode
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.tasks import CONDITIONS, TASKS, get_task

DOWN = np.array([0.0, 0.0, -1.0, 0.0], np.float32)
NIST = ("nist-usb", "nist-dsub", "nist-waterproof")
GYM_IDS = {
    "nist-usb": "shield_data/NistUsb-v0",
    "nist-dsub": "shield_data/NistDsub-v0",
    "nist-waterproof": "shield_data/NistWaterproof-v0",
    "hdmi-moving": "shield_data/HdmiMoving-v0",
    "key-lock": "shield_data/KeyLock-v0",
}
DEFAULT_MODALITY = {"hdmi-moving": "vision-ft"}


def static_spec(name: str):
    """The task's socket held still, the plug 5 mm above it, at the NIST speeds: for geometry checks."""
    spec = get_task(name)
    if spec.motion is not None:
        spec = spec.replace(motion=None, workspace_xy=None, max_lin_speed=0.02, max_target_gap=0.005)
    return spec.replace(nominal_height=0.005)


def press_down(env: InsertionEnv, offset, steps: int):
    env.reset(seed=0, options={"offset": offset})
    n = 0
    for n in range(1, steps + 1):  # noqa: B007  (n is the step count returned)
        _, _, term, trunc, info = env.step(DOWN)
        if term or trunc:
            break
    return info, n


# ------------------------------------------------------------------------------------ registration
def test_tasks_conditions_and_gym_ids() -> None:
    assert gymnasium.make("shield_data/HdmiMoving-v0").unwrapped.modality == "vision-ft"
    assert gymnasium.make("shield_data/KeyLock-v0").unwrapped.modality == "pose-ft"
    assert InsertionEnv("hdmi-moving").modality == "vision-ft"
    assert set(GYM_IDS) <= set(TASKS)
    assert list(CONDITIONS) == ["perturbation", "rot45", "moving"]
    for name, gym_id in GYM_IDS.items():
        assert TASKS[name].gym_id == gym_id and gym_id in gymnasium.registry


@pytest.mark.parametrize("name", list(GYM_IDS))
def test_check_env_every_task(name: str) -> None:
    env = gymnasium.make(GYM_IDS[name], modality=DEFAULT_MODALITY.get(name, "pose-ft")).unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=r".*Box observation space (minimum|maximum) value is")
        check_env(env)
    env.close()


@pytest.mark.parametrize("condition", ["rot45", "moving"])
def test_check_env_conditions(condition: str) -> None:
    env = gymnasium.make("shield_data/NistDsub-v0", condition=condition).unwrapped
    assert env.condition == condition
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=r".*Box observation space (minimum|maximum) value is")
        check_env(env)


def test_bad_condition_raises_config_error() -> None:
    with pytest.raises(ConfigError, match="unknown condition") as err:
        InsertionEnv("nist-usb", condition="upside-down")
    assert err.value.field == "condition"
    with pytest.raises(ConfigError, match="moves its socket already"):
        InsertionEnv("hdmi-moving", "vision-ft", condition="moving")
    with pytest.raises(ConfigError, match="options.socket_speed"):
        InsertionEnv("nist-usb").reset(seed=0, options={"socket_speed": 0.01})


@pytest.mark.parametrize("name, condition", [("nist-waterproof", "perturbation"), ("nist-dsub", "rot45"),
                                             ("nist-usb", "moving"), ("hdmi-moving", "perturbation"),
                                             ("key-lock", "perturbation")])
def test_same_seed_same_actions_is_bit_identical(name: str, condition: str) -> None:
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, (40, 4)).astype(np.float32)
    actions[:, 2] = rng.uniform(-1, 0.2, 40)
    runs = []
    for _ in range(2):
        env = InsertionEnv(name, "pose-ft", condition=condition)
        _, info = env.reset(seed=17)
        states, holes = [info["state"]], [info["hole_rel"]]
        for a in actions:
            _, _, term, trunc, info = env.step(a)
            states.append(info["state"])
            holes.append(info["hole_rel"])
            if term or trunc:
                break
        runs.append((np.array(states), np.array(holes), env.episode_meta()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert runs[0][2] == runs[1][2]


# ---------------------------------------------------------------------------------------- geometry
CONNECTORS = ["nist-usb", "nist-dsub", "nist-waterproof", "hdmi-moving", "key-lock"]


@pytest.mark.parametrize("name", CONNECTORS)
def test_aligned_plug_inserts(name: str) -> None:
    spec = static_spec(name)
    info, n = press_down(InsertionEnv(spec), (0.0, 0.0, 0.0, 0.0), 80)
    assert info["success"] and not info["sim_fault"], info
    assert n < 40
    assert info["insertion_time_s"] == pytest.approx(n / spec.control_hz)


@pytest.mark.parametrize("name", CONNECTORS)
@pytest.mark.parametrize("case", ["x+1mm", "y-1mm", "rz+3deg"])
def test_misaligned_plug_jams(name: str, case: str) -> None:
    """1 mm off, or turned 3 degrees, the plug stops at the socket mouth and presses there."""
    offset = {"x+1mm": (0.001, 0.0, 0.0, 0.0), "y-1mm": (0.0, -0.001, 0.0, 0.0),
              "rz+3deg": (0.0, 0.0, 0.0, math.radians(3.0))}[case]
    spec = static_spec(name)
    env = InsertionEnv(spec)
    info, n = press_down(env, offset, 40)
    assert not info["success"] and not info["sim_fault"] and n == 40
    depth, _ = env.task.insertion(env.physics.qpos)
    assert depth < 0.001  # at most the chamfer: not in the bore
    assert info["state"][14] < -5.0  # pressing on the socket (the F/T reads the impedance press)
    assert env.physics.max_penetration() < 1e-4


def test_clearances_are_in_the_realistic_range() -> None:
    for name in CONNECTORS:
        s = get_task(name).socket
        assert 0.0001 <= s.clearance <= 0.0005, name


# -------------------------------------------------------------------------------------- conditions
@pytest.mark.parametrize("name", NIST)
def test_rot45_moves_and_turns_the_socket(name: str) -> None:
    base, turned = InsertionEnv(name), InsertionEnv(name, condition="rot45")
    _, info_b = base.reset(seed=5)
    obs_t, info_t = turned.reset(seed=5)
    sb, st = base.physics.socket_pose_abs(), turned.physics.socket_pose_abs()
    assert np.linalg.norm(st[:3] - sb[:3]) > 0.05  # another board location
    yaw = 2 * math.atan2(st[6], st[3])
    assert yaw == pytest.approx(math.pi / 4, abs=1e-9) and abs(st[4]) < 1e-12 and abs(st[5]) < 1e-12
    # The plug is turned with it (the reset pose's yaw), and in relative coordinates nothing changed.
    meta = turned.episode_meta()
    assert meta["condition"] == "rot45"
    assert meta["reset_pose"][5] == pytest.approx(math.pi / 4 + base.task.reset_q[3], abs=1e-12)
    tcp = turned.physics.tcp_pose_abs()
    assert 2 * math.atan2(tcp[6], tcp[3]) == pytest.approx(meta["reset_pose"][5], abs=1e-9)
    np.testing.assert_allclose(obs_t, base._obs(), atol=1e-12)
    # Alg. 2: the reset noise is drawn in the base frame, so in the turned reset frame the same draw puts the
    # hole where the base-frame offset, turned back by 45 degrees, says.
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    hb = info_b["hole_rel"]
    np.testing.assert_allclose(info_t["hole_rel"], [c * hb[0] + s * hb[1], -s * hb[0] + c * hb[1], hb[2]],
                               atol=1e-12)
    # A plug aligned in the reset frame inserts into the turned socket just the same.
    info, _ = press_down(turned, (0.0, 0.0, 0.0, 0.0), 60)
    assert info["success"]


def test_moving_board_really_moves_within_the_perturbation_range() -> None:
    env = InsertionEnv("nist-usb", condition="moving")
    _, info = env.reset(seed=2)
    eps = np.array(env.task.eps[:2])
    holes, sockets = [info["hole_rel"][:2]], [env.physics.socket_pose_abs()[:3]]
    for _ in range(120):
        *_, info = env.step(np.zeros(4, np.float32))
        holes.append(info["hole_rel"][:2])
        sockets.append(env.physics.socket_pose_abs()[:3])
    holes, sockets = np.array(holes), np.array(sockets)
    assert env.physics.model.njnt == 8 and env.physics.model.nmocap == 0  # joint-driven, not mocap
    travel = np.linalg.norm(sockets - sockets[0], axis=1)
    assert travel.max() > 0.0005  # it moves ...
    assert np.abs(np.diff(sockets, axis=0)).max() < 0.01 / env.spec_task.control_hz  # ... smoothly (< 1 cm/s)
    np.testing.assert_allclose(sockets[:, 2], sockets[0, 2], atol=1e-6)  # in the board plane
    assert np.all(np.abs(holes) <= eps + 2e-4)  # within the training range (+ the drive's lag)
    assert "socket_motion" in env.episode_meta()


def test_moving_board_demonstrator_tracks_the_socket() -> None:
    env = InsertionEnv("nist-usb", condition="moving")
    pol = make_scripted_policy("scripted", env.spec_task)
    ok = sum(run_episode(env, pol, seed=s).success for s in range(8))
    assert ok >= 7


# ---------------------------------------------------------------------------------------- HDMI
def test_hdmi_socket_circles_with_the_sampled_speed() -> None:
    env = InsertionEnv("hdmi-moving", "vision-ft")
    env.reset(seed=4)
    mo = env.task.motion
    assert mo["kind"] == "circle" and np.all(np.abs(mo["start"]) <= 0.06)
    pos = [env.physics.socket_pose_abs()[:2]]
    for _ in range(40):
        env.step(np.zeros(4, np.float32))
        pos.append(env.physics.socket_pose_abs()[:2])
    pos = np.array(pos) - np.array(get_task("hdmi-moving").socket_pos[:2])
    np.testing.assert_allclose(pos[0], mo["start"], atol=1e-9)
    r = np.linalg.norm(pos - np.array(mo["centre"]), axis=1)
    np.testing.assert_allclose(r, mo["radius"], atol=3e-4)
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=1) * env.spec_task.control_hz
    assert speed[5:].mean() == pytest.approx(mo["speed"], rel=0.05, abs=5e-4)
    assert mo["speed"] <= 0.025


def test_hdmi_curriculum_knobs() -> None:
    env = InsertionEnv("hdmi-moving", "vision-ft")
    starts, speeds = [], []
    for seed in range(20):
        env.reset(seed=seed, options={"socket_range": 0.01, "socket_speed": 0.005})
        starts.append(env.task.motion["start"])
        speeds.append(env.task.motion["speed"])
    assert np.abs(starts).max() <= 0.01 and max(speeds) <= 0.005
    env.reset(seed=0, options={"socket_range": 0.0, "socket_speed": 0.0})
    p0 = env.physics.socket_pose_abs()[:3].copy()
    for _ in range(10):
        env.step(np.zeros(4, np.float32))
    np.testing.assert_allclose(env.physics.socket_pose_abs()[:3], p0, atol=2e-5)
    # The plug starts 15 cm from the mean socket pose.
    assert env.physics.tcp_pose_abs()[2] - get_task("hdmi-moving").socket_pos[2] == pytest.approx(0.15, abs=1e-3)


def test_hdmi_observes_no_pose() -> None:
    env = InsertionEnv("hdmi-moving", "vision-ft")
    obs, info = env.reset(seed=0)
    assert set(obs) == {"state", "image"} and obs["state"].shape == (12,)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    for _ in range(5):
        obs, *_, info = env.step(np.array([0.3, -0.2, -0.5, 0.4], np.float32))
    np.testing.assert_array_equal(obs["state"][6:], info["state"][12:18].astype(np.float32))  # F/T
    v_reset = info["state"][6:12]
    assert np.linalg.norm(obs["state"][:6]) == pytest.approx(np.linalg.norm(v_reset), rel=1e-5)


# ------------------------------------------------------------------------------------------ key-lock
def test_key_lock_offset_curriculum_knob() -> None:
    env = InsertionEnv("key-lock")
    offs = []
    for seed in range(30):
        env.reset(seed=seed, options={"offset_range": 0.012})
        offs.append(env.task.reset_q[:2] - env.task.nominal[:2])
        assert env.episode_meta()["epsilon"][:2] == [0.012, 0.012]
    offs = np.array(offs)
    assert np.abs(offs).max() <= 0.012 and np.abs(offs).max() > 0.01
    env.reset(seed=0, options={"offset_range": 0.0})
    np.testing.assert_array_equal(env.task.reset_q[:2], [0.0, 0.0])
    assert env.physics.tcp_pose_abs()[2] - get_task("key-lock").socket_pos[2] == pytest.approx(0.05, abs=1e-9)
    spec = get_task("key-lock")
    assert spec.episode_s == 15.0 and spec.timestep < get_task("nist-usb").timestep


def test_key_lock_terminates_on_the_force_limit() -> None:
    spec = static_spec("key-lock").replace(max_target_gap=0.02)  # let the press exceed the limit
    env = InsertionEnv(spec)
    info, n = press_down(env, (0.002, 0.0, 0.0, 0.0), 100)
    assert info["force_limit"] and not info["success"] and n < 100


# ----------------------------------------------------------------------------------------- faults
@pytest.mark.parametrize("name", list(TASKS))
def test_nan_in_qvel_is_a_sim_fault(name, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)  # MuJoCo appends its warning to ./MUJOCO_LOG.TXT
    env = InsertionEnv(name, "pose-ft")
    env.reset(seed=0)
    env.step(DOWN)
    env.physics.data.qvel[0] = np.nan
    obs, r, term, trunc, info = env.step(DOWN)
    assert trunc and not term and r == 0.0
    assert info["sim_fault"] and info["sim_fault_reason"].startswith("mujoco_warning:bad_qvel")
    assert np.all(np.isfinite(obs))


def test_penetration_beyond_the_bound_is_a_sim_fault() -> None:
    env = InsertionEnv(get_task("nist-dsub").replace(penetration_limit=1e-6))
    info, n = press_down(env, (0.001, 0.0, 0.0, 0.0), 60)
    assert info["sim_fault"] and info["sim_fault_reason"] == "penetration" and n < 60


def test_runaway_speed_is_a_sim_fault() -> None:
    env = InsertionEnv(get_task("nist-usb").replace(max_speed=1e-3))
    info, _ = press_down(env, (0.0, 0.0, 0.0, 0.0), 10)
    assert info["sim_fault"] and info["sim_fault_reason"] == "divergence"


def test_collector_logs_the_fault(tmp_path) -> None:
    env = InsertionEnv(get_task("nist-usb").replace(penetration_limit=1e-6))
    res = run_episode(env, make_scripted_policy("spiral", env.spec_task), seed=3, out_path=tmp_path / "f.mcap",
                      options={"offset": (0.0015, 0.0, 0.0, 0.0)})  # the spiral presses on the panel
    assert res.sim_fault and res.truncated and not res.success
    ep = read_episode(tmp_path / "f.mcap")
    assert ep.meta["sim_fault"] is True and ep.meta["truncated"] is True and ep.truncated[-1]
    assert ep.meta["sim_fault_reason"] == "penetration"


def test_faults_are_not_raised_by_a_healthy_rollout() -> None:
    for name in CONNECTORS:
        env = InsertionEnv(static_spec(name))
        info, _ = press_down(env, (0.0, 0.0, 0.0, 0.0), 60)
        assert not info["sim_fault"], name
        assert env.physics.data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number == 0
