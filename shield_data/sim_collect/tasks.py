"""Tasks as data: socket geometry, the board that carries them, conditions, motion and limits, compiled into
one MJCF scene (``insertion.xml``).

A task is a frozen :class:`TaskSpec`. Sockets are built from static box geoms (``RectSocket``,
``PolygonSocket`` for trapezoids and other convex outlines, ``RoundKeyedSocket`` for a keyed round bore);
plugs are boxes, convex meshes or a cylinder with a key. A condition (:data:`CONDITIONS`) is a function from a
spec to a spec: ``rot45`` moves the target socket to another board location and turns it 45 degrees,
``moving`` drives the board on slide joints. Nothing here runs physics.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import string
from collections.abc import Callable
from typing import Protocol

import mujoco
import numpy as np

from shield_data.errors import ConfigError, UnknownTaskError

_SCENE = pathlib.Path(__file__).with_name("insertion.xml")
def _F7(v) -> str:
    return " ".join(f"{x:.7g}" for x in v)


def _F9(v) -> str:
    return " ".join(f"{x:.9g}" for x in v)


def _F17(v) -> str:
    return " ".join(f"{x:.17g}" for x in v)


# ------------------------------------------------------------------------------------------- sockets
class Socket(Protocol):
    """What the scene needs from a socket: its static geoms, the matching plug, and the hole outline.

    Frames: the socket frame has the panel top at z = 0 and the hole's reference centre at the origin; the
    plug frame has the plug tip centre at the origin, the plug along +z.
    """

    clearance: float
    depth: float
    chamfer: float
    panel_half: float
    plug_length: float

    @property
    def hole(self) -> tuple[float, float]: ...

    @property
    def capture(self) -> float: ...

    def geoms_xml(self, prefix: str = "socket", indent: int = 6) -> str: ...

    def plug_xml(self) -> str: ...

    def assets_xml(self) -> str: ...

    def contains(self, x: float, y: float) -> bool: ...


def _geom_lines(boxes: list[tuple[str, tuple, tuple, tuple]], prefix: str, indent: int) -> str:
    pad = " " * indent
    return "\n".join(
        f'{pad}<geom name="{prefix}_{n}" class="socket" pos="{_F7(pos)}" size="{_F7(size)}" quat="{_F7(q)}"/>'
        for n, pos, size, q in boxes
    )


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

    def contains(self, x: float, y: float) -> bool:
        return abs(x) < self.hole[0] / 2 and abs(y) < self.hole[1] / 2

    @property
    def capture(self) -> float:
        """The lateral error (m) an aligned plug driven straight down still enters with: the lead-in."""
        return self.clearance / 2 + self.chamfer

    def assets_xml(self) -> str:
        return ""

    def geoms_xml(self, prefix: str = "socket", indent: int = 6) -> str:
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
        return _geom_lines(boxes, prefix, indent)

    def plug_xml(self) -> str:
        px, py = self.plug_half
        hl = self.plug_length / 2
        return (
            f'        <geom name="plug" type="box" size="{px:.7g} {py:.7g} {hl:.7g}" pos="0 0 {hl:.7g}" '
            f'contype="1" conaffinity="0" rgba="0.85 0.75 0.3 1" mass="0"/>\n'
            f'        <geom name="plug_shell" type="box" size="{px + 0.002:.7g} {py + 0.002:.7g} 0.006" '
            f'pos="0 0 {self.plug_length + 0.006:.7g}" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1" mass="0"/>'
        )


# ----------------------------------------------------------------------------- polygon construction
def _offset_polygon(verts: np.ndarray, d: float) -> np.ndarray:
    """A convex CCW polygon with every edge moved outward by ``d`` (inward for d < 0)."""
    n = len(verts)
    lines = []
    for i in range(n):
        p, q = verts[i], verts[(i + 1) % n]
        e = (q - p) / np.linalg.norm(q - p)
        nrm = np.array([e[1], -e[0]])
        lines.append((p + d * nrm, e))
    out = []
    for i in range(n):
        (p1, e1), (p2, e2) = lines[i - 1], lines[i]
        # p1 + s e1 = p2 + t e2
        a = np.array([[e1[0], -e2[0]], [e1[1], -e2[1]]])
        s = np.linalg.solve(a, p2 - p1)[0]
        out.append(p1 + s * e1)
    return np.array(out)


def _yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _edge_box(name: str, p: np.ndarray, q: np.ndarray, z0: float, z1: float, thick: float,
              ext0: float, ext1: float) -> tuple[str, tuple, tuple, tuple]:
    """A box whose inner face lies on edge p->q (material on its outer, right-hand side), extended along the
    edge by ``ext0`` before p and ``ext1`` after q."""
    length = float(np.linalg.norm(q - p))
    e = (q - p) / length
    nrm = np.array([e[1], -e[0]])
    mid = p + e * (length / 2 + (ext1 - ext0) / 2) + nrm * thick / 2
    half = (length / 2 + (ext0 + ext1) / 2, thick / 2, (z1 - z0) / 2)
    return name, (mid[0], mid[1], (z0 + z1) / 2), half, _yaw_quat(math.atan2(e[1], e[0]))


def _chamfer_box(name: str, p: np.ndarray, q: np.ndarray, c: float, ext0: float,
                 ext1: float) -> tuple[str, tuple, tuple, tuple]:
    """A thin slab under the 45-degree slope from edge p->q at depth c up to the edge moved out by c at z=0."""
    t = 0.001
    length = float(np.linalg.norm(q - p))
    e = (q - p) / length
    nrm = np.array([e[1], -e[0]])
    off = t / math.sqrt(2)
    mid = p + e * (length / 2 + (ext1 - ext0) / 2) + nrm * (c / 2 + off)
    r2 = 1 / math.sqrt(2)
    # local x along the edge, y up the slope (outward and up), z across the slab (right-handed)
    x_ax = np.array([e[0], e[1], 0.0])
    y_ax = np.array([nrm[0] * r2, nrm[1] * r2, r2])
    mat = np.column_stack([x_ax, y_ax, np.cross(x_ax, y_ax)])
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, mat.reshape(-1))
    half = (length / 2 + (ext0 + ext1) / 2, c / math.sqrt(2), t)
    return name, (mid[0], mid[1], -c / 2 - off), half, tuple(quat)


def _mesh_prism(name: str, outline: np.ndarray, z0: float, z1: float) -> str:
    verts = [(x, y, z) for z in (z0, z1) for x, y in outline]
    return f'    <mesh name="{name}" vertex="{" ".join(_F9(v) for v in verts)}"/>'


def _cross2(a: np.ndarray, b: np.ndarray) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def _inside_convex(verts: tuple[tuple[float, float], ...], x: float, y: float) -> bool:
    """Whether (x, y) is strictly inside the convex counter-clockwise polygon ``verts``."""
    n = len(verts)
    for i in range(n):
        (px, py), (qx, qy) = verts[i], verts[(i + 1) % n]
        if (qx - px) * (y - py) - (qy - py) * (x - px) <= 0:
            return False
    return True


@dataclasses.dataclass(frozen=True)
class PolygonSocket:
    """A hole with a convex polygonal outline (D-sub trapezoid, HDMI), walls approximated by one box per edge.

    Attributes:
        outline: hole vertices (x, y) in m, counter-clockwise, convex, around the socket origin.
        clearance: hole minus plug, across each pair of faces, in m (each plug face sits clearance/2 inside).
        depth: hole depth from the panel top to the floor, in m.
        chamfer: 45-degree chamfer width at the mouth, in m.
        panel_half: how far the top panel reaches beyond each edge, in m.
        plug_length: plug body length above its tip, in m.
    """

    outline: tuple[tuple[float, float], ...]
    clearance: float = 0.0003
    depth: float = 0.008
    chamfer: float = 0.0005
    panel_half: float = 0.025
    plug_length: float = 0.025

    def __post_init__(self) -> None:
        v = np.array(self.outline, dtype=float)
        if v.ndim != 2 or v.shape[0] < 3 or v.shape[1] != 2:
            raise ConfigError("socket.outline", self.outline, "needs >= 3 (x, y) vertices")
        cross = [_cross2(v[(i + 1) % len(v)] - v[i], v[(i + 2) % len(v)] - v[(i + 1) % len(v)])
                 for i in range(len(v))]
        if min(cross) <= 0:
            raise ConfigError("socket.outline", self.outline, "must be convex and counter-clockwise")
        if not 0 < self.clearance < 0.5 * float(np.ptp(v, axis=0).min()):
            raise ConfigError("socket.clearance", self.clearance, "must be positive and small against the hole")
        if self.chamfer < 0 or self.depth <= 0:
            raise ConfigError("socket.chamfer/depth", (self.chamfer, self.depth), "must be >= 0 / > 0")

    @property
    def _verts(self) -> np.ndarray:
        return np.array(self.outline, dtype=float)

    @property
    def hole(self) -> tuple[float, float]:
        ext = np.ptp(self._verts, axis=0)
        return (float(ext[0]), float(ext[1]))

    @property
    def plug_outline(self) -> np.ndarray:
        return _offset_polygon(self._verts, -self.clearance / 2)

    def contains(self, x: float, y: float) -> bool:
        return _inside_convex(self.outline, x, y)

    @property
    def capture(self) -> float:
        return self.clearance / 2 + self.chamfer

    def geoms_xml(self, prefix: str = "socket", indent: int = 6) -> str:
        v, c, d, w = self._verts, self.chamfer, self.depth, self.panel_half
        zb = -d - 0.003
        n = len(v)
        boxes = [_edge_box(f"wall_{i}", v[i], v[(i + 1) % n], zb, -c, w, w, w) for i in range(n)]
        if c > 0:
            top = _offset_polygon(v, c)
            boxes += [_edge_box(f"top_{i}", top[i], top[(i + 1) % n], -c, 0.0, w, w, w) for i in range(n)]
            boxes += [_chamfer_box(f"chamfer_{i}", v[i], v[(i + 1) % n], c, c, c) for i in range(n)]
        lo, hi = v.min(axis=0), v.max(axis=0)
        mid, half = (lo + hi) / 2, (hi - lo) / 2
        boxes.append(("floor", (mid[0], mid[1], (zb - d) / 2), (half[0], half[1], (-d - zb) / 2), (1, 0, 0, 0)))
        return _geom_lines(boxes, prefix, indent)

    def assets_xml(self) -> str:
        return _mesh_prism("plug_mesh", self.plug_outline, 0.0, self.plug_length)

    def plug_xml(self) -> str:
        shell = _offset_polygon(self.plug_outline, 0.002)
        return (
            f'        <geom name="plug" type="mesh" mesh="plug_mesh" contype="1" conaffinity="0" '
            f'rgba="0.85 0.75 0.3 1" mass="0"/>\n'
            f'        <geom name="plug_shell" type="box" size="{_F7(np.ptp(shell, axis=0) / 2)} 0.006" '
            f'pos="{_F7(shell.mean(axis=0))} {self.plug_length + 0.006:.7g}" contype="0" conaffinity="0" '
            f'rgba="0.2 0.2 0.2 1" mass="0"/>'
        )


@dataclasses.dataclass(frozen=True)
class RoundKeyedSocket:
    """A round bore with a key slot (a waterproof circular connector), from a ring of boxes.

    The bore is a regular ``sides``-gon of inradius diameter/2 with one face centred on +y; that face is
    replaced by a slot (two cheek boxes and a slot bottom) for the plug's key rib. The plug is a cylinder
    (clearance/2 inside the faces) with a box key; the key only enters when the plug's yaw is within a
    couple of degrees.

    Attributes:
        diameter: bore diameter across faces, in m.
        clearance: bore minus plug diameter, in m.
        key_width: slot width, in m; key_clearance: slot minus key width, in m.
        key_depth: how far the slot reaches beyond the bore face, in m.
        key_lead: chamfer of the key's tip (sides and outer end), in m.
    """

    diameter: float = 0.010
    clearance: float = 0.0003
    key_width: float = 0.0016
    key_depth: float = 0.0012
    key_clearance: float = 0.0002
    key_lead: float = 0.00012
    sides: int = 16
    depth: float = 0.008
    chamfer: float = 0.0005
    panel_half: float = 0.025
    plug_length: float = 0.025

    def __post_init__(self) -> None:
        r = self.diameter / 2
        if not 0 < self.clearance < 0.2 * self.diameter:
            raise ConfigError("socket.clearance", self.clearance, "must be positive and small against the bore")
        if self.key_width / 2 >= r * math.tan(math.pi / self.sides):
            raise ConfigError("socket.key_width", self.key_width, "must fit in one face of the bore polygon")
        if not 0 < self.key_clearance < self.key_width:
            raise ConfigError("socket.key_clearance", self.key_clearance, "must be positive, below key_width")

    @property
    def hole(self) -> tuple[float, float]:
        return (self.diameter, self.diameter)

    def contains(self, x: float, y: float) -> bool:
        return x * x + y * y < (self.diameter / 2) ** 2

    @property
    def capture(self) -> float:
        """Limited by the key: its clearance in the slot plus its tip's lead."""
        return min(self.clearance / 2 + self.chamfer, self.key_clearance / 2 + self.key_lead)

    def _bore(self, radius: float) -> np.ndarray:
        """Polygon vertices of inradius ``radius``, vertex k between faces k-1 and k (face 0 centred on +y)."""
        n, rv = self.sides, radius / math.cos(math.pi / self.sides)
        return np.array([(rv * math.cos(a), rv * math.sin(a))
                         for a in (math.pi / 2 - math.pi / n + 2 * math.pi * k / n for k in range(n))])

    def geoms_xml(self, prefix: str = "socket", indent: int = 6) -> str:
        r, c, d, w, n = self.diameter / 2, self.chamfer, self.depth, self.panel_half, self.sides
        zb = -d - 0.003
        kw, kd = self.key_width / 2, self.key_depth
        boxes = []

        def ring(tag: str, v: np.ndarray, z0: float, z1: float, radius: float, slab: bool) -> None:
            # Faces 1..n-1 stop at face 0's corners (extending them would cut across the slot); face 0 is
            # split at the slot, its two pieces being the slot's cheeks.
            for i in range(1, n):
                ext0 = 0.0 if i == 1 else w
                ext1 = 0.0 if i == n - 1 else w
                if slab:
                    boxes.append(_chamfer_box(f"{tag}_{i}", v[i], v[(i + 1) % n], c,
                                              0.0 if i == 1 else c, 0.0 if i == n - 1 else c))
                else:
                    boxes.append(_edge_box(f"{tag}_{i}", v[i], v[(i + 1) % n], z0, z1, w, ext0, ext1))
            right, left = np.array([kw, radius]), np.array([-kw, radius])
            if slab:
                boxes.append(_chamfer_box(f"{tag}_0a", v[0], np.array([kw, r]), c, c, 0.0))
                boxes.append(_chamfer_box(f"{tag}_0b", np.array([-kw, r]), v[1], c, 0.0, c))
            else:
                boxes.append(_edge_box(f"{tag}_0a", v[0], right, z0, z1, w, w, 0.0))
                boxes.append(_edge_box(f"{tag}_0b", left, v[1], z0, z1, w, 0.0, w))

        ring("wall", self._bore(r), zb, -c, r, slab=False)
        if c > 0:
            ring("top", self._bore(r + c), -c, 0.0, r + c, slab=False)
            ring("chamfer", self._bore(r), 0.0, 0.0, r, slab=True)
        zc, zh = (zb + 0.0) / 2, (0.0 - zb) / 2
        boxes.append(("slot_end", (0, r + kd + w / 2, zc), (kw + 1e-4, w / 2, zh), (1, 0, 0, 0)))
        ext = r / math.cos(math.pi / n)
        boxes.append(("floor", (0, kd / 2, (zb - d) / 2), (ext, ext + kd / 2, (-d - zb) / 2), (1, 0, 0, 0)))
        return _geom_lines(boxes, prefix, indent)

    def assets_xml(self) -> str:
        """The key rib: a prism whose tip is chamfered by ``key_lead`` on its sides and outer end, so a key
        landing on the slot's edge slides into the slot instead of resting on it."""
        kw = (self.key_width - self.key_clearance) / 2
        y1 = self.diameter / 2 + self.key_depth - self.key_clearance / 2
        y0 = self.diameter / 2 - self.clearance / 2 - 0.0008
        c = self.key_lead
        verts = [(x, y, 0.0) for x, y in ((-kw + c, y0), (kw - c, y0), (kw - c, y1 - c), (-kw + c, y1 - c))]
        for z in (c, self.plug_length):
            verts += [(x, y, z) for x, y in ((-kw, y0), (kw, y0), (kw, y1), (-kw, y1))]
        return f'    <mesh name="plug_key_mesh" vertex="{" ".join(_F9(v) for v in verts)}"/>'

    def plug_xml(self) -> str:
        r = self.diameter / 2 - self.clearance / 2
        hl = self.plug_length / 2
        return (
            f'        <geom name="plug" type="cylinder" size="{r:.7g} {hl:.7g}" pos="0 0 {hl:.7g}" '
            f'contype="1" conaffinity="0" rgba="0.85 0.75 0.3 1" mass="0"/>\n'
            f'        <geom name="plug_key" type="mesh" mesh="plug_key_mesh" contype="1" conaffinity="0" '
            f'rgba="0.85 0.75 0.3 1" mass="0"/>\n'
            f'        <geom name="plug_shell" type="cylinder" size="{r + 0.002:.7g} 0.006" '
            f'pos="0 0 {self.plug_length + 0.006:.7g}" contype="0" conaffinity="0" rgba="0.2 0.2 0.2 1" mass="0"/>'
        )


# -------------------------------------------------------------------------------------- the board
@dataclasses.dataclass(frozen=True)
class Mount:
    """A socket fixed on the board at (x, y, z) in the board frame, turned by ``yaw`` about the normal."""

    name: str
    socket: RectSocket | PolygonSocket | RoundKeyedSocket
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
    socket: RectSocket | PolygonSocket | RoundKeyedSocket = RectSocket()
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
        q = _yaw_quat(yaw)
        sz = self.socket_pos[2]
        assets = [s.assets_xml()]
        fixtures = []
        for k, mnt in enumerate(self.fixtures):
            pre = f"fixture{k}"  # fixtures are sockets only: their plugs (and plug meshes) are not in the scene
            fixtures.append(f'      <body name="{pre}_{mnt.name}" pos="{_F17(mnt.pos)}" quat="{_F17(_yaw_quat(mnt.yaw))}">\n'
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
            socket_pos=_F17(self.socket_pos),
            socket_quat=_F17(q),
            socket_geoms=s.geoms_xml(),
            fixtures="\n".join(fixtures),
            wrist_pos=_F17(self.wrist_pos()),
            plug_com_z=s.plug_length / 2,
            plug_mass=0.02,
            plug_geoms=s.plug_xml(),
            ft_z=s.plug_length,
            cam_pos=_F9((cam.pos[0], cam.pos[1], s.plug_length + cam.pos[2])),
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


# ------------------------------------------------------------------------------------------ sockets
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


def _nist(name: str, gym_id: str, mount: str, description: str, **kw: object) -> TaskSpec:
    m = NIST_MOUNTS[mount]
    others = tuple(v for k, v in NIST_MOUNTS.items() if k != mount)
    return TaskSpec(name=name, gym_id=gym_id, description=description, socket=m.socket, socket_pos=m.pos,
                    socket_yaw=m.yaw, fixtures=others, alt_mount=NIST_ALT[mount], **kw)  # type: ignore[arg-type]


TASKS: dict[str, TaskSpec] = {
    "nist-usb": _nist("nist-usb", "shield_data/NistUsb-v0", "usb-a",
                      "Insert the grasped USB-A plug into the NIST board's USB socket."),
    "nist-dsub": _nist("nist-dsub", "shield_data/NistDsub-v0", "dsub",
                       "Insert the grasped D-sub plug into the NIST board's D-sub socket.", ccd_tolerance=1e-9),
    "nist-waterproof": _nist("nist-waterproof", "shield_data/NistWaterproof-v0", "waterproof",
                             "Insert the grasped keyed waterproof plug into the NIST board's round socket.",
                             ccd_tolerance=1e-9, demo=(("settle_depth", 0.0002), ("settle_wiggle", 0.00015),
                                                       ("search_max_radius", 0.0015))),
    "hdmi-moving": TaskSpec(
        name="hdmi-moving", gym_id="shield_data/HdmiMoving-v0",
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
        name="key-lock", gym_id="shield_data/KeyLock-v0",
        description="Insert the grasped key into the lock's keyway from 5 cm away.",
        socket=KEYWAY, nominal_height=0.05, epsilon=(0.01, 0.01, 0.0, 0.0), max_lin_speed=0.03,
        episode_s=15.0, timestep=0.0005, solref=(0.002, 1.0), solimp=(0.97, 0.995, 0.0002),
        iterations=100, ls_iterations=30, penetration_limit=3e-4, force_limit=30.0, torque_limit=1.5,
        demo=(("hole_noise", 0.0002), ("search_pitch", 0.0002), ("contact_force", 1.5)),
    ),
}


def get_task(name: str) -> TaskSpec:
    """The registered task of this CLI name; raises UnknownTaskError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise UnknownTaskError(name, list(TASKS)) from None
