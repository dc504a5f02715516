"""ArmPhysics: the grasped plug on a KUKA LBR iiwa 14 R820 under Cartesian impedance, with the floating plug's accessors.

The arm replaces the floating plug's six Cartesian joints in the task's scene (``tasks.TaskSpec.mjcf``): a
7-DoF chain with the iiwa 14's published kinematics (d1 = 0.36, d3 = 0.42, d5 = 0.4, d7 = 0.126 m), joint
and velocity limits, capsule links of plausible mass, a wrist F/T sensor body (ATI Mini45 size) between the
flange and the same plug body, and gravity compensation (``gravcomp`` on every moving body, exact at every
physics step).

The controller is a Cartesian impedance controller whose inner loop runs inside MuJoCo. Six fixed tendons
carry the rows of the TCP Jacobian ``J`` (``mj_jacSite``), refreshed from Python every ``refresh_steps``
physics steps; on each an integrator actuator (``general``, the ``intvelocity`` law) pulls its length
``J q`` to a set point ramping with the commanded twist, so the joint torque is ``J^T (K e - D J qdot)``
with the floating plug's gains, force limits and ramp. ``D`` is critically damped against the task-space
inertia ``Lambda = (J M^-1 J^T)^-1`` (``mj_solveM``); a seventh tendon along ``n``, the kernel of ``J``
(statically consistent: it never deflects the TCP at rest), holds the elbow at the reset posture; Coriolis forces are fed forward from ``qfrc_bias`` at the refresh rate. Safety as on a real
cell: mechanical joint limits (MuJoCo limit constraints), and a protective stop that freezes the target when
a joint passes its software limit or its velocity limit (``fault`` reports ``safety_stop:...``).

Accessors match ``env.InsertionPhysics``: ``qpos`` / ``qvel`` are the TCP pose as (x, y, z, rz, ry, rx),
position from the nominal TCP (the floating plug's wrist frame) and intrinsic zyx angles in the base frame,
and their rates; ``act`` is the impedance target in the same six numbers; ``step`` takes the same target
rates (and the board drive's two controls). Nothing here imports ``env`` (it imports this module).
"""

from __future__ import annotations

import dataclasses
import math
import re

import mujoco
import numpy as np

from shield_data.errors import ConfigError
from shield_data.sim_collect.physics import PlugPhysics

ROBOTS = ("floating", "iiwa")
"""Embodiments of the plug: ``floating`` (six Cartesian impedance joints, the fast test rig) and ``iiwa``."""

IIWA_ROBOT_TYPE = "kuka_lbr_iiwa_14_r820"
"""The arm's ``robot_type`` in episode metadata (and so in the LeRobot dataset's ``info.json``)."""

JOINT_LIMITS_DEG = (170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0)
"""iiwa 14 R820 axis ranges, +- degrees (KUKA data sheet; Menagerie ``kuka_iiwa_14``)."""
VELOCITY_LIMITS_DEG = (85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0)
"""iiwa 14 R820 maximum axis speeds, degrees/s (KUKA data sheet)."""

# Link chain in the zero posture (arm straight up, all frames along the base axes): per link, the offset of
# its joint from the previous joint (m), the joint axis, capsule radius (m) and mass (kg). The offsets sum to
# the published d1 = 0.36, d3 = 0.42, d5 = 0.4 and d7 = 0.126 (flange 0.045 above joint 7).
_LINKS = (
    ("link1", 0.1575, "0 0 1", 0.07, 4.0),
    ("link2", 0.2025, "0 1 0", 0.07, 4.0),
    ("link3", 0.2045, "0 0 1", 0.065, 3.0),
    ("link4", 0.2155, "0 -1 0", 0.065, 2.7),
    ("link5", 0.1845, "0 0 1", 0.06, 1.7),
    ("link6", 0.2155, "0 1 0", 0.06, 1.8),
    ("link7", 0.081, "0 0 1", 0.04, 0.3),
)
_FLANGE = 0.045  # joint 7 to the flange face
_ARMATURE = (0.01, 0.01, 0.005, 0.005, 0.002, 0.002, 0.001)  # reflected rotor inertia, kg m^2 (plausible values)
_FT_THICK, _FT_RADIUS, _FT_MASS = 0.0157, 0.0225, 0.092  # ATI Mini45: 45 mm x 15.7 mm, 92 g
_SEED = (0.0, 0.6, 0.0, -1.6, 0.0, 0.9, 0.0)  # an elbow-up posture over the board: the IK's starting guess



@dataclasses.dataclass(frozen=True)
class ArmConfig:
    """The iiwa cell: where the base stands and how the Cartesian impedance controller is tuned.

    Attributes:
        base_pos: the arm base in the scene's base frame, m: 0.55 m behind the NIST board's USB socket, on
            the board's table.
        kp_lin: Cartesian translational stiffness, N/m; None: the task's ``kp_lin`` (the floating plug's).
        kp_rot: Cartesian rotational stiffness, N m/rad; None: the task's ``kp_rot``.
        damping_ratio: Cartesian damping as a fraction of critical, against the task-space inertia at reset
            (0.7: lightly underdamped, as impedance controllers on torque-controlled arms are usually set; at
            1.0 the arm lags its target so far that the spiral search misses the hole, docs/arm.md).
        damping: ``modal``: a full damping matrix from the double diagonalisation of stiffness and task-space
            inertia, every mode at ``damping_ratio`` (no coupled overshoot); ``axis``: one gain per Cartesian
            axis against the inertia a load on that axis alone sees (x, y, z couple with the tilts: a push
            overshoots by about 20 %).
        null_kp: nullspace posture stiffness, N m/rad (along the joint-space direction that moves no TCP).
        null_damping_ratio: nullspace damping as a fraction of critical.
        joint_damping: viscous joint friction, N m s/rad.
        refresh_steps: physics steps between Jacobian and set-point refreshes (Python); None: one control
            period (one ``mj_step`` call per env step). Must divide the period's physics steps.
        joint_margin_deg: software joint limits this far inside the mechanical ones, degrees: passing one
            is a protective stop.
        speed_margin: a protective stop when a joint exceeds this fraction of its velocity limit.
    """

    base_pos: tuple[float, float, float] = (-0.55, 0.0, 0.0)
    kp_lin: float | None = None
    kp_rot: float | None = None
    damping_ratio: float = 0.7
    damping: str = "modal"
    null_kp: float = 5.0
    null_damping_ratio: float = 1.0
    joint_damping: float = 0.5
    refresh_steps: int | None = None
    joint_margin_deg: float = 2.0
    speed_margin: float = 1.0

    def __post_init__(self) -> None:
        if len(self.base_pos) != 3 or not all(math.isfinite(v) for v in self.base_pos):
            raise ConfigError("arm.base_pos", self.base_pos, "needs 3 finite coordinates (m)")
        for name in ("kp_lin", "kp_rot"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v > 0):
                raise ConfigError(f"arm.{name}", v, "must be a positive stiffness")
        for name in ("damping_ratio", "null_kp", "null_damping_ratio", "joint_damping", "joint_margin_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"arm.{name}", v, "must be a non-negative number")
        if self.damping not in ("axis", "modal"):
            raise ConfigError("arm.damping", self.damping, "must be 'axis' or 'modal'")
        if not 0 < self.speed_margin <= 1.5:
            raise ConfigError("arm.speed_margin", self.speed_margin, "must be in (0, 1.5]")
        if self.refresh_steps is not None and self.refresh_steps < 1:
            raise ConfigError("arm.refresh_steps", self.refresh_steps, "must be a positive number of steps")


def _capsule_inertia(radius: float, length: float, mass: float) -> str:
    """Diagonal inertia of a solid cylinder of this size (a plausible link inertia, about its centre)."""
    ixx = mass * (3 * radius * radius + length * length) / 12
    izz = mass * radius * radius / 2
    return f"{ixx:.6g} {ixx:.6g} {izz:.6g}"


def _arm_bodies(cfg: ArmConfig, plug_length: float) -> tuple[str, str]:
    """(the opening MJCF of the arm chain down to the F/T body and the plug body's opening tag, its closing)."""
    lines = [f'    <body name="iiwa_base" pos="{" ".join(f"{v:.9g}" for v in cfg.base_pos)}">',
             '      <geom type="cylinder" size="0.09 0.07875" pos="0 0 0.07875" contype="0" conaffinity="0" '
             'rgba="0.4 0.4 0.4 1" mass="5"/>']
    ind = "      "
    lims = [math.radians(v) for v in JOINT_LIMITS_DEG]
    for k, (name, off, axis, radius, mass) in enumerate(_LINKS):
        nxt = _LINKS[k + 1][1] if k + 1 < len(_LINKS) else _FLANGE
        lines.append(f'{ind}<body name="{name}" pos="0 0 {off:.9g}" gravcomp="1">')
        ind += "  "
        lines.append(f'{ind}<joint name="joint{k + 1}" type="hinge" axis="{axis}" range="{-lims[k]:.9g} {lims[k]:.9g}" '
                     f'armature="{_ARMATURE[k]:g}" damping="{cfg.joint_damping:g}"/>')
        lines.append(f'{ind}<inertial pos="0 0 {nxt / 2:.9g}" mass="{mass:g}" '
                     f'diaginertia="{_capsule_inertia(radius, nxt, mass)}"/>')
        lines.append(f'{ind}<geom type="capsule" fromto="0 0 0 0 0 {nxt:.9g}" size="{radius:g}" contype="0" '
                     f'conaffinity="0" rgba="{"1 0.42 0.04 1" if k % 2 else "0.6 0.6 0.6 1"}" mass="0"/>')
    lines.append(f'{ind}<site name="flange" pos="0 0 {_FLANGE:.9g}" size="0.002" group="4"/>')
    # The wrist F/T sensor body, then the plug flipped (plug +z points back at the flange, the tip outwards).
    lines.append(f'{ind}<body name="ft_sensor" pos="0 0 {_FLANGE:.9g}" gravcomp="1">')
    ind += "  "
    lines.append(f'{ind}<geom type="cylinder" size="{_FT_RADIUS:g} {_FT_THICK / 2:.9g}" pos="0 0 {_FT_THICK / 2:.9g}" '
                 f'contype="0" conaffinity="0" rgba="0.75 0.75 0.8 1" mass="{_FT_MASS:g}"/>')
    lines.append(f'{ind}<body name="plug" pos="0 0 {_FT_THICK + plug_length:.9g}" quat="0 0 1 0" gravcomp="1">')
    opening = "\n".join(lines) + "\n"
    closing = "      </body>\n" * 1 + "".join("    </body>\n" for _ in range(len(_LINKS) + 2))
    return opening, closing


def _arm_actuators(kp_lin: float, kp_rot: float, f_lin: float, f_rot: float,
                   modal: bool) -> tuple[str, str, str]:
    """(the tendon section, the six Cartesian actuators, the nullspace actuator) as MJCF."""
    joints = "".join(f'<joint joint="joint{k + 1}" coef="1"/>' for k in range(7))
    names = ("cx", "cy", "cz", "cwx", "cwy", "cwz", "null")
    dampers = tuple(f"d{k}" for k in range(6)) if modal else ()
    tendons = ("  <tendon>\n" + "".join(f'    <fixed name="t_{n}">{joints}</fixed>\n' for n in names + dampers)
               + "  </tendon>\n")
    acts = []
    for n, kp, f in zip(names[:6], (kp_lin,) * 3 + (kp_rot,) * 3, (f_lin,) * 3 + (f_rot,) * 3, strict=True):
        acts.append(f'    <general name="a_{n}" tendon="t_{n}" dyntype="integrator" actearly="true" gaintype="fixed" '
                    f'gainprm="{kp:g}" biastype="affine" biasprm="0 {-kp:g} 0" forcerange="{-f:g} {f:g}"/>')
    null = ('    <general name="a_null" tendon="t_null" gaintype="fixed" gainprm="1" biastype="affine" '
            'biasprm="0 -1 0" forcerange="-20 20"/>\n')
    # the Cartesian damping, one damper per mode of (K, Lambda) (Albu-Schaeffer's double diagonalisation)
    null += "".join(f'    <general name="a_{n}" tendon="t_{n}" gaintype="fixed" gainprm="0" biastype="affine" '
                    f'biasprm="0 0 0"/>\n' for n in dampers)
    return tendons, "\n".join(acts) + "\n", null


def arm_mjcf(spec, cfg: ArmConfig | None = None) -> str:
    """The MJCF of ``spec``'s scene (a ``tasks.TaskSpec``) with the plug on the iiwa instead of the floating wrist."""
    cfg = cfg or ArmConfig()
    xml = spec.mjcf()
    opening, closing = _arm_bodies(cfg, spec.socket.plug_length)
    xml, n1 = re.subn(r'    <body name="wrist"[^\n]*\n      <body name="plug" gravcomp="1">\n(?:        <joint [^\n]*\n){6}',
                      lambda _: opening, xml)
    xml, n2 = re.subn(r"      </body>\n    </body>\n  </worldbody>\n", lambda _: closing + "  </worldbody>\n", xml)
    xml, n3 = re.subn(r'    <intvelocity name="a(?:x|y|z|rz|ry|rx)" joint="[^\n]*\n', "", xml)
    tendons, acts, null = _arm_actuators(cfg.kp_lin or spec.kp_lin, cfg.kp_rot or spec.kp_rot, spec.f_lin, spec.f_rot,
                                         cfg.damping == "modal")
    xml, n4 = re.subn(r"  <actuator>\n", lambda _: tendons + "  <actuator>\n" + acts, xml)
    xml, n5 = re.subn(r"  </actuator>\n", lambda _: null + "  </actuator>\n", xml)
    if (n1, n2, n3, n4, n5) != (1, 1, 6, 1, 1):  # the scene template changed under us
        raise ConfigError("robot", "iiwa", f"scene template of task {spec.name} does not fit the arm "
                          f"(replacements {(n1, n2, n3, n4, n5)})")
    return xml


# ------------------------------------------------------------------------------- rotations in floats
def _zyx_quat(rz: float, ry: float, rx: float) -> tuple[float, float, float, float]:
    hz, hy, hx = 0.5 * rz, 0.5 * ry, 0.5 * rx
    cz, sz, cy, sy, cx, sx = math.cos(hz), math.sin(hz), math.cos(hy), math.sin(hy), math.cos(hx), math.sin(hx)
    a, b, c, d = cz * cy, -sz * sy, cz * sy, sz * cy
    return a * cx - b * sx, a * sx + b * cx, c * cx + d * sx, d * cx - c * sx


def _mat_quat(m: list[float]) -> tuple[float, float, float, float]:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(m, dtype=float))
    return tuple(q.tolist())  # type: ignore[return-value]


def _rot_error(qt: tuple[float, ...], qc: tuple[float, ...]) -> tuple[float, float, float]:
    """Rotation vector of qt * conj(qc) (world frame): the rotation taking the current frame to the target."""
    w1, x1, y1, z1 = qt
    w2, x2, y2, z2 = qc[0], -qc[1], -qc[2], -qc[3]
    w = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    k = 2.0 * math.atan2(s, w) / s if s >= 1e-15 else 2.0
    return x * k, y * k, z * k


def _euler_rates_to_omega(rz: float, ry: float, dz: float, dy: float, dx: float) -> tuple[float, float, float]:
    """World angular velocity of intrinsic zyx angles moving at (dz, dy, dx): ez dz + Rz ey dy + Rz Ry ex dx."""
    cz, sz, cy, sy = math.cos(rz), math.sin(rz), math.cos(ry), math.sin(ry)
    return -sz * dy + cz * cy * dx, cz * dy + sz * cy * dx, dz - sy * dx


class ArmPhysics(PlugPhysics):
    """MjModel + MjData of the task's scene with the plug on the iiwa; the accessors of ``physics.PlugPhysics``.

    Args:
        spec: the task (``tasks.TaskSpec``), condition applied.
        penetration_limit, max_speed: the physics-health limits (as ``InsertionPhysics``).
        cfg: the cell and controller (``ArmConfig``).
    """

    def __init__(self, spec, penetration_limit: float = 5e-4, max_speed: float = 2.0,
                 cfg: ArmConfig | None = None) -> None:
        self.cfg = cfg = cfg or ArmConfig()
        self.spec = spec
        self.model = model = mujoco.MjModel.from_xml_string(arm_mjcf(spec, cfg))
        self.data = d = mujoco.MjData(model)
        self.nstate = mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        nstep = spec.nstep
        k = nstep if cfg.refresh_steps is None else cfg.refresh_steps
        if nstep % k:
            raise ConfigError("arm.refresh_steps", k, f"must divide the control period's {nstep} physics steps")
        self.refresh_steps = k
        self._init_plug(penetration_limit, max_speed)
        # The arm's 7 dofs are contiguous (a moving board's 2 come first: the board body precedes the arm).
        j1 = model.joint("joint1").id
        self._qa, self._da = int(model.jnt_qposadr[j1]), int(model.jnt_dofadr[j1])
        self._qarm = d.qpos[self._qa:self._qa + 7]
        self._varm = d.qvel[self._da:self._da + 7]
        self.moving = spec.motion is not None
        if self.moving:
            ba = int(model.jnt_qposadr[model.joint("board_x").id])
            self._bq = slice(ba, ba + 2)
        self._wrist = spec.wrist_pos()
        # Controller handles: tendon coefficients (6 Jacobian rows + the nullspace row, 7 joints each, in
        # model.wrap_prm), the Cartesian actuators' damping (biasprm[2]) and the nullspace actuator.
        t0 = model.tendon("t_cx").id
        self._modal = cfg.damping == "modal"
        rows = 13 if self._modal else 7  # Jacobian rows, the nullspace row, the modal dampers' rows
        self._wrap = slice(int(model.tendon_adr[t0]), int(model.tendon_adr[t0]) + rows * 7)
        self._cart = [model.actuator(f"a_{c}").id for c in ("cx", "cy", "cz", "cwx", "cwy", "cwz")]
        assert self._cart == list(range(6)), "the Cartesian actuators must be the first six"
        self._null = model.actuator("a_null").id
        self._dampers = [model.actuator(f"a_d{k}").id for k in range(6)] if self._modal else []
        self._VT = np.eye(6)  # damping modes (rows), in the operational space
        self._kp = model.actuator_gainprm[self._cart, 0].copy()
        self._jac = np.zeros((6, model.nv))
        self._J = self._jac[:, self._da:self._da + 7]
        self._coef = np.zeros((rows, 7))
        self._M = np.zeros((model.nv, model.nv))
        self._lims = [math.radians(v - cfg.joint_margin_deg) for v in JOINT_LIMITS_DEG]
        self._vlims = [math.radians(v) * cfg.speed_margin for v in VELOCITY_LIMITS_DEG]
        self._qpos = np.zeros(6)
        self._qvel = np.zeros(6)
        self._act = np.zeros(6)
        self._p = [0.0, 0.0, 0.0]
        self._quat = (1.0, 0.0, 0.0, 0.0)
        self._q_ref = np.array(_SEED)
        self._stop = ""
        self._dt = float(model.opt.timestep)
        # The nominal posture: the IK's seed for every reset.
        self._q_seed = self.solve_ik(np.array([0.0, 0.0, 0.0, spec.socket_yaw, 0.0, 0.0]), np.array(_SEED))

    # ------------------------------------------------------------------------------------- kinematics
    def _sense(self) -> None:
        """Forward kinematics and the TCP Jacobian of the current state; the 6-number pose and its rates."""
        m, d = self.model, self.data
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        jac = self._jac
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], self._tcp_site)
        s = self._tcp_site
        px, py, pz = d.site_xpos[s].tolist()
        r = d.site_xmat[s].tolist()
        self._p = [px, py, pz]
        self._quat = _mat_quat(r)
        # intrinsic zyx angles: R = Rz Ry Rx
        rz, ry, rx = math.atan2(r[3], r[0]), math.asin(max(-1.0, min(1.0, -r[6]))), math.atan2(r[7], r[8])
        vx, vy, vz, ox, oy, oz = (self._J @ self._varm).tolist()
        # omega = ez rz' + Rz ey ry' + Rz Ry ex rx'  ->  in the Rz-rotated frame: (cy rx', ry', rz' - sy rx')
        cz, sz, cy, sy = math.cos(rz), math.sin(rz), math.cos(ry), math.sin(ry)
        ax, ay, az = cz * ox + sz * oy, -sz * ox + cz * oy, oz
        drx = ax / cy
        wx, wy, wz = self._wrist
        self._qpos[:] = (px - wx, py - wy, pz - wz, rz, ry, rx)
        self._qvel[:] = (vx, vy, vz, az + sy * drx, ay, drx)

    def solve_ik(self, pose6: np.ndarray, seed: np.ndarray, iters: int = 200) -> np.ndarray:
        """Joint angles putting the TCP at ``pose6`` (x, y, z, rz, ry, rx as ``qpos``), by damped least squares
        from ``seed``, pulled toward ``seed`` in the nullspace; raises ConfigError when it is out of reach."""
        d = self.data
        x, y, z, rz, ry, rx = pose6.tolist()
        wx, wy, wz = self._wrist
        goal = (wx + x, wy + y, wz + z)
        qg = _zyx_quat(rz, ry, rx)
        q = np.array(seed, dtype=float)
        lim = np.radians(JOINT_LIMITS_DEG)
        err = math.inf
        for _ in range(iters):
            self._qarm[:] = q
            self._sense()
            e = np.array([goal[0] - self._p[0], goal[1] - self._p[1], goal[2] - self._p[2],
                          *_rot_error(qg, self._quat)])
            err = float(np.abs(e).max())
            if err < 1e-11:
                break
            J = self._J
            jj = J @ J.T + 1e-8 * np.eye(6)
            dq = J.T @ np.linalg.solve(jj, e)
            pinv = J.T @ np.linalg.inv(jj)
            dq += (np.eye(7) - pinv @ J) @ (0.2 * (np.asarray(seed) - q))
            q = np.clip(q + dq, -lim, lim)
        if err > 1e-8:
            raise ConfigError("robot", "iiwa", f"TCP pose {pose6.tolist()} out of the arm's reach (error {err:.3g})")
        d.qvel[:] = 0.0
        return q

    # ------------------------------------------------------------------------------------- controller
    def _setpoints(self, target: list[float], rates: list[float]) -> None:
        """Refresh the tendons (Jacobian rows, nullspace row) and the Cartesian set points from the current
        state: set point = tendon length + the exact pose error to ``target``, ramping at its twist."""
        m, d = self.model, self.data
        x, y, z, rz, ry, rx = target
        wx, wy, wz = self._wrist
        px, py, pz = self._p
        ex, ey, ez = _rot_error(_zyx_quat(rz, ry, rx), self._quat)
        J = self._J
        coef = self._coef
        coef[:6] = J
        a = self._da
        # The posture tendon runs along the kernel of J: statically consistent (a posture force never deflects
        # the TCP at rest; the M-weighted, dynamically consistent direction does, as the posture drifts).
        coef[6] = np.linalg.svd(J)[2][-1]
        if self._modal:
            np.matmul(self._VT, J, out=coef[7:])
        m.wrap_prm[self._wrap] = coef.ravel()
        q = self._qarm
        length = (coef[:6] @ q).tolist()
        d.act[:6] = [length[0] + wx + x - px, length[1] + wy + y - py, length[2] + wz + z - pz,
                     length[3] + ex, length[4] + ey, length[5] + ez]
        ox, oy, oz = _euler_rates_to_omega(rz, ry, rates[3], rates[4], rates[5])
        d.ctrl[:6] = (rates[0], rates[1], rates[2], ox, oy, oz)
        d.ctrl[self._null] = float(coef[6] @ self._q_ref)
        # Coriolis feed-forward (gravity is compensated by gravcomp at every physics step)
        sl = slice(a, a + 7)
        d.qfrc_applied[sl] = d.qfrc_bias[sl] - d.qfrc_gravcomp[sl]

    def _set_damping(self) -> None:
        """Cartesian damping at ``damping_ratio`` against the task-space inertia at this state (modal or per
        axis), and the nullspace's (``mj_solveM`` for M^-1 J^T, ``mj_fullM`` for the nullspace's inertia)."""
        m, d = self.model, self.data
        a = self._da
        minv_jt = np.empty_like(self._jac)
        mujoco.mj_solveM(m, d, minv_jt, self._jac)  # rows: M^-1 J^T, columns of the operational space
        inv_lam = self._J @ minv_jt[:, a:a + 7].T  # J M^-1 J^T = Lambda^-1
        mujoco.mj_fullM(m, d, self._M)
        Minv = np.linalg.inv(self._M[a:a + 7, a:a + 7])
        zeta = self.cfg.damping_ratio
        lam = np.linalg.inv(inv_lam)
        self.task_inertia = lam  # the operational-space inertia Lambda (6 x 6, SI) at the reset posture
        if not self._modal:  # per axis, against the inertia a load on that axis alone sees: 1 / (Lambda^-1)_ii
            kv = 2.0 * zeta * np.sqrt(self._kp / np.diag(inv_lam))
            m.actuator_biasprm[self._cart, 2] = -kv
            self.damping_matrix = np.diag(kv)
        else:
            self._modal_damping(lam, zeta)
        u = self._coef[6]
        k = self.cfg.null_kp
        m_null = 1.0 / float(u @ Minv @ u)
        m.actuator_gainprm[self._null, 0] = k
        m.actuator_biasprm[self._null, :3] = (0.0, -k, -2.0 * self.cfg.null_damping_ratio * math.sqrt(k * m_null))

    def _modal_damping(self, lam: np.ndarray, zeta: float) -> None:
        m = self.model
        """D = L U diag(2 zeta omega) U^T L^T, Lambda = L L^T, L^-1 K L^-T = U diag(omega^2) U^T (Albu-Schaeffer's
        double diagonalisation): every mode of the stiffness on the task-space inertia damped at ``zeta``;
        realised as one damper tendon per eigenvector of D."""
        L = np.linalg.cholesky(0.5 * (lam + lam.T))
        Li = np.linalg.inv(L)
        w2, U = np.linalg.eigh(Li @ np.diag(self._kp) @ Li.T)
        LU = L @ U
        D = LU @ np.diag(2.0 * zeta * np.sqrt(np.maximum(w2, 0.0))) @ LU.T
        dk, V = np.linalg.eigh(0.5 * (D + D.T))
        self._VT = V.T.copy()
        m.actuator_biasprm[self._cart, 2] = 0.0
        m.actuator_biasprm[self._dampers, 2] = -np.maximum(dk, 0.0)
        self.damping_matrix = D

    # ------------------------------------------------------------------------------------------ API
    def reset(self, qpos: np.ndarray, board_q: np.ndarray | None = None) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        if board_q is not None:
            d.qpos[self._bq] = board_q
            d.act[6:8] = board_q
        q = self.solve_ik(np.asarray(qpos, dtype=float), self._q_seed)
        mujoco.mj_resetData(m, d)
        if board_q is not None:
            d.qpos[self._bq] = board_q
            d.act[6:8] = board_q
        self._qarm[:] = q
        self._q_ref = q.copy()
        self._stop = ""
        mujoco.mj_forward(m, d)
        self._sense()
        self._act[:] = qpos
        self._setpoints(self._act.tolist(), [0.0] * 6)
        self._set_damping()  # from the nullspace row just set; then the damper rows from the new modes
        self._setpoints(self._act.tolist(), [0.0] * 6)
        d.qfrc_applied[:] = 0.0
        mujoco.mj_forward(m, d)  # consistent sensors (the F/T reads the plug at rest)
        self._rebase_warnings()

    def step(self, ctrl, nstep: int) -> list[float]:
        """Advance one control period at target rates ``ctrl`` (x, y, z, rz, ry, rx joint-like rates, then the
        board drive's two); returns the wrench averaged over its ``nstep`` physics steps (plug frame)."""
        self._check_nstep(nstep)
        m, d = self.model, self.data
        c = ctrl.tolist() if isinstance(ctrl, np.ndarray) else list(ctrl)
        if len(c) > 6:
            d.ctrl[6:8] = c[6:8]
        rates = [0.0] * 6 if self._stop else c[:6]
        target = self._act.tolist()
        k = self.refresh_steps
        h = k * self._dt
        for _ in range(nstep // k):
            self._setpoints(target, rates)
            mujoco.mj_step(m, d, k)
            target = [t + r * h for t, r in zip(target, rates, strict=True)]
            self._sense()
            if not self._stop:
                self._safety()
                if self._stop:  # protective stop: hold the pose reached
                    rates = [0.0] * 6
                    target = self._qpos.tolist()
        self._act[:] = target
        return self._ft_mean()

    def _safety(self) -> None:
        for i, (q, v, lq, lv) in enumerate(zip(self._qarm.tolist(), self._varm.tolist(), self._lims, self._vlims,
                                                strict=True)):
            if abs(q) > lq:
                self._stop = f"safety_stop:joint_limit:joint{i + 1}"
                return
            if abs(v) > lv:
                self._stop = f"safety_stop:joint_speed:joint{i + 1}"
                return

    # ------------------------------------------------------------------------------------- accessors
    @property
    def arm_qpos(self) -> np.ndarray:
        """The seven joint angles, rad."""
        return self._qarm

    @property
    def safety_stop(self) -> str:
        """Why the arm is in a protective stop ("" when it is not; ``fault`` reports it as the fault)."""
        return self._stop


# ------------------------------------------------------------------------------------ measurement
@dataclasses.dataclass(frozen=True)
class ImpedanceResponse:
    """The measured Cartesian impedance of a robot along one axis (SI: N/m or N m/rad, and so on).

    Attributes:
        stiffness: load / static deflection under a constant external load on the plug.
        damping: stiffness x tracking lag / speed while the target moves at a constant speed (the lag of an
            impedance is D v / K).
        apparent_inertia: load / the TCP's acceleration the instant the load steps on, at rest (the
            inertia a load on this axis alone sees: 1 / (Lambda^-1)_ii on the arm).
        damping_ratio: damping / (2 sqrt(stiffness x apparent_inertia)).
        overshoot: the step response's peak over its static deflection, minus 1 (0 when none).
        settling_s: time after the load step until the deflection stays within 2 % of its static value.
    """

    stiffness: float
    damping: float
    apparent_inertia: float
    damping_ratio: float
    overshoot: float
    settling_s: float


def measure_impedance(physics, axis: int, load: float, speed: float, nstep: int,
                      duration_s: float = 1.0) -> ImpedanceResponse:
    """Push test of ``physics`` (``ArmPhysics`` or ``env.InsertionPhysics``, reset in free space) along
    ``axis`` 0 (world x: a force) or 3 (world z: a torque, yaw).

    First the target moves at ``speed`` for 1 s (the damping from the lag), then holds for 1 s, then a
    constant ``load`` acts on the plug body (``xfrc_applied``) for ``duration_s`` while the physics runs one
    ``mj_step`` at a time (the set points stay as last refreshed); the load is removed at the end."""
    if axis not in (0, 3):
        raise ConfigError("axis", axis, "must be 0 (x) or 3 (yaw)")
    m, d = physics.model, physics.data
    rates = [0.0] * 6
    rates[axis] = speed
    for _ in range(20):
        physics.step(rates, nstep)
    lag = float(physics.act[axis] - physics.qpos[axis])
    for _ in range(20):
        physics.step([0.0] * 6, nstep)
    site, plug = m.site("tcp").id, m.body("plug").id

    def coord() -> float:
        if axis == 0:
            return float(d.site_xpos[site, 0])
        r = d.site_xmat[site]
        return math.atan2(float(r[3]), float(r[0]))

    mujoco.mj_kinematics(m, d)
    x0 = coord()
    d.xfrc_applied[plug, 0 if axis == 0 else 5] = load
    mujoco.mj_forward(m, d)  # the TCP's acceleration the instant the load steps on, at rest
    jac = np.zeros((6, m.nv))
    mujoco.mj_jacSite(m, d, jac[:3], jac[3:], site)
    inertia = load / float(jac[0 if axis == 0 else 5] @ d.qacc)
    dt = float(m.opt.timestep)
    xs = []
    for _ in range(int(round(duration_s / dt))):
        mujoco.mj_step(m, d)
        mujoco.mj_kinematics(m, d)
        xs.append(coord() - x0)
    d.xfrc_applied[plug] = 0.0
    x = np.array(xs)
    x_ss = float(x[-20:].mean())
    k = load / x_ss
    damping = k * lag / speed
    outside = np.flatnonzero(np.abs(x - x_ss) > 0.02 * abs(x_ss))
    return ImpedanceResponse(stiffness=k, damping=damping, apparent_inertia=inertia,
                             damping_ratio=damping / (2 * math.sqrt(k * inertia)),
                             overshoot=max(0.0, float(x.max() / x_ss) - 1.0),
                             settling_s=float((outside[-1] + 1) * dt) if outside.size else 0.0)
