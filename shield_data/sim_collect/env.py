"""InsertionEnv: a gymnasium env for a grasped plug driven by a Cartesian-velocity impedance controller.

dm_control shape: ``InsertionPhysics`` has named accessors over MjModel/MjData, ``InsertionTask`` owns the
reset distribution, observation, reward and termination, and ``InsertionEnv`` speaks gymnasium.
One control period (1/20 s) is one ``mj_step(m, d, nstep)`` call; the wrench is averaged over the period
from the per-physics-step sensor record of ``mujoco.rollout``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import gymnasium as gym
import mujoco
from mujoco import _rollout
import numpy as np

from shield_data import schema
from shield_data.errors import ConfigError, PhysicsError
from shield_data.sim_collect.tasks import TaskSpec, get_task

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_CTRL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL)


class InsertionPhysics:
    """MjModel + MjData with the accessors the task needs. Joint order: x, y, z, rz, ry, rx."""

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.nstate = mujoco.mj_stateSize(model, _STATE_SPEC)
        self._state = np.zeros((1, self.nstate))
        self._warm = np.zeros((1, model.nv))
        self._ctrl = np.zeros((1, 0, model.nu))
        self._rollout = _rollout.Rollout(nthread=0)
        self._tcp_site = model.site("tcp").id
        self._socket_site = model.site("socket_top").id
        self.penetration_limit = 5e-4

    def reset(self, qpos: np.ndarray) -> None:
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos
        d.act[:] = qpos  # the impedance targets start at the current pose
        mujoco.mj_forward(m, d)

    def step(self, ctrl: np.ndarray, nstep: int) -> np.ndarray:
        """Advance one control period; returns the wrench averaged over its ``nstep`` physics steps.

        ``mujoco.rollout`` runs the ``nstep`` physics steps in C on this MjData (bit-identical to
        ``mj_step(m, d, nstep)``) and records the F/T sensor at every step, so the average costs no
        Python per physics step."""
        m, d = self.model, self.data
        if self._ctrl.shape[1] != nstep:
            self._ctrl = np.zeros((1, nstep, m.nu))
            self._sensor = np.zeros((1, nstep, m.nsensordata))
            self._rstate = np.zeros((1, nstep, self.nstate))
        d.ctrl[:] = ctrl
        self._ctrl[0, :] = ctrl
        mujoco.mj_getState(m, d, self._state[0], _STATE_SPEC)
        self._warm[0] = d.qacc_warmstart
        self._rollout.rollout([m], [d], nstep, _CTRL_SPEC, self._state, self._warm, self._ctrl,
                              self._rstate, self._sensor, None)
        return self._sensor[0].sum(axis=0) * (1.0 / nstep)

    # accessors -----------------------------------------------------------------------------------------
    @property
    def qpos(self) -> np.ndarray:
        return self.data.qpos

    @property
    def qvel(self) -> np.ndarray:
        return self.data.qvel

    def tcp_pose_abs(self) -> np.ndarray:
        """TCP pose in the base frame: x, y, z, qw, qx, qy, qz."""
        d = self.data
        mujoco.mj_kinematics(self.model, d)
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, d.site_xmat[self._tcp_site])
        return np.concatenate([d.site_xpos[self._tcp_site], q])

    def socket_pose_abs(self) -> np.ndarray:
        d = self.data
        q = np.empty(4)
        mujoco.mju_mat2Quat(q, d.site_xmat[self._socket_site])
        return np.concatenate([d.site_xpos[self._socket_site], q])

    def max_penetration(self) -> float:
        d = self.data
        return float(-d.contact.dist.min()) if d.ncon else 0.0


def _euler_zyx_to_quat(rz: float, ry: float, rx: float) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_euler2Quat(q, np.array([rz, ry, rx]), "zyx")  # intrinsic, as the joint chain
    return q


def _quat_rotvec(q: np.ndarray) -> np.ndarray:
    v = np.empty(3)
    mujoco.mju_quat2Vel(v, q, 1.0)
    return v


@dataclasses.dataclass
class ResetOptions:
    """Per-episode knobs (the curriculum hooks), passed as ``env.reset(options=...)`` and logged.

    Attributes:
        epsilon: reset perturbation bound (x, y, z, rz) in m / rad; None keeps the task's.
        action_scale: fraction of the task's maximum speed that action 1.0 means (action-space curriculum).
    """

    epsilon: tuple[float, float, float, float] | None = None
    action_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.epsilon is not None:
            self.epsilon = tuple(float(e) for e in self.epsilon)  # type: ignore[assignment]
            if len(self.epsilon) != 4 or min(self.epsilon) < 0:
                raise ConfigError("options.epsilon", self.epsilon, "needs 4 non-negative bounds")
        if not 0 < self.action_scale <= 1:
            raise ConfigError("options.action_scale", self.action_scale, "must be in (0, 1]")


class InsertionTask:
    """Reset distribution, relative observation (paper Alg. 2), sparse reward and termination."""

    def __init__(self, spec: TaskSpec) -> None:
        self.spec = spec
        s = spec.socket
        self.hole_half = np.array(s.hole) / 2
        self.success_depth = s.depth - spec.success_tol
        self.nominal = np.zeros(6)  # joint offsets from the wrist (nominal TCP) frame
        self.reset_q = np.zeros(6)
        self.eps = np.array(spec.epsilon, dtype=float)
        self.action_scale = 1.0
        self._r0 = np.eye(3)
        self._q0inv = np.array([1.0, 0, 0, 0])
        self._cmd_index = np.array([0, 1, 2, 3, 3, 3])
        self._cmd_mask = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 1.0])

    def sample_reset(self, rng: np.random.Generator, opts: ResetOptions) -> np.ndarray:
        self.eps = np.array(opts.epsilon if opts.epsilon is not None else self.spec.epsilon, dtype=float)
        self.action_scale = opts.action_scale
        sigma = rng.uniform(-self.eps, self.eps)
        q = self.nominal.copy()
        q[[0, 1, 2, 3]] += sigma
        self.reset_q = q
        c, s = math.cos(q[3]), math.sin(q[3])
        self._r0 = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        q0 = _euler_zyx_to_quat(q[3], q[4], q[5])
        self._q0inv = np.array([q0[0], -q0[1], -q0[2], -q0[3]])
        m = self.spec.workspace_margin
        e = self.eps
        # Workspace box for the impedance targets, in the wrist frame, around the reset pose.
        reach = max(e[0], e[1]) + m
        self.target_lo = np.array([q[0] - reach, q[1] - reach,
                                   q[2] - e[2] - self.spec.nominal_height - self.spec.socket.depth - 0.002,
                                   q[3] - e[3] - 0.1, -0.05, -0.05])
        self.target_hi = np.array([q[0] + reach, q[1] + reach, q[2] + 0.01, q[3] + e[3] + 0.1, 0.05, 0.05])
        self.workspace_lo = self.target_lo - np.array([0.002, 0.002, 0.002, 0.1, 0.2, 0.2])
        self.workspace_hi = self.target_hi + np.array([0.002, 0.002, 0.002, 0.1, 0.2, 0.2])
        sp = self.spec
        self._cmd_scale = self.action_scale * np.array([sp.max_lin_speed] * 3 + [sp.max_rot_speed])
        # cmd (reset-frame twist vx vy vz wx wy wz) -> joint rates (x y z rz ry rx) of the wrist frame
        self._r0_6 = np.zeros((6, 6))
        self._r0_6[:3, :3] = self._r0
        self._r0_6[3, 5] = 1.0
        self._period = 1.0 / sp.control_hz
        self._rate = sp.control_hz
        g = sp.max_target_gap
        self._gap = np.array([g, g, g, 0.2, 0.2, 0.2])
        self._hole_rel = self._r0.T @ -np.array([q[0], q[1], q[2] + sp.nominal_height])
        return q

    # ----------------------------------------------------------------------------------------- controls
    def ctrl_for(self, action: np.ndarray, qpos: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Impedance-target velocities for a normalised action, limited to the workspace and target gap.

        Returns (ctrl for the 6 joints, commanded twist in the reset frame in SI)."""
        a = np.clip(action, -1.0, 1.0) * self._cmd_scale
        cmd = a[self._cmd_index] * self._cmd_mask
        ctrl = self._r0_6 @ cmd
        nxt = act + ctrl * self._period
        lo = np.maximum(self.target_lo, qpos - self._gap)
        hi = np.minimum(self.target_hi, qpos + self._gap)
        np.clip(nxt, lo, hi, out=nxt)
        return (nxt - act) * self._rate, cmd

    # --------------------------------------------------------------------------------------- observation
    def relative_pose(self, qpos: np.ndarray) -> np.ndarray:
        """TCP pose relative to the reset pose, in the reset frame: position m + rotation vector rad."""
        p = self._r0.T @ (qpos[:3] - self.reset_q[:3])
        q = _euler_zyx_to_quat(qpos[3], qpos[4], qpos[5])
        qr = np.empty(4)
        mujoco.mju_mulQuat(qr, self._q0inv, q)
        return np.concatenate([p, _quat_rotvec(qr)])

    def twist(self, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """TCP twist in the reset frame (linear m/s, angular rad/s)."""
        rz, ry = qpos[3], qpos[4]
        cz, sz, cy, sy = math.cos(rz), math.sin(rz), math.cos(ry), math.sin(ry)
        # omega = ez*rz' + Rz(rz) ey*ry' + Rz(rz) Ry(ry) ex*rx'
        w = np.array([-sz * qvel[4] + cz * cy * qvel[5],
                      cz * qvel[4] + sz * cy * qvel[5],
                      qvel[3] - sy * qvel[5]])
        return np.concatenate([self._r0.T @ qvel[:3], self._r0.T @ w])

    def hole_rel(self) -> np.ndarray:
        """Privileged: the hole mouth centre in the reset frame (scripted demonstrators only)."""
        return self._hole_rel.copy()

    def insertion(self, qpos: np.ndarray) -> tuple[float, bool]:
        """(depth of the tip below the socket mouth, tip inside the hole's x/y)."""
        depth = -(qpos[2] + self.spec.nominal_height)
        inside = abs(qpos[0]) < self.hole_half[0] and abs(qpos[1]) < self.hole_half[1]
        return depth, inside


class InsertionEnv(gym.Env):
    """Gymnasium env of one insertion task.

    Observation: ``observation.state`` (schema.STATE_NAMES) restricted to the modality's components.
    Action: normalised TCP velocity (vx, vy, vz, wz) in the reset frame, in [-1, 1].
    Reward: 1 on success (tip within tolerance of full depth and inside the hole), else 0.
    ``terminated``: success, leaving the workspace, or the force limit. ``truncated``: time limit or a
    physics fault (``info["sim_fault"]``).
    """

    metadata = {"render_modes": [], "render_fps": 20}

    def __init__(self, task: str | TaskSpec = "nist-usb", modality: str = "pose-ft",
                 render_mode: str | None = None) -> None:
        self.spec_task = get_task(task) if isinstance(task, str) else task
        self.modality = modality
        self._obs_idx = np.array(schema.state_indices(modality))
        self.physics = InsertionPhysics(self.spec_task.compile())
        self.task = InsertionTask(self.spec_task)
        self.nstep = self.spec_task.nstep
        self.max_steps = self.spec_task.max_steps
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (len(self._obs_idx),), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (len(schema.ACTION_NAMES_XYZRZ),), np.float32)
        self.render_mode = render_mode
        self._state = np.zeros(len(schema.STATE_NAMES))
        self._wrench = np.zeros(6)
        self._t = 0
        self.last_cmd = np.zeros(6)
        self.options = ResetOptions()

    # ------------------------------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        unknown = sorted(set(options or {}) - {f.name for f in dataclasses.fields(ResetOptions)})
        if unknown:
            raise ConfigError("options", unknown, f"unknown reset options; known: "
                                                  f"{[f.name for f in dataclasses.fields(ResetOptions)]}")
        self.options = ResetOptions(**(options or {}))
        q = self.task.sample_reset(self.np_random, self.options)
        self.physics.reset(q)
        self._t = 0
        self._wrench = self.physics.data.sensordata[:6].copy()  # the F/T reading at rest, after mj_forward
        self._update_state()
        return self._obs(), self._info(success=False, fault=False)

    def step(self, action):
        ph, task = self.physics, self.task
        ctrl, self.last_cmd = task.ctrl_for(np.asarray(action, dtype=float), ph.qpos, ph.data.act)
        self._wrench = ph.step(ctrl, self.nstep)
        self._t += 1
        qpos = ph.qpos
        fault = not math.isfinite(qpos.sum() + self._wrench.sum()) or (
            ph.max_penetration() > ph.penetration_limit)
        self._update_state()
        depth, inside = task.insertion(qpos)
        success = (not fault) and inside and depth >= task.success_depth
        out = bool((qpos < task.workspace_lo).any() or (qpos > task.workspace_hi).any())
        f = self._wrench
        over = math.sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]) > self.spec_task.force_limit
        terminated = success or ((out or over) and not fault)
        truncated = (not terminated) and (fault or self._t >= self.max_steps)
        info = self._info(success=success, fault=fault)
        info["workspace_exit"], info["force_limit"] = out, over
        return self._obs(), float(success), bool(terminated), bool(truncated), info

    # ---------------------------------------------------------------------------------------- internals
    def _update_state(self) -> None:
        ph, task = self.physics, self.task
        s = self._state
        if not math.isfinite(ph.qpos.sum()):
            s[:] = 0.0
            return
        s[0:6] = task.relative_pose(ph.qpos)
        s[6:12] = task.twist(ph.qpos, ph.qvel)
        s[12:18] = self._wrench

    def _obs(self) -> np.ndarray:
        return self._state[self._obs_idx].astype(np.float32)

    def _info(self, *, success: bool, fault: bool) -> dict[str, Any]:
        return {"state": self._state.copy(), "step": self._t, "success": success, "sim_fault": fault,
                "hole_rel": self.task.hole_rel(), "is_success": success}

    # ------------------------------------------------------------------------------------- for loggers
    @property
    def t_ns(self) -> int:
        return int(self._t * round(1e9 / self.spec_task.control_hz))

    def tcp_pose_abs(self) -> np.ndarray:
        return self.physics.tcp_pose_abs()

    def episode_meta(self) -> dict[str, Any]:
        """Reset-time metadata for the log: task, epsilon, nominal and reset poses (base frame)."""
        sp, task = self.spec_task, self.task
        sock = self.physics.socket_pose_abs()
        wrist = np.array(sp.socket_pos) + np.array([0, 0, sp.nominal_height])
        r = task.reset_q
        c, s = math.cos(sp.socket_yaw), math.sin(sp.socket_yaw)
        rpos = wrist + np.array([c * r[0] - s * r[1], s * r[0] + c * r[1], r[2]])
        return {
            "task": sp.name,
            "task_description": sp.description,
            "epsilon": task.eps.tolist(),
            "action_scale": task.action_scale,
            "nominal_pose": [*wrist.tolist(), 0.0, 0.0, sp.socket_yaw],
            "reset_pose": [*rpos.tolist(), float(r[5]), float(r[4]), sp.socket_yaw + float(r[3])],
            "socket_pose": sock.tolist(),
            "hole_size": list(sp.socket.hole),
            "clearance": sp.socket.clearance,
            "control_hz": sp.control_hz,
            "physics_dt": sp.timestep,
            "modality": self.modality,
        }
