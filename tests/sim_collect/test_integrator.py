"""The vendors' integrator baseline (paper Sec. V-B) phase by phase on real MuJoCo, floating plug, noise off."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shield_data.errors import ConfigError
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import SpiralConfig, SpiralSearch, make_scripted_policy
from shield_data.sim_collect.tasks import get_task

TUNED = dict(get_task("nist-usb").spiral)


def tuned(**over: object) -> SpiralSearch:
    return SpiralSearch(SpiralConfig(**{**TUNED, **over}))


def on_the_panel(condition: str = "perturbation", dx: float = 0.008) -> tuple[InsertionEnv, np.ndarray, dict]:
    """A nist-usb env whose reset pose sits ``dx`` beside the hole (base x): contact on the flat panel."""
    env = InsertionEnv("nist-usb", "pose-ft", condition=condition, sensor_noise=False)
    env.task.nominal = env.task.nominal.copy()
    env.task.nominal[0] += dx
    obs, info = env.reset(seed=0, options={"epsilon": (0.0, 0.0, 0.0, 0.0)})
    return env, obs, info


def run(env: InsertionEnv, policy: SpiralSearch, obs, info, steps: int, log=None) -> dict:
    """Step the policy; ``log(seen, policy, info, env)`` after each step gets the info the action was chosen
    on (``seen``; ``policy.phase`` is the phase it chose in) and the info after the step."""
    policy.reset(np.random.default_rng(0), info)
    for _ in range(steps):
        a, _ = policy.act(obs, info)
        seen = info
        obs, _, term, trunc, info = env.step(a)
        if log is not None:
            log(seen, policy, info, env)
        if term or trunc:
            break
    return info


def test_the_registry_holds_each_nist_connectors_tuning() -> None:
    for name in ("nist-usb", "nist-dsub", "nist-waterproof"):
        spec = get_task(name)
        assert dict(spec.spiral)["tare"] is True
        cfg = make_scripted_policy("spiral", spec).cfg
        assert cfg.yaw_spring > 0 and cfg.drop_depth is not None and cfg.max_lin_speed == spec.max_lin_speed


def test_approach_ends_at_the_force_threshold() -> None:
    env, obs, info = on_the_panel()
    policy = tuned()
    rest = info["state"][14]
    rows = []
    run(env, policy, obs, info, 40, lambda seen, p, i, e: rows.append((p.phase, rest - seen["state"][14])))
    first = next(k for k, (phase, _) in enumerate(rows) if phase == "spiral")
    assert all(phase == "approach" for phase, _ in rows[:first]) and first > 5
    # it approached until the first reading whose press passed the threshold, and not a step longer
    assert all(press <= policy.cfg.contact_force for _, press in rows[:first])
    assert rows[first][1] > policy.cfg.contact_force


def test_normal_force_is_regulated_to_its_target() -> None:
    env, obs, info = on_the_panel()
    policy = tuned()
    rest = info["state"][14]
    pressed = []
    run(env, policy, obs, info, 120, lambda b, p, i, e: pressed.append(rest - i["state"][14]))
    assert policy.phase == "spiral" and len(pressed) == 120
    assert abs(np.mean(pressed[50:]) - policy.cfg.target_force) < 0.3
    assert np.std(pressed[50:]) < 1.0


def test_torque_about_the_normal_is_driven_to_zero_and_aligns_the_plug() -> None:
    """Landing on the chamfer with a 2 degree yaw error: turning against the measured torque (pure torque
    regulation, no yaw spring) turns the plug into line, and it slides home."""
    env = InsertionEnv("nist-usb", "pose-ft", sensor_noise=False)
    obs, info = env.reset(seed=0, options={"offset": (0.0, 0.0, 0.0, math.radians(2.0))})
    policy = tuned(yaw_spring=0.0)
    policy.reset(np.random.default_rng(0), info)
    rows = []
    for _ in range(200):
        a, _ = policy.act(obs, info)
        tz = info["state"][17]
        obs, _, term, trunc, info = env.step(a)
        rows.append((tz, float(a[3]), math.degrees(env.physics.qpos[3] - env.task.nominal[3])))
        if term or trunc:
            break
    assert info["success"]
    loaded = [(tz, wz) for tz, wz, _ in rows if abs(tz) > 0.005]
    assert len(loaded) > 10 and all(tz * wz < 0 for tz, wz in loaded)  # it turns the way that unloads it
    yaw = np.array([y for _, _, y in rows])
    assert yaw[0] > 1.9 and abs(yaw[-1]) < 0.7  # into the USB's yaw clearance
    assert np.all(np.diff(yaw) <= 1e-3)  # steadily, never back


def test_rx_ry_are_not_commandable_the_tilt_is_held_by_the_impedance() -> None:
    """The action space is (vx, vy, vz, wz): the baseline regulates what it can and the tilt stays small."""
    env, obs, info = on_the_panel()
    assert env.action_space.shape == (4,)
    tilts = []
    run(env, tuned(), obs, info, 100, lambda b, p, i, e: tilts.append(np.abs(e.physics.qpos[4:6]).max()))
    assert max(tilts) < math.radians(0.5)


@pytest.mark.parametrize("condition", ["perturbation", "rot45"])
def test_the_spiral_grows_in_the_board_plane(condition: str) -> None:
    """Around the contact point the base-frame path spirals outward at constant height above the board."""
    env, obs, info = on_the_panel(condition, dx=0.009)
    policy = tuned()
    path = []

    def log(seen, p, i, e):
        if p.phase == "spiral":
            path.append(e.tcp_pose_abs()[:3])

    run(env, policy, obs, info, 110, log)
    assert policy.phase == "spiral" and len(path) > 80
    xyz = np.array(path)
    rel = xyz - xyz[0]
    radius = np.hypot(rel[:, 0], rel[:, 1])
    thirds = [part.mean() for part in np.array_split(radius, 3)]
    assert 0 < thirds[0] < thirds[1] < thirds[2] and radius.max() > 0.002
    assert np.ptp(xyz[:, 2]) < 0.1 * radius.max()  # the motion lies in the board plane (normal: base z)
    # the turn angle covers full revolutions around the contact point
    ang = np.unwrap(np.arctan2(rel[5:, 1], rel[5:, 0]))
    assert abs(ang[-1] - ang[0]) > 4 * math.pi


def test_search_stops_when_the_travel_along_the_normal_passes_its_threshold() -> None:
    env = InsertionEnv("nist-usb", "pose-ft", sensor_noise=False)
    obs, info = env.reset(seed=0, options={"offset": (0.0015, 0.001, 0.0, math.radians(1.0))})
    policy = tuned()
    rows = []
    info = run(env, policy, obs, info, 200,
               lambda seen, p, i, e: rows.append((p.phase, p.z_contact - seen["state"][2])))
    assert info["success"]
    switch = next(k for k, (phase, _) in enumerate(rows) if phase == "insert")
    assert rows[switch - 1][0] == "spiral" and rows[switch][1] > policy.cfg.insert_travel
    assert all(travel <= policy.cfg.insert_travel for phase, travel in rows[:switch] if phase == "spiral")


class _LegacySpiral:
    """The spiral search as it was before the vendor tuning (reference for the untuned defaults)."""

    def __init__(self, c: SpiralConfig) -> None:
        self.c, self.phase, self.theta, self.center, self.z_contact = c, "approach", 0.0, np.zeros(2), 0.0

    def act(self, s: np.ndarray) -> np.ndarray:
        c, p, press, a = self.c, s[:3], -(s[14] - 0.196), np.zeros(4)
        if self.phase == "approach":
            a[2] = -c.approach_speed
            if press > c.contact_force:
                self.phase, self.center, self.z_contact = "spiral", p[:2].copy(), p[2]
        elif self.phase == "spiral":
            r = c.pitch * self.theta / (2 * math.pi)
            if r > c.max_radius:
                self.theta, r = 0.0, 0.0
            self.theta += c.spiral_speed / c.control_hz / max(r, c.pitch)
            goal = self.center + r * np.array([math.cos(self.theta), math.sin(self.theta)])
            a[:2] = np.clip(c.control_hz * (goal - p[:2]) / c.max_lin_speed, -1.0, 1.0)
            a[2] = np.clip(-c.force_gain * (c.target_force - press), -1.0, 1.0)
            if self.z_contact - p[2] > c.insert_travel:
                self.phase = "insert"
        else:
            a[2] = -1.0
        a[3] = np.clip(-c.torque_gain * s[17], -1.0, 1.0)
        return a.astype(np.float32)


def test_untuned_defaults_reproduce_the_former_spiral_exactly() -> None:
    """``make demo`` evaluates the untuned spiral: its actions are the former baseline's, bit for bit."""
    env = InsertionEnv("nist-usb", "pose-ft", sensor_noise=False)
    for k, offset in enumerate([(0.0012, -0.0008, 0.0, 0.01), (0.0, 0.0, 0.0, 0.0)]):
        obs, info = env.reset(seed=k, options={"offset": offset})
        new, old = SpiralSearch(SpiralConfig()), _LegacySpiral(SpiralConfig())
        new.reset(np.random.default_rng(0), info)
        for _ in range(120):
            a, _ = new.act(obs, info)
            np.testing.assert_array_equal(np.abs(a), np.abs(old.act(info["state"])))
            assert new.phase == old.phase
            obs, _, term, trunc, info = env.step(a)
            if term or trunc:
                break


def test_spiral_config_validation() -> None:
    with pytest.raises(ConfigError, match="spiral.pitch"):
        SpiralConfig(pitch=0.0)
    with pytest.raises(ConfigError, match="spiral.drop_depth"):
        SpiralConfig(drop_depth=0.002)
    with pytest.raises(ConfigError, match="spiral.yaw_spring"):
        SpiralConfig(yaw_spring=-1.0)
    with pytest.raises(ConfigError, match="spiral.hold_compliance"):
        SpiralConfig(hold_compliance=-0.1)
    with pytest.raises(ConfigError, match="spiral.stall_force"):
        SpiralConfig(stall_force=0.0)


def _spiral_in_contact(policy: SpiralSearch, lateral: tuple[float, float], depth: float = 0.0):
    """Put ``policy`` in its spiral phase at the origin (no settle) and act once on a state whose tip is
    ``depth`` below the contact height and whose F/T reads ``lateral`` (N) in x/y; returns (action, policy)."""
    state = np.zeros(18)
    state[14] = -10.0  # pressing at the target force
    policy.reset(np.random.default_rng(0), {"state": state})
    policy.phase, policy.center, policy.z_contact, policy.settle, policy.theta = "spiral", np.zeros(2), 0.0, 0, 3.0
    state = state.copy()
    state[2] = -depth
    state[12], state[13] = lateral
    a, _ = policy.act(state.astype(np.float32), {"state": state})
    return a, policy


def test_a_hold_yields_to_the_lead_in_instead_of_servoing_to_the_spiral_point() -> None:
    """After a drop the plug moves with the board's lateral push (minus the F/T reading), not to the goal."""
    a, p = _spiral_in_contact(tuned(), (2.0, -1.0), depth=0.00025)
    assert p.theta == 3.0 and p.held == 1
    assert a[0] == pytest.approx(-0.2, abs=1e-6) and a[1] == pytest.approx(0.1, abs=1e-6)
    a, p = _spiral_in_contact(tuned(hold_compliance=0.0), (2.0, -1.0), depth=0.00025)
    goal = p.cfg.pitch * 3.0 / (2 * math.pi) * np.array([math.cos(3.0), math.sin(3.0)])
    assert np.allclose(a[:2], np.clip(goal * p.cfg.control_hz / p.cfg.max_lin_speed, -1, 1), atol=1e-6)


def test_a_catch_on_an_edge_pauses_the_spiral_and_yields() -> None:
    """Above ``stall_force`` of lateral force the spiral stops advancing and the plug yields; below, it goes on."""
    a, p = _spiral_in_contact(tuned(stall_force=5.0), (4.0, -4.0))
    assert p.theta == 3.0 and a[0] < 0 < a[1]
    _, p = _spiral_in_contact(tuned(stall_force=5.0), (3.0, -3.0))
    assert p.theta > 3.0
    _, p = _spiral_in_contact(tuned(), (4.0, -4.0))  # USB's tuning has no stall rule
    assert p.theta > 3.0


def test_the_yaw_search_feed_forward_commands_the_yaw_targets_rate() -> None:
    """With ``yaw_search_ff`` the rz action adds the oscillation's rate (at ``max_rot_speed`` per unit action),
    so the plug sweeps the whole amplitude instead of a third of it through the yaw spring's lag."""
    cfg = dict(yaw_search=0.04, yaw_search_hz=0.15, yaw_spring=10.0, torque_gain=0.0, max_rot_speed=0.05)
    a_ff, p = _spiral_in_contact(tuned(**cfg, yaw_search_ff=True), (0.0, 0.0))
    a_no, _ = _spiral_in_contact(tuned(**cfg), (0.0, 0.0))
    w = 2 * math.pi * 0.15
    t = p.t_search / p.cfg.control_hz
    assert a_no[3] == pytest.approx(10.0 * 0.04 * math.sin(w * t), abs=1e-6)
    assert a_ff[3] - a_no[3] == pytest.approx(0.04 * w * math.cos(w * t) / 0.05, abs=1e-6)
    assert make_scripted_policy("spiral", get_task("nist-waterproof")).cfg.max_rot_speed == get_task(
        "nist-waterproof").max_rot_speed
    with pytest.raises(ConfigError, match="spiral.max_rot_speed"):
        SpiralConfig(max_rot_speed=0.0)
