"""Tasks as data: which sockets sit where on the board, conditions, motion and limits, compiled into one MJCF
scene (``insertion.xml``).

A task is a frozen :class:`TaskSpec`. Its sockets come from :mod:`shield_data.sim_collect.sockets` (the
geometry -> MJCF code: ``RectSocket``, ``PolygonSocket`` for trapezoids and other convex outlines,
``RoundKeyedSocket`` for a keyed round bore); this module fills the scene template from the spec. A condition
(:data:`CONDITIONS`) is a function from a spec to a spec: ``rot45`` moves the target socket to another board
location and turns it 45 degrees, ``moving`` drives the board on slide joints. Nothing here runs physics.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import string
from collections.abc import Callable

import mujoco

from shield_data.errors import ConfigError, UnknownTaskError
from shield_data.geometry import yaw_quat
from shield_data.sim_collect.gym_ids import ENV_IDS
from shield_data.sim_collect.sockets import (
    AnySocket,
    PolygonSocket,
    RectSocket,
    RoundKeyedSocket,
    fmt_g9,
    fmt_g17,
)

__all__ = [
    "CONDITIONS", "DSUB", "HDMI", "KEYWAY", "NIST_ALT", "NIST_MOUNTS", "TASKS", "USB_A", "WATERPROOF",
    "AnySocket", "BoardDrive", "CameraSpec", "CircleMotion", "Mount", "PolygonSocket", "RectSocket",
    "RoundKeyedSocket", "TaskSpec", "WanderMotion", "apply_condition", "get_task", "supported_pairs",
]

_SCENE = pathlib.Path(__file__).with_name("insertion.xml")


# -------------------------------------------------------------------------------------- the board
@dataclasses.dataclass(frozen=True)
class Mount:
    """A socket fixed on the board at (x, y, z) in the board frame, turned by ``yaw`` about the normal."""

    name: str
    socket: AnySocket
    pos: tuple[float, float, float]
    yaw: float = 0.0


@dataclasses.dataclass(frozen=True)
class CameraSpec:
    """The wrist camera in the plug frame: position (m), ``xyaxes`` orientation, vertical field of view (deg).

    ``pos`` z is measured from the plug's top (the plug length is added when the scene is built)."""

    pos: tuple[float, float, float] = (0.0, -0.05, 0.02)
    xyaxes: tuple[float, ...] = (1, 0, 0, 0, 0.669, 0.743)  # looking at the plug tip, 42 degrees off the axis
    fovy: float = 60.0


@dataclasses.dataclass(frozen=True)
class WanderMotion:
    """The board wanders on a smooth random path (the NIST ``moving`` condition, a person moving the board).

    Per axis, the offset of the hole from the reset pose follows A sin(w t + phi) with A in [|sigma|, eps],
    w/2pi in ``freq_hz`` and phi set so the board starts at rest position: the relative transformation
    between the start state and the goal stays within the training perturbation range the whole episode.
    """

    freq_hz: tuple[float, float] = (0.15, 0.4)
    kind: str = "wander"


@dataclasses.dataclass(frozen=True)
class CircleMotion:
    """The socket starts at a random position within +-``socket_range`` (x, y) and moves on a circle of random
    radius in the board plane at a random speed up to ``socket_speed`` (the HDMI challenge). Both bounds are
    curriculum knobs, overridable per episode by the reset options of the same names."""

    socket_range: float = 0.06
    socket_speed: float = 0.025
    radius: tuple[float, float] = (0.01, 0.03)
    kind: str = "circle"


@dataclasses.dataclass(frozen=True)
class BoardDrive:
    """The board's slide joints and their impedance actuators (joint-driven motion, never mocap)."""

    mass: float = 1.0
    kp: float = 1.0e5
    force: float = 500.0
    travel: float = 0.15


# ---------------------------------------------------------------------------------------- TaskSpec
@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything that makes one insertion task: geometry, nominal pose, randomisation, limits.

    Poses are (x, y, z, rz) offsets; the nominal pose puts the plug tip ``nominal_height`` above the aligned
    socket mouth. ``epsilon`` is the reset perturbation bound per axis (paper Alg. 2): reset = nominal +
    U[-eps, eps]. The wrist (the robot's Cartesian frame) keeps the base axes; the socket's yaw is the
    nominal rz, so a turned socket is reached by turning the plug, as on a real robot.

    Solver data: ``timestep``, ``solref``, ``solimp``, ``iterations``; ``ccd_tolerance`` for plugs that are
    meshes or cylinders (MuJoCo's 1e-6 m default is coarse against 10 um contacts and sometimes reports a
    sideways millimetre "penetration" at an edge). Health: ``penetration_limit`` (m) and ``max_speed``
    (m/s; 25x that in rad/s) end an episode as a sim fault.
    """

    name: str
    gym_id: str
    description: str
    socket: AnySocket = RectSocket()
    socket_pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    socket_yaw: float = 0.0
    nominal_height: float = 0.005
    epsilon: tuple[float, float, float, float] = (0.002, 0.002, 0.001, 0.0)
    max_lin_speed: float = 0.02
    max_rot_speed: float = 0.05  # rad/s: 1-2 deg of yaw already jams a 0.1 mm-per-side plug
    episode_s: float = 10.0
    control_hz: float = 20.0
    timestep: float = 0.001
    success_tol: float = 0.001
    workspace_margin: float = 0.004
    workspace_xy: float | None = None
    max_target_gap: float = 0.005
    force_limit: float = 45.0
    torque_limit: float = math.inf
    kp_lin: float = 2000.0
    kp_rot: float = 100.0
    f_lin: float = 40.0
    f_rot: float = 4.0
    lin_armature: float = 0.5
    rot_armature: float = 1e-3
    friction: float = 0.3
    solref: tuple[float, float] = (0.005, 1.0)
    solimp: tuple[float, float, float] = (0.95, 0.99, 0.0005)
    iterations: int = 50
    ls_iterations: int = 20
    multiccd: bool = False
    ccd_tolerance: float | None = None
    penetration_limit: float = 5e-4
    max_speed: float = 2.0
    fixtures: tuple[Mount, ...] = ()
    alt_mount: tuple[float, float, float, float] | None = None
    motion: WanderMotion | CircleMotion | None = None
    drive: BoardDrive = BoardDrive()
    camera: CameraSpec = CameraSpec()
    condition: str = "perturbation"
    modality: str = "pose-ft"
    demo: tuple[tuple[str, object], ...] = ()
    spiral: tuple[tuple[str, object], ...] = ()

    def __post_init__(self) -> None:
        if len(self.epsilon) != 4 or any(e < 0 for e in self.epsilon):
            raise ConfigError("epsilon", self.epsilon, "needs 4 non-negative bounds (x, y, z, rz)")
        n = self.control_hz * self.timestep
        if abs(round(1 / n) - 1 / n) > 1e-9:
            raise ConfigError("control_hz", self.control_hz, f"must divide the physics rate 1/{self.timestep}")
        if self.solref[0] < 2 * self.timestep:
            raise ConfigError("solref", self.solref, f"time constant must be >= 2 * timestep ({self.timestep})")

    @property
    def nstep(self) -> int:
        return int(round(1.0 / (self.control_hz * self.timestep)))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_s * self.control_hz))

    @property
    def moving(self) -> bool:
        return self.motion is not None

    def wrist_pos(self) -> tuple[float, float, float]:
        """The nominal TCP position in the base frame (the wrist body's origin)."""
        sx, sy, sz = self.socket_pos
        return (sx, sy, sz + self.nominal_height)

    def mjcf(self) -> str:
        """The MJCF text of this task's scene."""
        s = self.socket
        m_lin = s.plug_length * 0 + 0.02 + self.lin_armature
        kv_lin = 2 * math.sqrt(self.kp_lin * m_lin)
        kv_rot = 2 * math.sqrt(self.kp_rot * self.rot_armature)
        yaw = self.socket_yaw
        q = yaw_quat(yaw)
        sz = self.socket_pos[2]
        assets = [s.assets_xml()]
        fixtures = []
        for k, mnt in enumerate(self.fixtures):
            pre = f"fixture{k}"  # fixtures are sockets only: their plugs (and plug meshes) are not in the scene
            fixtures.append(f'      <body name="{pre}_{mnt.name}" pos="{fmt_g17(mnt.pos)}" quat="{fmt_g17(yaw_quat(mnt.yaw))}">\n'
                            f"{mnt.socket.geoms_xml(prefix=pre, indent=8)}\n      </body>")
        board_joints = board_act = ""
        if self.motion is not None:
            dr = self.drive
            kv = 2 * math.sqrt(dr.kp * dr.mass)
            board_joints = (
                f'      <inertial pos="0 0 0" mass="{dr.mass:.6g}" diaginertia="0.01 0.01 0.01"/>\n'
                f'      <joint name="board_x" type="slide" axis="1 0 0" armature="0" damping="0"/>\n'
                f'      <joint name="board_y" type="slide" axis="0 1 0" armature="0" damping="0"/>'
            )
            board_act = "\n".join(
                f'    <intvelocity name="a{j}" joint="{j}" kp="{dr.kp:.6g}" kv="{kv:.6g}" '
                f'actrange="-{dr.travel:.6g} {dr.travel:.6g}" forcerange="-{dr.force:.6g} {dr.force:.6g}"/>'
                for j in ("board_x", "board_y"))
        asset_text = "\n".join(a for a in assets if a)
        cam = self.camera
        return string.Template(_SCENE.read_text()).substitute(
            model_name=self.name,
            timestep=self.timestep,
            iterations=self.iterations,
            ls_iterations=self.ls_iterations,
            flags=' multiccd="enable"' if self.multiccd else "",
            ccd="" if self.ccd_tolerance is None else f' ccd_tolerance="{self.ccd_tolerance:.3g}"',
            memory="2M",
            offwidth=256,
            offheight=256,
            assets=f"  <asset>\n{asset_text}\n  </asset>" if asset_text else "",
            solref=f"{self.solref[0]:.6g} {self.solref[1]:.6g}",
            solimp=" ".join(f"{v:.6g}" for v in self.solimp),
            friction=self.friction,
            lin_armature=self.lin_armature,
            rot_armature=self.rot_armature,
            floor_z=sz - s.depth - 0.004,
            board_joints=board_joints,
            socket_pos=fmt_g17(self.socket_pos),
            socket_quat=fmt_g17(q),
            socket_geoms=s.geoms_xml(),
            fixtures="\n".join(fixtures),
            wrist_pos=fmt_g17(self.wrist_pos()),
            plug_com_z=s.plug_length / 2,
            plug_mass=0.02,
            plug_geoms=s.plug_xml(),
            ft_z=s.plug_length,
            cam_pos=fmt_g9((cam.pos[0], cam.pos[1], s.plug_length + cam.pos[2])),
            cam_xyaxes=" ".join(f"{v:g}" for v in cam.xyaxes),
            cam_fovy=f"{cam.fovy:g}",
            kp_lin=self.kp_lin,
            kv_lin=f"{kv_lin:.6g}",
            kp_rot=self.kp_rot,
            kv_rot=f"{kv_rot:.6g}",
            act_lin=max(0.05, 2 * (self.workspace_xy or 0.0), self.nominal_height + 0.03),
            act_rot=0.5,
            act_rz_lo=f"{yaw - 0.5:.9g}",
            act_rz_hi=f"{yaw + 0.5:.9g}",
            f_lin=self.f_lin,
            f_rot=self.f_rot,
            board_actuators=board_act,
            nstep=self.nstep,
        )

    def compile(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(self.mjcf())

    def replace(self, **changes: object) -> TaskSpec:
        return dataclasses.replace(self, **changes)


# -------------------------------------------------------------------------------------- conditions
def _rot45(spec: TaskSpec) -> TaskSpec:
    if spec.alt_mount is None:
        raise ConfigError("condition", "rot45", f"task {spec.name} has no second board location")
    x, y, z, yaw = spec.alt_mount
    return spec.replace(socket_pos=(x, y, z), socket_yaw=yaw, condition="rot45")


def _moving(spec: TaskSpec) -> TaskSpec:
    if spec.motion is not None:
        raise ConfigError("condition", "moving", f"task {spec.name} moves its socket already")
    return spec.replace(motion=WanderMotion(), condition="moving")


CONDITIONS: dict[str, Callable[[TaskSpec], TaskSpec]] = {
    "perturbation": lambda spec: spec,
    "rot45": _rot45,
    "moving": _moving,
}
"""Evaluation conditions by name (paper Table I and Sec. VI-A): the training condition ``perturbation``
(reset noise only); ``rot45``, the socket at another board location turned 45 degrees about the board
normal; ``moving``, the board moving on a smooth random path within the perturbation range."""


def supported_pairs() -> list[tuple[str, str]]:
    """Every (task name, condition name) pair of the registry that ``apply_condition`` accepts."""
    out = []
    for name, spec in TASKS.items():
        for condition in CONDITIONS:
            try:
                apply_condition(spec, condition)
            except ConfigError:
                continue
            out.append((name, condition))
    return out


def apply_condition(spec: TaskSpec, condition: str) -> TaskSpec:
    """The spec of ``spec`` under a named condition; raises ConfigError for an unknown or unsupported one."""
    try:
        fn = CONDITIONS[condition]
    except KeyError:
        raise ConfigError("condition", condition, f"unknown condition; known: {', '.join(CONDITIONS)}") from None
    if condition != "perturbation" and spec.condition != "perturbation":
        raise ConfigError("condition", condition, f"spec is under condition {spec.condition!r} already")
    return fn(spec)


# ------------------------------------------------------------------------------------ the connectors
USB_A = RectSocket()
"""USB-A receptacle: 12.0 x 4.5 mm, 0.2 mm clearance, 10 mm deep, 0.8 mm chamfer."""


def _dsub_outline(top: float = 0.0163, height: float = 0.0079, side_deg: float = 10.0) -> tuple:
    bottom = top - 2 * height * math.tan(math.radians(side_deg))
    h = height / 2
    return ((-bottom / 2, -h), (bottom / 2, -h), (top / 2, h), (-top / 2, h))


DSUB = PolygonSocket(outline=_dsub_outline(), clearance=0.0003, depth=0.006, chamfer=0.0005)
"""D-sub (DE-9) shell: trapezoid 16.3 mm wide at the top, 7.9 mm high, sides 10 degrees off vertical;
0.3 mm clearance, 6 mm deep, 0.5 mm chamfer."""

WATERPROOF = RoundKeyedSocket()
"""Waterproof circular connector: 10 mm bore, 0.3 mm clearance, 1.6 mm key slot (0.2 mm key clearance,
0.12 mm lead on the key tip: about 2 degrees of yaw tolerance),
8 mm deep, 0.5 mm chamfer."""


def _hdmi_outline(width: float = 0.014, height: float = 0.0045, cut: float = 0.0013) -> tuple:
    w, h = width / 2, height / 2
    return ((-w + cut, -h), (w - cut, -h), (w, -h + cut), (w, h), (-w, h), (-w, -h + cut))


HDMI = PolygonSocket(outline=_hdmi_outline(), clearance=0.0003, depth=0.008, chamfer=0.0006, panel_half=0.02)
"""HDMI type-A receptacle: 14.0 x 4.5 mm with 1.3 mm corner cuts, 0.3 mm clearance, 8 mm deep."""

KEYWAY = RectSocket(hole=(0.0021, 0.0080), clearance=0.0002, depth=0.020, chamfer=0.0003, panel_half=0.03,
                    plug_length=0.03)
"""Lock keyway: a 2.1 x 8.0 mm slot 20 mm deep with a 0.3 mm bevel; the key blade is 1.9 x 7.8 mm."""

NIST_MOUNTS: dict[str, Mount] = {
    "usb-a": Mount("usb-a", USB_A, (0.0, 0.0, 0.0)),
    "dsub": Mount("dsub", DSUB, (0.1, 0.0, 0.0)),
    "waterproof": Mount("waterproof", WATERPROOF, (-0.1, 0.0, 0.0)),
}
"""The NIST board's sockets in the board frame (the base frame at rest); each task inserts into one."""

NIST_ALT: dict[str, tuple[float, float, float, float]] = {
    "usb-a": (0.0, 0.1, 0.0, math.pi / 4),
    "dsub": (0.1, 0.1, 0.0, math.pi / 4),
    "waterproof": (-0.1, 0.1, 0.0, math.pi / 4),
}
"""The second board location of each socket for the ``rot45`` condition: (x, y, z, yaw)."""


NIST_EPSILON = (0.002, 0.002, 0.001, math.radians(2.0))
"""The NIST tasks' reset perturbation bound: +-2 mm x/y, +-1 mm z and the vendor protocol's +-2 deg yaw error."""
NIST_DEMO = (("yaw_gain", 2.0),)
"""What every NIST demonstrator does: the operator aligns the plug's yaw with the socket's by eye."""


def _nist(name: str, mount: str, description: str, demo: tuple = (), **kw: object) -> TaskSpec:
    m = NIST_MOUNTS[mount]
    others = tuple(v for k, v in NIST_MOUNTS.items() if k != mount)
    return TaskSpec(name=name, gym_id=ENV_IDS[name], description=description, socket=m.socket, socket_pos=m.pos,
                    socket_yaw=m.yaw, fixtures=others, alt_mount=NIST_ALT[mount], epsilon=NIST_EPSILON,
                    demo=NIST_DEMO + tuple(demo), **kw)  # type: ignore[arg-type]


TASKS: dict[str, TaskSpec] = {
    "nist-usb": _nist("nist-usb", "usb-a",
                      "Insert the grasped USB-A plug into the NIST board's USB socket.",
                      spiral=(("target_force", 10.0), ("yaw_spring", 10.0), ("drop_depth", 0.0002),
                              ("dwell_s", 1.5), ("hold_compliance", 0.1), ("tare", True))),
    "nist-dsub": _nist("nist-dsub", "dsub",
                       "Insert the grasped D-sub plug into the NIST board's D-sub socket.", ccd_tolerance=1e-9,
                       demo=(("search_max_radius", 0.0015),),  # restart the search: 500/500 with sensor noise
                       spiral=(("target_force", 10.0), ("yaw_spring", 10.0), ("drop_depth", 0.0002),
                               ("dwell_s", 2.0), ("pitch", 0.0004), ("hold_compliance", 0.1),
                               ("stall_force", 5.0), ("tare", True))),
    "nist-waterproof": _nist("nist-waterproof", "waterproof",
                             "Insert the grasped keyed waterproof plug into the NIST board's round socket.",
                             ccd_tolerance=1e-9, demo=(("settle_depth", 0.0002), ("settle_wiggle", 0.00015),
                                                       ("search_max_radius", 0.0015),
                                                       ("lead", 1.3)),  # moving: lead the arm's lag
                             spiral=(("target_force", 10.0), ("yaw_spring", 10.0), ("drop_depth", 0.0002),
                                     ("dwell_s", 1.5), ("pitch", 0.0003), ("hold_compliance", 0.1),
                                     ("stall_force", 5.0), ("yaw_search", 0.04), ("yaw_search_hz", 0.15),
                                     ("yaw_search_ff", True), ("tare", True))),
    "hdmi-moving": TaskSpec(
        name="hdmi-moving", gym_id=ENV_IDS["hdmi-moving"],
        description="Insert the grasped HDMI plug into a socket moving on a random circle.",
        socket=HDMI, nominal_height=0.15, epsilon=(0.0, 0.0, 0.0, 0.0), max_lin_speed=0.25,
        episode_s=10.0, workspace_xy=0.1, max_target_gap=0.012, motion=CircleMotion(), ccd_tolerance=1e-9,
        modality="vision-ft",
        camera=CameraSpec(pos=(0.0, -0.02, 0.01), xyaxes=(1, 0, 0, 0, 0.94, 0.342), fovy=75.0),
        demo=(("hole_noise", 0.0003), ("gain", 6.0), ("hover", (0.003, 0.005)), ("align_tol", 0.0006),
              ("action_noise", 0.01),
              ("lead", 1.0)),
    ),
    "key-lock": TaskSpec(
        name="key-lock", gym_id=ENV_IDS["key-lock"],
        description="Insert the grasped key into the lock's keyway from 5 cm away.",
        socket=KEYWAY, nominal_height=0.05, epsilon=(0.01, 0.01, 0.0, 0.0), max_lin_speed=0.03,
        episode_s=15.0, timestep=0.0005, solref=(0.002, 1.0), solimp=(0.97, 0.995, 0.0002),
        iterations=100, ls_iterations=30, penetration_limit=3e-4, force_limit=30.0, torque_limit=1.5,
        demo=(("hole_noise", 0.0002), ("search_pitch", 0.0002), ("contact_force", 1.5),
              ("align_tol", 0.0006),  # the arm lags a moving lock by more than 0.3 mm: it never descended
              ("search_max_radius", 0.0015)),  # restart the search instead of circling away for good
    ),
}


def get_task(name: str) -> TaskSpec:
    """The registered task of this CLI name; raises UnknownTaskError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownTaskError(name, list(TASKS)) from None
