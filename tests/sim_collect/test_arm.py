"""The iiwa embodiment: twist tracking, the F/T frame and gravity compensation, stiffness, joint-limit safety,
the rot45 arm configuration, check_env and the scripted demonstrator on the arm (real MuJoCo throughout)."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import shield_data  # noqa: F401  (registers the gymnasium ids)
from shield_data.errors import ConfigError
from shield_data.sim_collect.arm import JOINT_LIMITS_DEG, ArmConfig, ArmPhysics, arm_mjcf, measure_impedance
from shield_data.sim_collect.collector import episode_seed
from shield_data.sim_collect.env import InsertionEnv, InsertionPhysics
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.tasks import apply_condition, get_task

PLUG_WEIGHT = 0.02 * 9.81
"""The plug's weight, N (``tasks`` builds a 20 g plug); the F/T reads it on both robots."""
EXACT = {"sensor_noise": False}


def _arm(condition: str = "perturbation", **cfg) -> tuple[ArmPhysics, object]:
    spec = apply_condition(get_task("nist-usb"), condition)
    ph = ArmPhysics(spec, cfg=ArmConfig(**cfg))
    ph.reset(np.array([0.0, 0.0, 0.0, spec.socket_yaw, 0.0, 0.0]))
    return ph, spec


def _floating(condition: str = "perturbation") -> InsertionPhysics:
    spec = apply_condition(get_task("nist-usb"), condition)
    ph = InsertionPhysics(spec.compile())
    ph.reset(np.array([0.0, 0.0, 0.0, spec.socket_yaw, 0.0, 0.0]))
    return ph


def _run(ph, rates, steps: int, nstep: int = 50) -> list[list[float]]:
    """Step at constant target rates; returns the pose (qpos) after every step."""
    out = []
    for _ in range(steps):
        ph.step(list(rates), nstep)
        out.append(ph.qpos.tolist())
    return out


def test_the_scene_swaps_the_wrist_for_the_arm() -> None:
    ph, _ = _arm()
    m = ph.model
    assert [m.joint(i).name for i in range(m.njnt)] == [f"joint{k}" for k in range(1, 8)]
    ranges = np.degrees(m.jnt_range[:, 1])
    np.testing.assert_allclose(ranges, JOINT_LIMITS_DEG, rtol=1e-6)
    # published link offsets: shoulder 0.36, elbow +0.42, wrist +0.4, flange +0.126 (straight-up posture)
    ph.arm_qpos[:] = 0.0
    import mujoco

    mujoco.mj_kinematics(m, ph.data)
    base = ph.data.body("iiwa_base").xpos
    z = [ph.data.body(b).xpos[2] - base[2] for b in ("link2", "link4", "link6")]
    np.testing.assert_allclose(z, [0.36, 0.78, 1.18], atol=1e-9)
    assert ph.data.site("flange").xpos[2] - base[2] == pytest.approx(1.306, abs=1e-9)
    # the F/T sensors sit in the plug body, whose parent is the F/T sensor body on the flange
    site_body = m.site_bodyid[m.sensor_objid[m.sensor("ft_force").id]]
    assert m.body(site_body).name == "plug"
    assert m.body(m.body_parentid[site_body]).name == "ft_sensor"
    assert '<body name="wrist"' not in arm_mjcf(get_task("nist-usb"))


def test_controller_tracks_a_commanded_twist_in_free_space() -> None:
    ph, _ = _arm()
    for rates in ([0.02, 0, 0, 0, 0, 0], [0, -0.02, 0, 0, 0, 0], [0, 0, 0.02, 0, 0, 0], [0, 0, 0, 0.05, 0, 0]):
        ph.reset(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
        poses = np.array(_run(ph, rates, 40))
        achieved = (poses[-1] - poses[19]) / (20 * 0.05)  # the last second, after the ramp-up
        # within 1% on the commanded axis; cross-talk below 3% of the command (m/s, rad/s)
        cmd = abs(max(rates, key=abs))
        tol = np.full(6, 0.03 * cmd)
        tol[np.flatnonzero(rates)] = 0.01 * cmd
        np.testing.assert_array_less(np.abs(achieved - rates), tol)
        # the twist accessor agrees with the motion
        np.testing.assert_array_less(np.abs(ph.qvel - rates), 2 * tol)
    assert ph.fault(ph.data.sensordata[:6]) == ""


@pytest.mark.parametrize("condition", ["perturbation", "rot45"])
def test_ft_reads_the_plug_weight_and_gravity_compensation_holds_the_arm(condition: str) -> None:
    ph, spec = _arm(condition)
    pose0 = ph.qpos.copy()
    for _ in range(20):
        w = ph.step([0.0] * 6, spec.nstep)
    # the F/T (plug frame, z up along the plug) reads the plug's weight and nothing else, as on the floating plug
    np.testing.assert_allclose(w, [0, 0, PLUG_WEIGHT, 0, 0, 0], atol=1e-6)
    fl = _floating(condition)
    np.testing.assert_allclose(fl.step([0.0] * 6, spec.nstep), w, atol=1e-6)
    # gravity compensation: the arm does not sag (the Cartesian spring would need 0.1 mm per 0.2 N)
    np.testing.assert_allclose(ph.qpos, pose0, atol=1e-9)


@pytest.mark.parametrize("condition", ["perturbation", "rot45"])
def test_push_test_ft_frame_and_stiffness_match_the_floating_plug(condition: str) -> None:
    """A 5 N world-x push and a 0.1 N m yaw twist on the plug: both robots yield K^-1 F and read the same
    wrench in the plug frame."""
    results = []
    for ph in (_arm(condition)[0], _floating(condition)):
        pose0 = ph.qpos.copy()
        plug = ph.model.body("plug").id
        ph.data.xfrc_applied[plug] = [5.0, 0, 0, 0, 0, 0.1]
        for _ in range(40):
            w = ph.step([0.0] * 6, 50)
        dq = ph.qpos - pose0
        results.append((dq, np.array(w)))
    (dq_arm, w_arm), (dq_fl, w_fl) = results
    assert 5.0 / dq_arm[0] == pytest.approx(2000.0, rel=0.03)  # N/m
    assert 0.1 / dq_arm[3] == pytest.approx(100.0, rel=0.05)  # N m/rad
    np.testing.assert_allclose(dq_arm[:3], dq_fl[:3], atol=5e-5)
    np.testing.assert_allclose(w_arm, w_fl, atol=0.02)
    yaw = apply_condition(get_task("nist-usb"), condition).socket_yaw
    # the push read in the plug frame: the sensor holds the plug against it, R^T (-F) plus the weight
    assert w_arm[0] == pytest.approx(-5.0 * math.cos(yaw), abs=0.02)
    assert w_arm[1] == pytest.approx(5.0 * math.sin(yaw), abs=0.02)


@pytest.mark.parametrize("damping", ["axis", "modal"])
def test_measured_impedance_is_the_floating_plugs_stiffness_critically_damped(damping: str) -> None:
    ph, spec = _arm(damping=damping)
    assert ph.cfg.damping_ratio == 0.7
    lin = measure_impedance(ph, 0, 5.0, 0.02, spec.nstep)
    ph.reset(np.zeros(6))
    rot = measure_impedance(ph, 3, 0.1, 0.05, spec.nstep)
    fl = measure_impedance(_floating(), 0, 5.0, 0.02, spec.nstep)
    assert fl.stiffness == pytest.approx(2000.0, rel=1e-3) and fl.damping_ratio == pytest.approx(1.0, abs=0.05)
    assert lin.stiffness == pytest.approx(2000.0, rel=0.03)
    assert rot.stiffness == pytest.approx(100.0, rel=0.03)
    # each axis at about the configured ratio (0.7) of critical; the modal design damps the coupled
    # translation-tilt modes too, so the push settles without overshoot, and the x axis sees more damping
    assert 0.6 < lin.damping_ratio < (1.0 if damping == "axis" else 2.5)
    assert 0.6 < rot.damping_ratio < 1.5
    if damping == "modal":
        assert lin.overshoot < 0.02 and lin.settling_s < 0.3
    else:
        assert lin.overshoot > 0.1


def test_commanding_into_a_joint_limit_stops_safely() -> None:
    ph, spec = _arm()
    q_hist = []
    for _ in range(80):  # 4 s of yaw at 1.5 rad/s turns joint 7 into its 175 degree limit
        w = ph.step([0, 0, 0, 1.5, 0, 0], spec.nstep)
        q_hist.append(ph.arm_qpos.copy())
    reason = ph.fault(w)
    assert reason == "safety_stop:joint_limit:joint7"
    q = np.array(q_hist)
    assert np.isfinite(q).all() and np.isfinite(w).all()
    assert (np.abs(np.degrees(q)) <= np.array(JOINT_LIMITS_DEG) + 0.5).all()
    assert np.abs(ph.data.qvel).max() < 1e-2  # stopped and holding
    stopped_at = ph.qpos.copy()
    _run(ph, [0, 0, 0, -1.5, 0, 0], 5)  # commands are ignored once stopped
    np.testing.assert_allclose(ph.qpos, stopped_at, atol=1e-3)
    ph.reset(np.zeros(6))  # a reset clears the stop
    assert ph.safety_stop == ""


def test_rot45_puts_the_arm_in_a_different_configuration() -> None:
    configs, poses = {}, {}
    for condition in ("perturbation", "rot45"):
        env = InsertionEnv("nist-usb", robot="iiwa", condition=condition, **EXACT)
        env.reset(seed=0, options={"offset": (0.0, 0.0, 0.0, 0.0)})
        configs[condition] = env.physics.arm_qpos.copy()
        poses[condition] = env.physics.qpos.copy()
        np.testing.assert_allclose(env.physics.qpos, env.task.reset_q, atol=1e-9)  # the accessor is the TCP pose
    diff = np.degrees(np.abs(configs["rot45"] - configs["perturbation"]))
    assert diff.max() > 15.0, diff  # joint 7 turns by about 23 degrees, joint 1 by 5
    assert (diff > 3.0).sum() >= 3, diff


def test_robot_is_validated_and_recorded() -> None:
    with pytest.raises(ConfigError, match="robot"):
        InsertionEnv("nist-usb", robot="ur5")
    with pytest.raises(ConfigError, match="refresh_steps"):
        ArmConfig(refresh_steps=0)
    env = InsertionEnv("nist-usb", robot="iiwa", **EXACT)
    env.reset(seed=0)
    meta = env.episode_meta()
    assert meta["robot"] == "iiwa" and meta["robot_type"] == "kuka_lbr_iiwa_14_r820"


def test_sub_rate_refresh_tracks_like_one_refresh_per_period() -> None:
    a, _ = _arm(refresh_steps=10)
    b, _ = _arm()
    pa = np.array(_run(a, [0.02, 0.01, 0, 0.05, 0, 0], 10))
    pb = np.array(_run(b, [0.02, 0.01, 0, 0.05, 0, 0], 10))
    np.testing.assert_allclose(pa, pb, atol=2e-5)


def test_check_env_on_the_arm() -> None:
    env = gymnasium.make("shield_data/NistUsb-v0", robot="iiwa")
    assert isinstance(env.unwrapped, InsertionEnv) and env.unwrapped.robot == "iiwa"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env.unwrapped)


@pytest.mark.parametrize("condition", ["perturbation", "rot45"])
def test_scripted_demonstrator_succeeds_on_the_arm(condition: str) -> None:
    """With the task's yaw error and the default sensor noise (benchmarks/demonstrators.py --robot iiwa
    measured 199-200/200 on nist-usb)."""
    env = InsertionEnv("nist-usb", "pose-ft", robot="iiwa", condition=condition)
    policy = make_scripted_policy("scripted", env.spec_task)
    outcomes = []
    for i in range(5):
        seed = episode_seed(0, i)
        obs, info = env.reset(seed=seed)
        policy.reset(np.random.default_rng([seed, 1]), info)
        while True:
            a, _ = policy.act(obs, info)
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break
        outcomes.append((info["success"], info["sim_fault"]))
    assert outcomes == [(True, False)] * 5


def test_cli_collect_convert_train_eval_view_on_the_arm(tmp_path, capsys) -> None:
    import json

    from shield_data.cli import main
    from shield_data.logs import list_episode_logs, read_episode

    def ok(*argv) -> str:
        rc = main([str(a) for a in argv])
        out, err = capsys.readouterr()
        assert rc == 0, err
        return out

    logs, ds, run_dir, res = tmp_path / "logs", tmp_path / "ds", tmp_path / "run", tmp_path / "r.json"
    out = ok("collect", "--task", "nist-usb", "--policy", "scripted", "--episodes", 2, "--robot", "iiwa",
             "--no-sensor-noise", "--out", logs)
    assert "2/2 successful" in out
    meta = read_episode(list_episode_logs(logs)[0]).meta
    assert meta["robot"] == "iiwa" and meta["robot_type"] == "kuka_lbr_iiwa_14_r820"
    ok("convert", logs, "--repo-id", "local/arm", "--root", ds)
    assert json.loads((ds / "meta" / "info.json").read_text())["robot_type"] == "kuka_lbr_iiwa_14_r820"
    ok("train", "--dataset", ds, "--repo-id", "local/arm", "--out", run_dir, "--robot", "iiwa", "--offline-steps",
       5, "--online-episodes", 1, "--online-minutes", 1, "--updates-per-step", 0.1, "--validation-episodes", 2)
    assert json.loads((run_dir / "config.json").read_text())["train"]["robot"] == "iiwa"
    online = list_episode_logs(run_dir / "online_logs")
    assert online and read_episode(online[0]).meta["robot"] == "iiwa"
    ok("eval", "--policy", run_dir, "--robot", "iiwa", "--episodes", 1, "--out", res, "--log-dir", tmp_path / "ev")
    assert res.is_file() and read_episode(list_episode_logs(tmp_path / "ev")[0]).meta["robot"] == "iiwa"
    ok("view", list_episode_logs(logs)[0], "--save", tmp_path / "log.rrd")
    assert (tmp_path / "log.rrd").stat().st_size > 0
