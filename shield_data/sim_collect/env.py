"""InsertionEnv: a gymnasium env for a grasped plug driven by a Cartesian-velocity impedance controller.

dm_control shape: ``InsertionPhysics`` has named accessors over MjModel/MjData, ``InsertionTask`` owns the
reset distribution, socket motion, observation, reward and termination, and ``InsertionEnv`` speaks
gymnasium. One control period (1/20 s) is one ``mj_step(m, d, nstep)`` call; the wrench is averaged over
the period from the F/T sensors' history buffers (``nsample = nstep``), so no Python runs per physics step.
Every task and condition is data (``tasks.TaskSpec``) on this one env.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from shield_data import schema
from shield_data.errors import ConfigError
from shield_data.geometry import rotvec_to_quat
from shield_data.sim_collect.arm import IIWA_ROBOT_TYPE, ROBOTS, ArmPhysics
from shield_data.sim_collect.noise import NoiseStreams, SensorNoise, perturb_abs_pose
from shield_data.sim_collect.observation import CAMERA_NAME, IMAGE_KEY, STATE_KEY, get_modality
from shield_data.sim_collect.physics import PlugPhysics
from shield_data.sim_collect.tasks import CircleMotion, TaskSpec, WanderMotion, apply_condition, get_task

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS


class InsertionPhysics(PlugPhysics):
    """MjModel + MjData of the floating plug, with the accessors the task needs (``physics.PlugPhysics``).

    Plug joint order: x, y, z, rz, ry, rx (``qpos``/``qvel`` views); a moving board adds board_x, board_y
    (``board_qpos``). Actuators 0-5 drive the plug, 6-7 the board."""

    def __init__(self, model: mujoco.MjModel, penetration_limit: float = 5e-4, max_speed: float = 2.0) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.nstate = mujoco.mj_stateSize(model, _STATE_SPEC)
        qa, da = int(model.jnt_qposadr[model.joint("x").id]), int(model.jnt_dofadr[model.joint("x").id])
        # Views into MjData (its arrays never move): the plug's joints, and the moving board's.
        self._qpos = self.data.qpos[qa:qa + 6]
        self._qvel = self.data.qvel[da:da + 6]
        self._act = self.data.act[:6]
        self.moving = model.njnt > 6
        self._check_all_finite = self.moving  # a static board: the plug's joints are all there is
        if self.moving:
            ba = int(model.jnt_qposadr[model.joint("board_x").id])
            self._bq = slice(ba, ba + 2)
        self._init_plug(penetration_limit, max_speed)
        # The per-step reads as one list each (MjData's arrays never move): every joint's qpos and qvel hold
        # the plug's (``_qs``) and the board's (``_bq``); act holds the plug's targets (0-5) and the board's.
        self._qs = slice(qa, qa + 6)
        self._vs = slice(da, da + 6)
        self._act_all = self.data.act
        self._ctrl = self.data.ctrl

    def control_lists(self) -> tuple[list[float], list[float], list[float] | None]:
        act = self._act_all.tolist()
        return self._qpos.tolist(), act[:6], (act[6:8] if self.moving else None)

    def state_lists(self) -> tuple[list[float], list[float], list[float] | None, list | None, list | None]:
        if not self.moving:
            return self._qpos.tolist(), self._qvel.tolist(), None, None, None
        q_all, v_all = self._qpos_all.tolist(), self._qvel_all.tolist()
        return q_all[self._qs], v_all[self._vs], q_all[self._bq], q_all, v_all

    def reset(self, qpos: np.ndarray, board_q: np.ndarray | None = None) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self._qpos[:] = qpos
        self._act[:] = qpos  # the impedance targets start at the current pose
        if board_q is not None:
            d.qpos[self._bq] = board_q
            d.act[6:8] = board_q
        mujoco.mj_forward(m, d)
        self._rebase_warnings()

    def step(self, ctrl, nstep: int) -> list[float]:
        """Advance one control period; returns the wrench (6 floats) averaged over its ``nstep`` physics steps.

        One ``mj_step(m, d, nstep)`` call; the F/T sensors record every physics step in their history
        buffers (``nsample = nstep``), so the average costs no Python per physics step."""
        if nstep != self._hist_n:
            self._check_nstep(nstep)
        self._ctrl[:] = ctrl
        mujoco.mj_step(self.model, self.data, nstep)
        return self._ft_mean()


@dataclasses.dataclass
class ResetOptions:
    """Per-episode knobs (the curriculum hooks), passed as ``env.reset(options=...)`` and logged.

    Attributes:
        epsilon: reset perturbation bound (x, y, z, rz) in m / rad; None keeps the task's.
        action_scale: fraction of the task's maximum speed that action 1.0 means (action-space curriculum).
        offset_range: the x/y bound b of the reset offset U[-b, b] (m), overriding epsilon's x and y (the
            key-lock curriculum knob).
        offset: an exact reset offset (x, y, z, rz) from the nominal pose instead of a random one (the
            integrator's perturbation grid).
        socket_range: bound of the moving socket's random start position, +-m in x and y (HDMI curriculum).
        socket_speed: the moving socket's maximum speed, m/s (HDMI curriculum).
        noise: apply the env's sensor noise this episode (False: exact signals, e.g. for tests).
    """

    epsilon: tuple[float, float, float, float] | None = None
    action_scale: float = 1.0
    offset_range: float | None = None
    offset: tuple[float, float, float, float] | None = None
    socket_range: float | None = None
    socket_speed: float | None = None
    noise: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.noise, bool):
            raise ConfigError("options.noise", self.noise, "must be True or False")
        if self.epsilon is not None:
            self.epsilon = tuple(float(e) for e in self.epsilon)  # type: ignore[assignment]
            if len(self.epsilon) != 4 or min(self.epsilon) < 0:
                raise ConfigError("options.epsilon", self.epsilon, "needs 4 non-negative bounds")
        if not 0 < self.action_scale <= 1:
            raise ConfigError("options.action_scale", self.action_scale, "must be in (0, 1]")
        if self.offset is not None:
            self.offset = tuple(float(e) for e in self.offset)  # type: ignore[assignment]
            if len(self.offset) != 4 or not all(math.isfinite(e) for e in self.offset):
                raise ConfigError("options.offset", self.offset, "needs 4 finite values (x, y, z m; rz rad)")
        for name in ("offset_range", "socket_range", "socket_speed"):
            v = getattr(self, name)
            if v is not None and not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"options.{name}", v, "must be a non-negative number")


RESET_OPTION_NAMES = tuple(f.name for f in dataclasses.fields(ResetOptions))


class InsertionTask:
    """Reset distribution, socket motion, relative observation (paper Alg. 2), sparse reward, termination."""

    def __init__(self, spec: TaskSpec) -> None:
        self.spec = spec
        s = spec.socket
        self.success_depth = s.depth - spec.success_tol
        self.nominal = np.zeros(6)  # joint offsets from the wrist (nominal TCP) frame
        self.nominal[3] = spec.socket_yaw
        self.reset_q = np.zeros(6)
        self.eps = np.array(spec.epsilon, dtype=float)
        self.action_scale = 1.0
        self._hole_w0 = np.array([0.0, 0.0, -spec.nominal_height])  # hole mouth in the wrist frame at rest
        self._hole_w0_list = self._hole_w0.tolist()
        self._sc, self._ss = math.cos(spec.socket_yaw), math.sin(spec.socket_yaw)
        self.motion: dict[str, Any] | None = None
        self.board_q0 = np.zeros(2)

    def sample_reset(self, rng: np.random.Generator, opts: ResetOptions) -> np.ndarray:
        sp = self.spec
        self.eps = np.array(opts.epsilon if opts.epsilon is not None else sp.epsilon, dtype=float)
        if opts.offset_range is not None:
            self.eps[:2] = opts.offset_range
        self.action_scale = opts.action_scale
        if opts.offset is not None:
            sigma = np.array(opts.offset, dtype=float)
            self.eps = np.maximum(self.eps, np.abs(sigma))
        else:
            sigma = rng.uniform(-self.eps, self.eps)
        q = self.nominal.copy()
        q[[0, 1, 2, 3]] += sigma
        self.reset_q = q
        c, s = math.cos(q[3]), math.sin(q[3])
        r0 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        m = self.spec.workspace_margin
        e = self.eps
        # Workspace box for the impedance targets, in the wrist frame, around the reset pose.
        reach = sp.workspace_xy if sp.workspace_xy is not None else max(e[0], e[1]) + m
        self.target_lo = np.array([q[0] - reach, q[1] - reach,
                                   q[2] - e[2] - self.spec.nominal_height - self.spec.socket.depth - 0.002,
                                   q[3] - e[3] - 0.1, -0.05, -0.05])
        self.target_hi = np.array([q[0] + reach, q[1] + reach, q[2] + 0.01, q[3] + e[3] + 0.1, 0.05, 0.05])
        self.workspace_lo = self.target_lo - np.array([0.002, 0.002, 0.002, 0.1, 0.2, 0.2])
        self.workspace_hi = self.target_hi + np.array([0.002, 0.002, 0.002, 0.1, 0.2, 0.2])
        self._ws = list(zip(self.workspace_lo.tolist(), self.workspace_hi.tolist(), strict=True))
        self._period = 1.0 / sp.control_hz
        self._rate = sp.control_hz
        g = sp.max_target_gap
        self._gap = np.array([g, g, g, 0.2, 0.2, 0.2])
        self._hole_rel = r0.T @ -np.array([q[0], q[1], q[2] + sp.nominal_height])
        # Scalars of the per-step hot path (plain floats: cheaper than numpy on 3-vectors). The reset pose
        # tilts only about z (q[4] = q[5] = 0), so q0^-1 q is the zyx quaternion of (rz - rz0, ry, rx).
        assert q[4] == 0.0 and q[5] == 0.0
        self._c0, self._s0 = c, s
        self._p0 = q[:3].tolist()
        self._rz0 = float(q[3])
        self._sl, self._sw = self.action_scale * sp.max_lin_speed, self.action_scale * sp.max_rot_speed
        self._lims = list(zip(self.target_lo.tolist(), self.target_hi.tolist(), self._gap.tolist(), strict=True))
        self.motion, self.board_q0 = None, np.zeros(2)
        if sp.motion is not None:  # drawn after the reset pose, so static tasks keep their distribution
            self._sample_motion(rng, opts, sigma)
        return q

    def _sample_motion(self, rng: np.random.Generator, opts: ResetOptions, sigma: np.ndarray) -> None:
        mo = self.spec.motion
        if isinstance(mo, WanderMotion):
            amp = rng.uniform(np.abs(sigma[:2]), np.maximum(self.eps[:2], np.abs(sigma[:2])))
            omega = 2 * math.pi * rng.uniform(*mo.freq_hz, 2)
            phi = np.arcsin(np.divide(-sigma[:2], amp, out=np.zeros(2), where=amp > 0))
            flip = rng.random(2) < 0.5
            phi = np.where(flip, math.pi - phi, phi)
            self.motion = {"kind": "wander", "sigma": sigma[:2].tolist(), "amplitude": amp.tolist(),
                           "omega": omega.tolist(), "phase": phi.tolist()}
            self._motion_arrays = (sigma[:2].tolist(), amp.tolist(), omega.tolist(), phi.tolist())
            self.board_q0 = np.zeros(2)
        else:
            assert isinstance(mo, CircleMotion)
            rng_max = mo.socket_range if opts.socket_range is None else opts.socket_range
            v_max = mo.socket_speed if opts.socket_speed is None else opts.socket_speed
            start = rng.uniform(-rng_max, rng_max, 2)
            radius = rng.uniform(*mo.radius)
            speed = rng.uniform(0.0, v_max)
            phase = rng.uniform(0.0, 2 * math.pi)
            direction = 1.0 if rng.random() < 0.5 else -1.0
            centre = start - radius * np.array([math.cos(phase), math.sin(phase)])
            self.motion = {"kind": "circle", "start": start.tolist(), "centre": centre.tolist(),
                           "radius": radius, "speed": speed, "phase": phase, "direction": direction,
                           "socket_range": rng_max, "socket_speed": v_max}
            # the angle's rate grouped as board_target evaluates it, left to right: direction * speed / radius
            self._motion_arrays = (centre.tolist(), phase, direction * speed / radius, radius)
            self.board_q0 = start

    def board_target(self, t: float) -> list[float]:
        """The board displacement (x, y) the drive should reach at time t (s)."""
        mo, arr = self.motion, self._motion_arrays
        assert mo is not None
        if mo["kind"] == "wander":
            sig, amp, omega, phase = arr
            return [s + a * math.sin(w * t + p) for s, a, w, p in zip(sig, amp, omega, phase, strict=True)]
        (cx, cy), phase, rate, r = arr
        a = phase + rate * t
        return [cx + r * math.cos(a), cy + r * math.sin(a)]

    # ----------------------------------------------------------------------------------------- controls
    def ctrl_for(self, action: np.ndarray, qpos: np.ndarray, act: np.ndarray) -> tuple[list[float], tuple]:
        """Impedance-target velocities for a normalised action, limited to the workspace and target gap.

        ``qpos``/``act``: the plug's pose and impedance targets, arrays or lists of floats. Returns (ctrl for
        the 6 joints, commanded twist in the reset frame in SI), as floats."""
        # Plain-float clipping (NaN passes through as with np.clip), unrolled: the per-step hot path.
        vals = action.tolist() if isinstance(action, np.ndarray) else [float(v) for v in action]
        ax, ay, az, aw = vals
        if ax < -1.0:
            ax = -1.0
        elif ax > 1.0:
            ax = 1.0
        if ay < -1.0:
            ay = -1.0
        elif ay > 1.0:
            ay = 1.0
        if az < -1.0:
            az = -1.0
        elif az > 1.0:
            az = 1.0
        if aw < -1.0:
            aw = -1.0
        elif aw > 1.0:
            aw = 1.0
        sl = self._sl
        vx, vy, vz, wz = ax * sl, ay * sl, az * sl, aw * self._sw
        c, s = self._c0, self._s0
        period, rate = self._period, self._rate
        a = act if isinstance(act, list) else act.tolist()
        q = qpos if isinstance(qpos, list) else qpos.tolist()
        # Joint rates x y z rz ry rx; each target a + r * period is clipped to the workspace box and to the
        # target gap around the joint, then turned back into a rate (unrolled: a loop costs twice as much).
        a0, a1, a2, a3, a4, a5 = a
        r0, r1 = c * vx - s * vy, s * vx + c * vy
        (l0, h0, g0), (l1, h1, g1), (l2, h2, g2), (l3, h3, g3), (l4, h4, g4), (l5, h5, g5) = self._lims
        q0, q1, q2, q3, q4, q5 = q
        n, lo, hi = a0 + r0 * period, l0, h0
        if q0 - g0 > lo:
            lo = q0 - g0
        if q0 + g0 < hi:
            hi = q0 + g0
        u0 = ((lo if n < lo else (hi if n > hi else n)) - a0) * rate
        n, lo, hi = a1 + r1 * period, l1, h1
        if q1 - g1 > lo:
            lo = q1 - g1
        if q1 + g1 < hi:
            hi = q1 + g1
        u1 = ((lo if n < lo else (hi if n > hi else n)) - a1) * rate
        n, lo, hi = a2 + vz * period, l2, h2
        if q2 - g2 > lo:
            lo = q2 - g2
        if q2 + g2 < hi:
            hi = q2 + g2
        u2 = ((lo if n < lo else (hi if n > hi else n)) - a2) * rate
        n, lo, hi = a3 + wz * period, l3, h3
        if q3 - g3 > lo:
            lo = q3 - g3
        if q3 + g3 < hi:
            hi = q3 + g3
        u3 = ((lo if n < lo else (hi if n > hi else n)) - a3) * rate
        n, lo, hi = a4 + 0.0 * period, l4, h4
        if q4 - g4 > lo:
            lo = q4 - g4
        if q4 + g4 < hi:
            hi = q4 + g4
        u4 = ((lo if n < lo else (hi if n > hi else n)) - a4) * rate
        n, lo, hi = a5 + 0.0 * period, l5, h5
        if q5 - g5 > lo:
            lo = q5 - g5
        if q5 + g5 < hi:
            hi = q5 + g5
        u5 = ((lo if n < lo else (hi if n > hi else n)) - a5) * rate
        ctrl = [u0, u1, u2, u3, u4, u5]
        return ctrl, (vx, vy, vz, 0.0, 0.0, wz)

    # --------------------------------------------------------------------------------------- observation
    # The rotations below are scalar float copies kept for per-step speed; the batched forms of the same
    # arithmetic (rotvec/quaternion conversions, R^T v) are in shield_data.geometry.
    def relative_pose(self, qpos) -> np.ndarray:
        """TCP pose relative to the reset pose, in the reset frame: position m + rotation vector rad."""
        return np.array(self.state12(qpos, (0.0,) * 6)[0][:6])

    def state12(self, qpos, qvel) -> tuple[list[float], tuple[float, ...]]:
        """One state's relative pose (position, rotation vector) and TCP twist in the reset frame (linear,
        angular) as 12 floats, and the relative quaternion (w, x, y, z).

        Plain float arithmetic, the per-step path of the env: joints x, y, z (slides) and rz, ry, rx
        (intrinsic zyx hinges), so omega = ez*rz' + Rz ey*ry' + Rz Ry ex*rx'."""
        x, y, z, rz, ry, rx = qpos.tolist() if isinstance(qpos, np.ndarray) else qpos
        vxj, vyj, vzj, wzj, wyj, wxj = qvel.tolist() if isinstance(qvel, np.ndarray) else qvel
        c0, s0 = self._c0, self._s0
        cos, sin = math.cos, math.sin
        px, py, pz = self._p0
        dx, dy = x - px, y - py
        # q_rel = qz(rz - rz0) qy(ry) qx(rx)
        hz, hy, hx = 0.5 * (rz - self._rz0), 0.5 * ry, 0.5 * rx
        cz, sz, cy, sy, cx, sx = cos(hz), sin(hz), cos(hy), sin(hy), cos(hx), sin(hx)
        a, b, cc, d = cz * cy, -sz * sy, cz * sy, sz * cy
        qw, qx, qy, qz = a * cx - b * sx, a * sx + b * cx, cc * cx + d * sx, d * cx - cc * sx
        if qw < 0.0:  # the same rotation; keeps the angle in [0, pi] as mju_quat2Vel does
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        sn = math.sqrt(qx * qx + qy * qy + qz * qz)
        k = 2.0 * math.atan2(sn, qw) / sn if sn >= 1e-15 else 0.0
        # angular velocity of the zyx joint chain, base frame
        Cz, Sz, Cy, Sy = cos(rz), sin(rz), cos(ry), sin(ry)
        ox, oy, oz = -Sz * wyj + Cz * Cy * wxj, Cz * wyj + Sz * Cy * wxj, wzj - Sy * wxj
        return [c0 * dx + s0 * dy, -s0 * dx + c0 * dy, z - pz, qx * k, qy * k, qz * k,
                c0 * vxj + s0 * vyj, -s0 * vxj + c0 * vyj, vzj, c0 * ox + s0 * oy, -s0 * ox + c0 * oy, oz], (
                    qw, qx, qy, qz)

    @staticmethod
    def rotate_inverse(q: tuple[float, ...], v: list[float]) -> list[float]:
        """R(q)^T v for a unit quaternion (w, x, y, z) and a 3-vector, in floats."""
        w, x, y, z = q
        a, b, c = v
        # t = 2 (u x v) with u = -(x, y, z) for the conjugate; v' = v + w t + u x t
        tx, ty, tz = 2.0 * (z * b - y * c), 2.0 * (x * c - z * a), 2.0 * (y * a - x * b)
        return [a + w * tx - (y * tz - z * ty), b + w * ty - (z * tx - x * tz), c + w * tz - (x * ty - y * tx)]

    def outside(self, qpos) -> bool:
        """Whether the plug has left the workspace box (any joint beyond its bound)."""
        q0, q1, q2, q3, q4, q5 = qpos.tolist() if isinstance(qpos, np.ndarray) else qpos
        (l0, h0), (l1, h1), (l2, h2), (l3, h3), (l4, h4), (l5, h5) = self._ws
        return (q0 < l0 or q0 > h0 or q1 < l1 or q1 > h1 or q2 < l2 or q2 > h2 or q3 < l3 or q3 > h3
                or q4 < l4 or q4 > h4 or q5 < l5 or q5 > h5)

    def hole_rel(self, board_q: np.ndarray | None = None) -> np.ndarray:
        """Privileged: the hole mouth centre in the reset frame (scripted demonstrators only)."""
        if board_q is None or self.motion is None:
            return self._hole_rel.copy()
        bx, by = board_q.tolist() if isinstance(board_q, np.ndarray) else board_q
        hx, hy, hz = self._hole_w0_list
        px, py, pz = self._p0
        dx, dy, c, s = hx + bx - px, hy + by - py, self._c0, self._s0
        return np.array([c * dx + s * dy, -s * dx + c * dy, hz - pz])  # R0^T (hole_w - reset position)

    def insertion(self, qpos, board_q: np.ndarray | None = None) -> tuple[float, bool]:
        """(depth of the tip below the socket mouth, tip inside the hole's outline)."""
        q = qpos.tolist() if isinstance(qpos, np.ndarray) else qpos
        return self.depth(q), self.inside(q, board_q)

    def depth(self, q: list[float]) -> float:
        """Depth of the tip below the socket mouth (m), from the plug's joints as floats."""
        return -(q[2] - self._hole_w0_list[2])

    def inside(self, q: list[float], board_q=None) -> bool:
        """Whether the tip lies inside the hole's outline (in the board plane), joints as floats."""
        hx, hy, _ = self._hole_w0_list
        if board_q is not None and self.motion is not None:
            bx, by = board_q.tolist() if isinstance(board_q, np.ndarray) else board_q
            hx, hy = hx + bx, hy + by
        dx, dy = q[0] - hx, q[1] - hy
        c, s = self._sc, self._ss
        return self.spec.socket.contains(c * dx + s * dy, -s * dx + c * dy)


class InsertionEnv(gym.Env):
    """Gymnasium env of one insertion task under one condition.

    Observation: by ``modality`` (``observation.MODALITIES``): a flat float32 Box of state components for
    ``pose`` / ``pose-ft``; a Dict ``{"state", "image"}`` for the image modalities.
    Action: normalised TCP velocity (vx, vy, vz, wz) in the reset frame, in [-1, 1].
    Reward: 1 on success (tip within tolerance of full depth and inside the hole), else 0.
    ``terminated``: success, leaving the workspace, or the force/torque limit. ``truncated``: time limit or
    a physics fault (``info["sim_fault"]``, reason in ``info["sim_fault_reason"]``).
    ``info``: ``state`` (the full ``observation.state`` row, as measured: with sensor noise when on),
    ``true_state`` (the same row without noise), ``hole_rel`` and ``hole_yaw_rel`` (the socket's yaw in the
    reset frame, rad; both privileged, for scripted stand-ins of people), ``insertion_time_s`` (time of
    success, else None), and ``image`` whenever the camera is on.

    Args:
        task: a task name of ``tasks.TASKS`` or a TaskSpec.
        modality: observation spec name; None: the task's (``pose-ft``, ``vision-ft`` for the moving HDMI).
        render_mode: None or ``rgb_array`` (``render()`` returns the wrist camera frame).
        condition: ``tasks.CONDITIONS`` name applied to the task.
        image_size: (height, width) of the wrist camera.
        camera: render the wrist camera every step; default: when the modality observes images.
        robot: ``arm.ROBOTS``: ``floating`` (the plug on six Cartesian impedance joints) or ``iiwa`` (the plug
            on a KUKA iiwa 14 under Cartesian impedance, ``arm.ArmPhysics``); same observations and actions.
        sensor_noise: ``noise.SensorNoise`` levels applied to the observation (None or True: the default
            levels; False: exact signals); ``info["true_state"]`` holds the true row.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, task: str | TaskSpec = "nist-usb", modality: str | None = None,
                 render_mode: str | None = None, *, condition: str = "perturbation",
                 image_size: tuple[int, int] = (64, 64), camera: bool | None = None,
                 sensor_noise: SensorNoise | bool | None = None, robot: str = "floating") -> None:
        base = get_task(task) if isinstance(task, str) else task
        self.spec_task = apply_condition(base, condition)
        self.condition = self.spec_task.condition
        modality = self.spec_task.modality if modality is None else modality
        self.modality = modality
        self.obs_spec = get_modality(modality)
        self._obs_idx = np.array(self.obs_spec.indices())
        self._ext = any(i >= len(schema.STATE_NAMES) for i in self._obs_idx)
        i0 = int(self._obs_idx[0])
        contiguous = np.array_equal(self._obs_idx, np.arange(i0, i0 + len(self._obs_idx)))
        self._obs_slice = slice(i0, i0 + len(self._obs_idx)) if contiguous else None
        sp = self.spec_task
        if robot not in ROBOTS:
            raise ConfigError("robot", robot, f"unknown robot; known: {', '.join(ROBOTS)}")
        self.robot = robot
        self.physics = (InsertionPhysics(sp.compile(), sp.penetration_limit, sp.max_speed) if robot == "floating"
                        else ArmPhysics(sp, sp.penetration_limit, sp.max_speed))
        self.task = InsertionTask(sp)
        self.nstep = sp.nstep
        self.max_steps = sp.max_steps
        if render_mode not in (None, "rgb_array"):
            raise ConfigError("render_mode", render_mode, "must be None or 'rgb_array'")
        h, w = (int(v) for v in image_size)
        if h < 1 or w < 1:
            raise ConfigError("image_size", image_size, "must be positive (height, width)")
        self.image_size = (h, w)
        self.camera_on = self.obs_spec.image if camera is None else bool(camera)
        if self.obs_spec.image and not self.camera_on:
            raise ConfigError("camera", camera, f"modality {modality} observes the camera")
        self._camera = None
        n_state = len(self._obs_idx)
        state_space = gym.spaces.Box(-np.inf, np.inf, (n_state,), np.float32)
        if self.obs_spec.image:
            self.observation_space = gym.spaces.Dict({
                STATE_KEY: state_space,
                IMAGE_KEY: gym.spaces.Box(0, 255, (h, w, 3), np.uint8),
            })
        else:
            self.observation_space = state_space
        self.action_space = gym.spaces.Box(-1.0, 1.0, (len(schema.ACTION_NAMES_XYZRZ),), np.float32)
        self.render_mode = render_mode
        self._state = np.zeros(len(schema.STATE_NAMES))
        self._ext_state = np.zeros(len(schema.STATE_NAMES) + 6)
        self._wrench: list[float] = [0.0] * 6
        self._t = 0
        self._image: np.ndarray | None = None
        self._success_step: int | None = None
        self._last_cmd: tuple = (0.0,) * 6
        self.options = ResetOptions()
        if sensor_noise is not None and not isinstance(sensor_noise, (bool, SensorNoise)):
            raise ConfigError("sensor_noise", sensor_noise, "must be a SensorNoise, True, False or None")
        self.sensor_noise = (SensorNoise.none() if sensor_noise is False else
                             SensorNoise() if sensor_noise in (None, True) else sensor_noise)
        self._noise_streams = NoiseStreams()
        self._noise = None
        self._true_state = np.zeros(len(schema.STATE_NAMES))

    # ------------------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        unknown = sorted(set(options or {}) - set(RESET_OPTION_NAMES))
        if unknown:
            raise ConfigError("options", unknown, f"unknown reset options; known: {list(RESET_OPTION_NAMES)}")
        self.options = ResetOptions(**(options or {}))
        o = self.options
        if (o.socket_range is not None or o.socket_speed is not None) and not isinstance(
                self.spec_task.motion, CircleMotion):
            raise ConfigError("options.socket_range" if o.socket_range is not None else "options.socket_speed",
                              o.socket_range if o.socket_range is not None else o.socket_speed,
                              f"task {self.spec_task.name} ({self.condition}) has no circling socket")
        q = self.task.sample_reset(self.np_random, self.options)
        self._hole_yaw_rel = float(self.task.nominal[3] - self.task.reset_q[3])
        noise_rng = self._noise_streams.generator(seed)  # its own stream: the reset above is unchanged
        self._noise = (self.sensor_noise.start(noise_rng, self.spec_task.control_hz)
                       if o.noise and self.sensor_noise.enabled else None)
        self.physics.reset(q, self.task.board_q0 if self.physics.moving else None)
        self._t = 0
        self._success_step = None
        self._wrench = self.physics.data.sensordata[:6].tolist()  # the F/T reading at rest, after mj_forward
        self._update_state()
        self._render_frame()
        return self._obs(), self._info(success=False, fault="")

    def step(self, action):
        ph, task, sp = self.physics, self.task, self.spec_task
        if self._noise is not None:
            action = self._noise.delay(action)
        q0, act, board_act = ph.control_lists()
        ctrl, self._last_cmd = task.ctrl_for(action, q0, act)
        if board_act is not None:  # the board's drive: reach the trajectory's next point in one period
            hz = sp.control_hz
            (bx, by), (ax, ay) = task.board_target((self._t + 1) / hz), board_act
            ctrl = [*ctrl, (bx - ax) * hz, (by - ay) * hz]
        self._wrench = w = ph.step(ctrl, self.nstep)
        self._t += 1
        # One conversion to floats per step, shared by the checks and the observation.
        q, v, board, q_all, v_all = ph.state_lists()
        reason = ph.fault(w, q, v, q_all, v_all)
        fault = bool(reason)
        self._update_state(q, v)
        # The outline test only at depth (it is the costly half on the polygon sockets, e.g. HDMI).
        success = (not fault) and task.depth(q) >= task.success_depth and task.inside(q, board)
        out = task.outside(q)
        fx, fy, fz, tx, ty, tz = w
        over = math.sqrt(fx * fx + fy * fy + fz * fz) > sp.force_limit or (
            math.sqrt(tx * tx + ty * ty + tz * tz) > sp.torque_limit)
        terminated = success or ((out or over) and not fault)
        truncated = (not terminated) and (fault or self._t >= self.max_steps)
        if success:
            self._success_step = self._t
        if self.camera_on:
            self._render_frame()
        info = self._info(success=success, fault=reason, board=board)
        info["workspace_exit"], info["force_limit"] = out, over
        return self._obs(), float(success), bool(terminated), bool(truncated), info

    @property
    def last_cmd(self) -> np.ndarray:
        """The last commanded twist in the reset frame (vx, vy, vz, wx, wy, wz; SI), as logged."""
        return np.array(self._last_cmd)

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        if self._image is None:
            return self._ensure_camera().render(self.physics.data)
        return self._image

    def close(self) -> None:
        if self._camera is not None:
            self._camera.close()
            self._camera = None
        super().close()

    # ---------------------------------------------------------------------------------------- internals
    def _ensure_camera(self):
        if self._camera is None:
            from shield_data.sim_collect.rendering import WristCamera

            self._camera = WristCamera(self.physics.model, "wrist_cam", *self.image_size)
        return self._camera

    def _render_frame(self) -> None:
        if self.camera_on:
            self._image = self._ensure_camera().render(self.physics.data)

    def _update_state(self, q: list[float] | None = None, v: list[float] | None = None) -> None:
        ph, task = self.physics, self.task
        s = self._state
        q = ph.qpos.tolist() if q is None else q
        if not math.isfinite(sum(q)):
            s[:] = 0.0
            self._ext_state[:] = 0.0
            self._true_state[:] = 0.0
            return
        row, qrel = task.state12(q, ph.qvel.tolist() if v is None else v)
        if self._noise is None:
            s[:] = row + self._wrench
        else:  # measured = true + noise, at the observation boundary only
            self._true_state[:] = row + self._wrench
            row, w = self._noise.measure(row, self._wrench)
            s[:] = row + w
            if self._ext:  # the TCP frame as measured
                qrel = rotvec_to_quat(row[3:6])
        if self._ext:
            self._ext_state[:18] = s
            self._ext_state[18:24] = task.rotate_inverse(qrel, row[6:9]) + task.rotate_inverse(qrel, row[9:12])

    def _obs(self):
        src = self._ext_state if self._ext else self._state
        state = (src[self._obs_slice] if self._obs_slice is not None else src[self._obs_idx]).astype(np.float32)
        if self.obs_spec.image:
            return {STATE_KEY: state, IMAGE_KEY: self._image}
        return state

    def _info(self, *, success: bool, fault: str, board=None) -> dict[str, Any]:
        if board is None and self.physics.moving:
            board = self.physics.board_qpos
        s = self._state
        info = {"state": s.copy(), "step": self._t, "success": success, "sim_fault": bool(fault),
                "true_state": (s if self._noise is None else self._true_state).copy(),
                "hole_rel": self.task.hole_rel(board), "is_success": success,
                "hole_yaw_rel": self._hole_yaw_rel,
                "insertion_time_s": (self._success_step / self.spec_task.control_hz
                                     if self._success_step is not None else None)}
        if fault:
            info["sim_fault_reason"] = fault
        if self.camera_on:
            info["image"] = self._image
        return info

    # ------------------------------------------------------------------------------------- for loggers
    @property
    def t_ns(self) -> int:
        return int(self._t * round(1e9 / self.spec_task.control_hz))

    def tcp_pose_abs(self) -> np.ndarray:
        """The measured TCP pose in the base frame (with the step's pose noise when noise is on)."""
        pose = self.physics.tcp_pose_abs()
        if self._noise is None:
            return pose
        return perturb_abs_pose(pose, self._noise.last_pose_noise, self.task._c0, self.task._s0)

    def episode_meta(self) -> dict[str, Any]:
        """Reset-time metadata for the log: task, condition, epsilon, nominal and reset poses (base frame)."""
        sp, task = self.spec_task, self.task
        sock = self.physics.socket_pose_abs()
        wrist = np.array(sp.socket_pos) + np.array([0, 0, sp.nominal_height])
        r = task.reset_q
        rpos = wrist + np.array([r[0], r[1], r[2]])
        meta = {
            "task": sp.name,
            "task_description": sp.description,
            "condition": self.condition,
            "epsilon": task.eps.tolist(),
            "action_scale": task.action_scale,
            "nominal_pose": [*wrist.tolist(), 0.0, 0.0, sp.socket_yaw],
            "reset_pose": [*rpos.tolist(), float(r[5]), float(r[4]), float(r[3])],
            "socket_pose": sock.tolist(),
            "hole_size": list(sp.socket.hole),
            "clearance": sp.socket.clearance,
            "control_hz": sp.control_hz,
            "physics_dt": sp.timestep,
            "modality": self.modality,
            "robot": self.robot,
            "sensor_noise": self.sensor_noise.as_meta(self._noise is not None),
        }
        if self.robot == "iiwa":
            meta["robot_type"] = IIWA_ROBOT_TYPE
        if task.motion is not None:
            meta["socket_motion"] = task.motion
        if self.camera_on:
            meta["camera"] = {"name": CAMERA_NAME, "height": self.image_size[0], "width": self.image_size[1],
                              "fovy_deg": sp.camera.fovy}
        return meta
