"""Tasks as data: socket geometry, tolerances, reset randomisation and limits, compiled into one MJCF scene."""

from __future__ import annotations

import dataclasses
import math
import pathlib
import string

import mujoco

from shield_data.errors import ConfigError, UnknownTaskError

_SCENE = pathlib.Path(__file__).with_name("insertion.xml")


@dataclasses.dataclass(frozen=True)
class RectSocket:
    """A rectangular hole (USB-A-like) in a wide top panel, with a 45-degree chamfer at its mouth.

    Attributes:
        hole: full hole size (x, y) in m.
        clearance: hole size minus plug size, per axis, in m.
        depth: hole depth from the panel top to the floor, in m.
        chamfer: chamfer width and height at the mouth, in m (0 for a sharp edge).
        panel_half: half-width of the square top panel, in m.
        plug_length: length of the plug body above its tip, in m.
    """

    hole: tuple[float, float] = (0.012, 0.0045)
    clearance: float = 0.0002
    depth: float = 0.010
    chamfer: float = 0.0008
    panel_half: float = 0.03
    plug_length: float = 0.025

    def __post_init__(self) -> None:
        if not 0 < self.clearance < min(self.hole):
            raise ConfigError("socket.clearance", self.clearance, "must be positive and smaller than the hole")
        if self.chamfer < 0 or self.depth <= 0:
            raise ConfigError("socket.chamfer/depth", (self.chamfer, self.depth), "must be >= 0 / > 0")

    @property
    def plug_half(self) -> tuple[float, float]:
        return ((self.hole[0] - self.clearance) / 2, (self.hole[1] - self.clearance) / 2)

    def geoms_xml(self) -> str:
        """Static box geoms of the socket in its own frame (panel top at z = 0, hole centred at the origin)."""
        hx, hy = self.hole[0] / 2, self.hole[1] / 2
        c, d, p = self.chamfer, self.depth, self.panel_half
        zb = -d - 0.003
        boxes: list[tuple[str, tuple, tuple, tuple]] = []  # name, pos, half-size, quat

        def frame(tag: str, ex: float, ey: float, z0: float, z1: float) -> None:
            zc, zh = (z0 + z1) / 2, (z1 - z0) / 2
            boxes.append((f"{tag}_py", (0, (ey + p) / 2, zc), (p, (p - ey) / 2, zh), (1, 0, 0, 0)))
            boxes.append((f"{tag}_ny", (0, -(ey + p) / 2, zc), (p, (p - ey) / 2, zh), (1, 0, 0, 0)))
            boxes.append((f"{tag}_px", ((ex + p) / 2, 0, zc), ((p - ex) / 2, ey, zh), (1, 0, 0, 0)))
            boxes.append((f"{tag}_nx", (-(ex + p) / 2, 0, zc), ((p - ex) / 2, ey, zh), (1, 0, 0, 0)))

        frame("wall", hx, hy, zb, -c)
        if c > 0:
            frame("top", hx + c, hy + c, -c, 0.0)
            t, a, r2 = 0.001, c / math.sqrt(2), 1 / math.sqrt(2)
            cq, sq = math.cos(math.pi / 8), math.sin(math.pi / 8)
            off = t * r2
            boxes += [
                ("chamfer_py", (0, hy + c / 2 + off, -c / 2 - off), (hx + c, a, t), (cq, sq, 0, 0)),
                ("chamfer_ny", (0, -hy - c / 2 - off, -c / 2 - off), (hx + c, a, t), (cq, -sq, 0, 0)),
                ("chamfer_px", (hx + c / 2 + off, 0, -c / 2 - off), (a, hy + c, t), (cq, 0, -sq, 0)),
                ("chamfer_nx", (-hx - c / 2 - off, 0, -c / 2 - off), (a, hy + c, t), (cq, 0, sq, 0)),
            ]
        boxes.append(("floor", (0, 0, (zb - d) / 2), (hx, hy, (-d - zb) / 2), (1, 0, 0, 0)))
        f = lambda v: " ".join(f"{x:.7g}" for x in v)  # noqa: E731
        return "\n".join(
            f'      <geom name="socket_{n}" class="socket" pos="{f(pos)}" size="{f(size)}" quat="{f(q)}"/>'
            for n, pos, size, q in boxes
        )

    def plug_xml(self) -> str:
        px, py = self.plug_half
        hl = self.plug_length / 2
        return (
            f'        <geom name="plug" type="box" size="{px:.7g} {py:.7g} {hl:.7g}" pos="0 0 {hl:.7g}" '
            f'contype="1" conaffinity="0" rgba="0.85 0.75 0.3 1" mass="0"/>\n'
            f'        <geom name="plug_shell" type="box" size="{px + 0.002:.7g} {py + 0.002:.7g} 0.006" '
            f'pos="0 0 {self.plug_length + 0.006:.7g}" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1" mass="0"/>'
        )


@dataclasses.dataclass(frozen=True)
class TaskSpec:
    """Everything that makes one insertion task: geometry, nominal pose, randomisation, limits.

    Poses are (x, y, z, rz) offsets; the nominal pose puts the plug tip ``nominal_height`` above the aligned
    socket mouth. ``epsilon`` is the reset perturbation bound per axis (paper Alg. 2): reset = nominal +
    U[-eps, eps].
    """

    name: str
    gym_id: str
    description: str
    socket: RectSocket = RectSocket()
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
    max_target_gap: float = 0.005
    force_limit: float = 45.0
    kp_lin: float = 2000.0
    kp_rot: float = 100.0
    f_lin: float = 40.0
    f_rot: float = 4.0
    lin_armature: float = 0.5
    rot_armature: float = 1e-3
    friction: float = 0.3

    def __post_init__(self) -> None:
        if len(self.epsilon) != 4 or any(e < 0 for e in self.epsilon):
            raise ConfigError("epsilon", self.epsilon, "needs 4 non-negative bounds (x, y, z, rz)")
        n = self.control_hz * self.timestep
        if abs(round(1 / n) - 1 / n) > 1e-9:
            raise ConfigError("control_hz", self.control_hz, f"must divide the physics rate 1/{self.timestep}")

    @property
    def nstep(self) -> int:
        return int(round(1.0 / (self.control_hz * self.timestep)))

    @property
    def max_steps(self) -> int:
        return int(round(self.episode_s * self.control_hz))

    def mjcf(self) -> str:
        """The MJCF text of this task's scene."""
        s = self.socket
        m_lin = s.plug_length * 0 + 0.02 + self.lin_armature
        kv_lin = 2 * math.sqrt(self.kp_lin * m_lin)
        kv_rot = 2 * math.sqrt(self.kp_rot * self.rot_armature)
        yaw = self.socket_yaw
        q = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        f = lambda v: " ".join(f"{x:.9g}" for x in v)  # noqa: E731
        sx, sy, sz = self.socket_pos
        return string.Template(_SCENE.read_text()).substitute(
            model_name=self.name,
            timestep=self.timestep,
            friction=self.friction,
            lin_armature=self.lin_armature,
            rot_armature=self.rot_armature,
            floor_z=sz - s.depth - 0.004,
            socket_pos=f(self.socket_pos),
            socket_quat=f(q),
            socket_geoms=s.geoms_xml(),
            wrist_pos=f((sx, sy, sz + self.nominal_height)),
            wrist_quat=f(q),
            plug_com_z=s.plug_length / 2,
            plug_mass=0.02,
            plug_geoms=s.plug_xml(),
            ft_z=s.plug_length,
            cam_z=s.plug_length + 0.02,
            kp_lin=self.kp_lin,
            kv_lin=f"{kv_lin:.6g}",
            kp_rot=self.kp_rot,
            kv_rot=f"{kv_rot:.6g}",
            act_lin=0.05,
            act_rot=0.5,
            f_lin=self.f_lin,
            f_rot=self.f_rot,
        )

    def compile(self) -> mujoco.MjModel:
        return mujoco.MjModel.from_xml_string(self.mjcf())

    def replace(self, **changes: object) -> "TaskSpec":
        return dataclasses.replace(self, **changes)


TASKS: dict[str, TaskSpec] = {
    "nist-usb": TaskSpec(
        name="nist-usb",
        gym_id="shield_data/NistUsb-v0",
        description="Insert the grasped USB-A plug into the NIST board's USB socket.",
    ),
}


def get_task(name: str) -> TaskSpec:
    """The registered task of this CLI name; raises UnknownTaskError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownTaskError(name, list(TASKS)) from None
