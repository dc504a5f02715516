"""Socket geometry to MJCF: rectangular, convex-polygon and keyed-round holes as box geoms, and their plugs.

Frames: the socket frame has the panel top at z = 0 and the hole's reference centre at the origin; the plug
frame has the plug tip centre at the origin, the plug along +z. Nothing here knows tasks or runs physics.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Protocol

import mujoco
import numpy as np

from shield_data.errors import ConfigError
from shield_data.geometry import yaw_quat

__all__ = [
    "AnySocket", "PolygonSocket", "RectSocket", "RoundKeyedSocket", "Socket", "fmt_g7", "fmt_g9", "fmt_g17",
]


# ------------------------------------------------------------------------------------- number format
def fmt_g7(v) -> str:
    """Numbers as MJCF text, 7 significant digits (geom sizes and positions)."""
    return " ".join(f"{x:.7g}" for x in v)


def fmt_g9(v) -> str:
    """Numbers as MJCF text, 9 significant digits (mesh vertices, camera position)."""
    return " ".join(f"{x:.9g}" for x in v)


def fmt_g17(v) -> str:
    """Numbers as MJCF text, round-trip exact (body poses)."""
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
        f'{pad}<geom name="{prefix}_{n}" class="socket" pos="{fmt_g7(pos)}" size="{fmt_g7(size)}" quat="{fmt_g7(q)}"/>'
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


def _edge_box(name: str, p: np.ndarray, q: np.ndarray, z0: float, z1: float, thick: float,
              ext0: float, ext1: float) -> tuple[str, tuple, tuple, tuple]:
    """A box whose inner face lies on edge p->q (material on its outer, right-hand side), extended along the
    edge by ``ext0`` before p and ``ext1`` after q."""
    length = float(np.linalg.norm(q - p))
    e = (q - p) / length
    nrm = np.array([e[1], -e[0]])
    mid = p + e * (length / 2 + (ext1 - ext0) / 2) + nrm * thick / 2
    half = (length / 2 + (ext0 + ext1) / 2, thick / 2, (z1 - z0) / 2)
    return name, (mid[0], mid[1], (z0 + z1) / 2), half, yaw_quat(math.atan2(e[1], e[0]))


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
    return f'    <mesh name="{name}" vertex="{" ".join(fmt_g9(v) for v in verts)}"/>'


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
            f'        <geom name="plug_shell" type="box" size="{fmt_g7(np.ptp(shell, axis=0) / 2)} 0.006" '
            f'pos="{fmt_g7(shell.mean(axis=0))} {self.plug_length + 0.006:.7g}" contype="0" conaffinity="0" '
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
        return f'    <mesh name="plug_key_mesh" vertex="{" ".join(fmt_g9(v) for v in verts)}"/>'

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


AnySocket = RectSocket | PolygonSocket | RoundKeyedSocket
"""The socket kinds a task can carry (the concrete classes behind the :class:`Socket` protocol)."""
