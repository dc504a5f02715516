"""Policies that ship with the sim: a noisy scripted demonstrator and the integrator's spiral search.

Every policy maps (observation, info) to (normalised action, ActionSource). ``info["state"]`` is the full
``observation.state`` vector (schema.STATE_NAMES). Only the demonstrator, standing in for a human who can
see the socket, reads the privileged ``info["hole_rel"]``; the spiral search uses pose and F/T only.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Protocol

import numpy as np

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource

GRAVITY_FZ = 0.196
"""The plug's weight as the wrist F/T reads it at rest (N); the baselines and the corrector tare it."""


class Policy(Protocol):
    """A controller of the insertion env. ``reset`` gets the episode's own generator."""

    name: str

    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None: ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, ActionSource]: ...


def servo(target: np.ndarray, pos: np.ndarray, gain: float, vmax: float) -> np.ndarray:
    """Normalised velocity that moves ``pos`` towards ``target`` with a proportional gain (1/s)."""
    return np.clip(gain * (target - pos) / vmax, -1.0, 1.0)


@dataclasses.dataclass
class DemonstratorConfig:
    """A human-like teleoperator: a noisy estimate of the hole, approach, descend, small search on contact.

    Attributes:
        hole_noise: std of the operator's estimate of the hole position in x/y (m).
        action_noise: std of the hand jitter added to every normalised action.
        max_lin_speed: the env's speed that action 1.0 means (m/s), for the servo gain.
        search_pitch: radius growth of the search circle per revolution (m).
        gain: proportional servo gain (1/s).
        contact_force: press force (N) that ends the descent and starts the search.
        hover: range of the height above the mouth the operator aligns at (m), drawn per episode.
        align_tol: x/y error (m) below which the operator starts descending.
        track: follow the hole every step (a moving socket) instead of fixing it at the reset.
        lead: feed-forward of the hole's estimated velocity (0: none, 1: full), when tracking.
        control_hz: the env's control rate, for the velocity estimate.
        settle_depth: during the search, a drop below the mouth deeper than this (m) makes the operator stop
            circling and press for up to ``settle_steps`` steps, letting the lead-in centre the plug
            (None: never; a person feels the drop).
        settle_steps: how long to press after such a drop before circling on.
        settle_wiggle: radius (m) of the small circles the operator wiggles in while pressing after a drop
            (finds a key slot); 0 holds still.
        search_max_radius: the search restarts from the estimate beyond this radius (m); None: never.
        yaw_gain: the operator turns the plug toward the socket's yaw (``info["hole_yaw_rel"]``), which a
            person sees, at this gain (1/s); 0: no yaw command beyond the hand jitter.
        max_rot_speed: the env's rz speed that action 1.0 means (rad/s), for the yaw servo.
    """

    hole_noise: float = 0.0004
    action_noise: float = 0.06
    max_lin_speed: float = 0.02
    search_pitch: float = 0.0003
    gain: float = 5.0
    contact_force: float = 2.0
    hover: tuple[float, float] = (0.001, 0.002)
    align_tol: float = 0.0003
    track: bool = False
    lead: float = 1.0
    control_hz: float = 20.0
    settle_depth: float | None = None
    settle_steps: int = 12
    settle_wiggle: float = 0.0
    search_max_radius: float | None = None
    yaw_gain: float = 0.0
    max_rot_speed: float = 0.05


class HoleVelocity:
    """How a person follows a moving socket: a smoothed finite difference of the (privileged) hole position
    between control steps, in the reset frame (m/s)."""

    def __init__(self, hole: np.ndarray, control_hz: float) -> None:
        self.last = np.asarray(hole, dtype=float)
        self.value = np.zeros(3)
        self.hz = control_hz

    def update(self, hole: np.ndarray) -> np.ndarray:
        h = np.asarray(hole, dtype=float)
        self.value = 0.5 * self.value + 0.5 * (h - self.last) * self.hz
        self.last = h
        return self.value


class ScriptedDemonstrator:
    """Noisy scripted demonstrator that stands in for the human teleoperator (ActionSource.DEMO)."""

    name = "scripted"

    def __init__(self, config: DemonstratorConfig | None = None) -> None:
        self.cfg = config or DemonstratorConfig()

    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None:
        c = self.cfg
        self.rng = rng
        h = np.asarray(info["hole_rel"], dtype=float)
        self.bias = np.array([*rng.normal(0.0, c.hole_noise, 2), 0.0])  # the operator's misjudgement
        self.est = h + self.bias
        self.phase = "align"
        self.theta = 0.0
        self.speed = rng.uniform(0.35, 0.7)  # how fast this operator descends (normalised)
        self.hover = rng.uniform(*c.hover)
        self.hole_vel = HoleVelocity(h, c.control_hz)
        self.settle = 0

    def _track(self, info: dict[str, Any]) -> np.ndarray:
        """Follow a moving hole: the estimate moves with it, and its velocity is fed forward."""
        c = self.cfg
        h = np.asarray(info["hole_rel"], dtype=float)
        vel = self.hole_vel.update(h)
        self.est = h + self.bias
        return c.lead * vel[:2] / c.max_lin_speed

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, ActionSource]:
        c = self.cfg
        s = info["state"]
        ff = self._track(info) if c.track else 0.0
        p, fz = s[:3], s[14] - GRAVITY_FZ
        depth = self.est[2] - p[2]  # how far the tip is below the hole mouth
        a = np.zeros(4)
        target = self.est[:2]
        if self.phase == "align":
            a[:2] = servo(target, p[:2], c.gain, c.max_lin_speed)
            a[2] = servo(self.est[2] + self.hover, p[2], c.gain, c.max_lin_speed)[()]
            if np.max(np.abs(target - p[:2])) < c.align_tol:
                self.phase = "descend"
        elif self.phase == "descend":
            a[:2] = servo(target, p[:2], c.gain, c.max_lin_speed)
            a[2] = -self.speed
            if depth > 0.0015:
                self.phase = "insert"
            elif -fz > c.contact_force:
                self.phase = "search"
        elif self.phase == "search" and c.settle_depth is not None and depth > c.settle_depth and (
                self.settle < c.settle_steps):
            if self.settle == 0:
                self.settle_at = p[:2].copy()
            self.settle += 1  # it dropped into the lead-in: press and let the chamfer centre it
            if c.settle_wiggle > 0:
                w = 0.9 * self.settle
                goal = self.settle_at + c.settle_wiggle * np.array([math.cos(w), math.sin(w)])
                a[:2] = servo(goal, p[:2], 2 * c.gain, c.max_lin_speed)
            else:
                a[:2] = 0.0
            a[2] = -0.3
            if depth > 0.0015:
                self.phase = "insert"
        elif self.phase == "search":
            if c.settle_depth is not None and depth <= c.settle_depth:
                self.settle = 0
            # Small circles of growing radius around the estimate while pressing lightly, as a person would.
            r = c.search_pitch * (1.0 + self.theta / (2 * math.pi))
            if c.search_max_radius is not None and r > c.search_max_radius:
                self.theta, r = 0.0, c.search_pitch
            self.theta += 0.5
            goal = target + r * np.array([math.cos(self.theta), math.sin(self.theta)])
            a[:2] = servo(goal, p[:2], 2 * c.gain, c.max_lin_speed)
            a[2] = -0.15 if -fz < 4.0 else 0.05
            if depth > 0.0015:
                self.phase = "insert"
        else:  # insert
            a[:2] = 0.0
            a[2] = -1.0
        if c.track:
            a[:2] += ff
        a[:3] += self.rng.normal(0.0, c.action_noise, 3)
        a[3] = self.rng.normal(0.0, c.action_noise / 4)
        if c.yaw_gain:  # the vendor protocol's yaw error: align by eye (s[5] is the relative rz)
            a[3] += c.yaw_gain * (float(info["hole_yaw_rel"]) - s[5]) / c.max_rot_speed
        return np.clip(a, -1.0, 1.0).astype(np.float32), ActionSource.DEMO


@dataclasses.dataclass
class SpiralConfig:
    """The integrator's spiral search with force regulation (paper Sec. V-B, the vendors' approach after
    ABB's force-control manual): from the pre-contact pose (the reset pose), move along the board normal
    until ``contact_force``; then regulate the normal force at ``target_force`` and the torque to 0 while
    searching on an Archimedean spiral in the board plane; the search stops when the travel along the normal
    past the contact height exceeds ``insert_travel``, and the plug is pushed home.

    The defaults are the untuned baseline (what ``make demo`` measures); each task's vendor tuning is data
    in the task registry (``TaskSpec.spiral``). The env commands x, y, z and rz only: the rx/ry torques
    cannot be regulated to 0, the impedance controller holds the tilt instead (see docs/baseline.md).

    Attributes:
        approach_speed: normalised speed along the board normal until contact.
        contact_force: force (N) along the normal that ends the approach.
        target_force: normal force (N) regulated during the spiral.
        force_gain: normalised velocity per N of force error.
        torque_gain: normalised rz velocity per N*m of torque about the normal (regulates it to 0).
        pitch: radius growth per revolution of the Archimedean spiral (m); keep it <= the capture width.
        spiral_speed: tangential speed along the spiral (m/s).
        insert_travel: travel along the normal past the contact height that counts as found (m).
        max_radius: the spiral restarts from the centre beyond this radius (m).
        max_lin_speed: the env's speed that action 1.0 means (m/s).
        control_hz: the env's control rate (Hz).
        lateral_compliance: normalised board-plane velocity per N of lateral contact force, added to the
            spiral's servo so the plug yields to the chamfer's push (0: stiff, as the untuned baseline).
        drop_depth: travel along the normal past the contact height (m) that means the tip dropped into the
            lead-in: the spiral then holds its point for up to ``dwell_s`` while the force, torque and
            compliance regulation centre and align the plug (None: never hold).
        dwell_s: how long the spiral holds after such a drop (s), then searches on.
        contact_dwell_s: how long the spiral holds at the contact point before it starts (s): a tip that
            touched down in the lead-in is aligned by the torque regulation and slides in (0: no hold).
        yaw_spring: normalised rz velocity per rad of yaw away from the reset yaw, beside the torque
            regulation: bounds the yaw that lateral contact forces at a lever arm wind up (0: pure torque
            regulation).
        yaw_search: amplitude (rad) of a sinusoidal yaw target about the reset yaw during the spiral, for
            keyed connectors whose key must find its slot (0: none; needs ``yaw_spring`` > 0).
        yaw_search_hz: frequency of that yaw oscillation (Hz).
        yaw_search_ff: also command the yaw target's own rate (feed-forward, at ``max_rot_speed`` per unit
            action), so the plug follows the oscillation instead of lagging it through the weak yaw spring
            (whose 2 s time constant leaves about a third of the amplitude at 0.2 Hz; see docs/baseline.md).
        hold_compliance: during a hold after a drop (``drop_depth``), the spiral stops servoing to its held
            point and the plug yields to the lateral contact force instead, at this normalised board-plane
            velocity per N, so the lead-in centres it where it dropped (0: servo to the held spiral point,
            which drags a plug that lags its target out of the lead-in; see docs/baseline.md).
        stall_force: a lateral contact force (N) above which the plug is caught on an edge of the lead-in: the
            spiral then stops advancing and the plug yields to that force at ``hold_compliance`` until it
            falls below, instead of winding its target up to the gap limit and jumping past the hole when
            the edge lets go (None: never).
        tare: zero the F/T reading at the pre-contact pose (the reset), as integrators bias the sensor before
            a search, which removes the per-episode sensor bias too; False tares only the plug's weight.
    """

    approach_speed: float = 0.4
    contact_force: float = 3.0
    target_force: float = 5.0
    force_gain: float = 0.08
    torque_gain: float = 30.0  # at max_rot_speed 0.05 rad/s: 1.5 rad/s per N*m, enough to undo a 2 deg rz error
    pitch: float = 0.0005
    spiral_speed: float = 0.010
    insert_travel: float = 0.0015
    max_radius: float = 0.005
    max_lin_speed: float = 0.02
    control_hz: float = 20.0
    lateral_compliance: float = 0.0
    drop_depth: float | None = None
    dwell_s: float = 0.0
    contact_dwell_s: float = 0.0
    yaw_spring: float = 0.0
    yaw_search: float = 0.0
    yaw_search_hz: float = 0.5
    yaw_search_ff: bool = False
    max_rot_speed: float = 0.05
    tare: bool = False
    hold_compliance: float = 0.0
    stall_force: float | None = None

    def __post_init__(self) -> None:
        for name in ("approach_speed", "contact_force", "target_force", "pitch", "spiral_speed", "insert_travel",
                     "max_radius", "max_lin_speed", "control_hz", "max_rot_speed"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"spiral.{name}", v, "must be a positive number")
        for name in ("force_gain", "torque_gain", "lateral_compliance", "dwell_s", "contact_dwell_s",
                     "yaw_spring", "yaw_search", "yaw_search_hz", "hold_compliance"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"spiral.{name}", v, "must be a non-negative number")
        if self.stall_force is not None and not (math.isfinite(self.stall_force) and self.stall_force > 0):
            raise ConfigError("spiral.stall_force", self.stall_force, "must be a positive number or None")
        if self.drop_depth is not None and not 0 < self.drop_depth < self.insert_travel:
            raise ConfigError("spiral.drop_depth", self.drop_depth, f"must be in (0, insert_travel={self.insert_travel})")


class SpiralSearch:
    """The vendors' baseline: approach along the normal to a force threshold, then regulate the normal force
    and the torque to 0 while searching on an Archimedean spiral in the board plane; stop on normal travel.

    Its actions are labelled ``ActionSource.DEMO``: a spiral episode is a demonstration by a scripted
    controller, as the scripted demonstrator's is, so the learner's demonstration-aware parts (behaviour
    cloning, a demo share) see spiral demos as demos (they saw none while they were labelled the agent's).

    Frames: the observation's pose and the action are in the reset frame, whose x-y plane is the board plane
    (the board's normal is its z, in every condition: for ``rot45`` the reset frame is turned with the
    socket); the wrench is in the plug frame, turned back by the plug's relative yaw for the compliance."""

    name = "spiral"

    def __init__(self, config: SpiralConfig | None = None) -> None:
        self.cfg = config or SpiralConfig()

    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None:
        self.zero = np.array([0.0, 0.0, GRAVITY_FZ, 0.0, 0.0, 0.0])  # the F/T reading that means no contact
        if self.cfg.tare:
            self.zero = np.array(info["state"][12:18], dtype=float)
        self.phase = "approach"
        self.theta = 0.0
        self.center = np.zeros(2)
        self.z_contact = 0.0
        self.held = 0  # control steps the spiral has held at a drop
        self.settle = 0  # control steps left of the hold at the contact point
        self.t_search = 0  # control steps since contact (the yaw oscillation's clock)

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, ActionSource]:
        c = self.cfg
        s = info["state"]
        p = s[:3]
        z = self.zero
        press = -(s[14] - z[2])  # force pushing along the normal (N)
        tz = s[17] - z[5]
        a = np.zeros(4)
        if self.phase == "approach":
            a[2] = -c.approach_speed
            if press > c.contact_force:
                self.phase, self.center, self.z_contact = "spiral", p[:2].copy(), p[2]
                self.settle = round(c.contact_dwell_s * c.control_hz)
        elif self.phase == "spiral":
            travel = self.z_contact - p[2]
            hold = c.drop_depth is not None and travel > c.drop_depth and self.held < c.dwell_s * c.control_hz
            # The board's push on the plug is minus the F/T reading; the reading is in the plug frame.
            cz, sz = math.cos(s[5]), math.sin(s[5])
            wx, wy = s[12] - z[0], s[13] - z[1]
            fx, fy = cz * wx - sz * wy, sz * wx + cz * wy
            stall = (c.stall_force is not None and self.settle == 0 and not hold
                     and math.hypot(fx, fy) > c.stall_force)
            r = c.pitch * self.theta / (2 * math.pi)
            if self.settle > 0:
                self.settle -= 1
            elif hold:
                self.held += 1
            elif not stall:
                if r > c.max_radius:
                    self.theta, r = 0.0, 0.0
                self.theta += c.spiral_speed / c.control_hz / max(r, c.pitch)
                if c.drop_depth is not None and travel <= c.drop_depth:
                    self.held = 0
            goal = self.center + r * np.array([math.cos(self.theta), math.sin(self.theta)])
            yielding = (hold or stall) and c.hold_compliance > 0 and self.settle == 0
            if not yielding:
                a[:2] = servo(goal, p[:2], c.control_hz, c.max_lin_speed)
            if c.lateral_compliance > 0 or yielding:
                gain = c.hold_compliance if yielding else c.lateral_compliance
                a[:2] -= gain * np.array([fx, fy])
            a[2] = np.clip(-c.force_gain * (c.target_force - press), -1.0, 1.0)
            if travel > c.insert_travel:
                self.phase = "insert"
        else:
            a[2] = -1.0
        yaw_goal, yaw_ff = 0.0, 0.0
        if c.yaw_search > 0 and self.phase == "spiral":
            self.t_search += 1
            w = 2 * math.pi * c.yaw_search_hz
            yaw_goal = c.yaw_search * math.sin(w * self.t_search / c.control_hz)
            if c.yaw_search_ff:
                yaw_ff = c.yaw_search * w * math.cos(w * self.t_search / c.control_hz) / c.max_rot_speed
        a[3] = np.clip(-c.torque_gain * tz - c.yaw_spring * (s[5] - yaw_goal) + yaw_ff, -1.0, 1.0)
        return np.clip(a, -1.0, 1.0).astype(np.float32), ActionSource.DEMO


SCRIPTED_POLICIES = ("scripted", "spiral")
"""Names :func:`make_scripted_policy` knows (the CLI's ``--policy`` values besides run directories); each
takes field overrides of its config after a colon, ``spiral:pitch=0.0007,spiral_speed=0.015``."""


_ENV_FIELDS = ("max_lin_speed", "max_rot_speed", "control_hz")
"""Config fields that state what the env's actions mean: the task sets them, a spec may not."""


def is_scripted(spec: str) -> bool:
    """Whether ``spec`` names a shipped policy (``scripted``, ``spiral``, either with overrides)."""
    return spec.partition(":")[0] in SCRIPTED_POLICIES


def _scalar(spec: str, key: str, text: str, default: object) -> object:
    """One override's value, of its field's default's type (a number, a bool or None)."""
    low = text.strip().lower()
    if low == "none":
        return None
    if isinstance(default, bool):
        if low not in ("true", "false"):
            raise ConfigError("--policy", spec, f"{key}={text!r}: must be true or false")
        return low == "true"
    if default is not None and not isinstance(default, (int, float)):
        raise ConfigError("--policy", spec, f"{key} is not a scalar field; it cannot be set here")
    try:
        return int(text) if isinstance(default, int) else float(text)
    except ValueError:
        raise ConfigError("--policy", spec, f"{key}={text!r}: must be a number") from None


def parse_scripted(spec: str) -> tuple[str, dict[str, object]]:
    """``name[:key=value,...]`` -> (name, the overrides of its config's fields), refusing unknown fields."""
    name, _, rest = spec.partition(":")
    if name not in SCRIPTED_POLICIES:
        raise ConfigError("--policy", spec, f"not a shipped policy (one of {list(SCRIPTED_POLICIES)})")
    cls = DemonstratorConfig if name == "scripted" else SpiralConfig
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    over: dict[str, object] = {}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, text = item.partition("=")
        key = key.strip()
        if not eq or key not in defaults:
            raise ConfigError("--policy", spec, f"{item!r}: want key=value with a key among {sorted(set(defaults) - set(_ENV_FIELDS))}")
        if key in _ENV_FIELDS:
            raise ConfigError("--policy", spec, f"{key} is the env's (the task sets it), not the policy's tuning")
        over[key] = _scalar(spec, key, text, defaults[key])
    return name, over


def make_scripted_policy(spec: str, task_spec: Any) -> Policy:
    """The shipped policy ``spec`` names, parameterised by the task's speeds and its tuning data
    (``TaskSpec.demo`` / ``TaskSpec.spiral``: field overrides of the policy's config), then by the spec's own
    overrides (:func:`parse_scripted`)."""
    name, mine = parse_scripted(spec)
    if name == "scripted":
        over = dict(getattr(task_spec, "demo", ()))
        if getattr(task_spec, "motion", None) is not None:
            over.setdefault("track", True)
        if task_spec.control_hz != DemonstratorConfig.control_hz:
            over.setdefault("control_hz", task_spec.control_hz)
        over.update(mine)
        return ScriptedDemonstrator(DemonstratorConfig(**{"max_lin_speed": task_spec.max_lin_speed,
                                                          "max_rot_speed": task_spec.max_rot_speed, **over}))
    over = {"max_lin_speed": task_spec.max_lin_speed, "control_hz": task_spec.control_hz,
            "max_rot_speed": task_spec.max_rot_speed, **dict(getattr(task_spec, "spiral", ())), **mine}
    return SpiralSearch(SpiralConfig(**over))
