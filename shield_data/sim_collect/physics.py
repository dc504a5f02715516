"""What every embodiment of the grasped plug shares: the F/T period mean, the plug's accessors, and the
physics-health check (non-finite state, MuJoCo warnings, a protective stop, runaway speed, penetration)."""

from __future__ import annotations

import math

import mujoco
import numpy as np

FAULT_WARNINGS = {
    int(mujoco.mjtWarning.mjWARN_BADQACC): "bad_qacc",
    int(mujoco.mjtWarning.mjWARN_BADQVEL): "bad_qvel",
    int(mujoco.mjtWarning.mjWARN_BADQPOS): "bad_qpos",
    int(mujoco.mjtWarning.mjWARN_BADCTRL): "bad_ctrl",
}
"""MuJoCo warnings that mean the integration failed (MuJoCo then resets the data, which hides the NaN)."""
_W0, _W1 = min(FAULT_WARNINGS), max(FAULT_WARNINGS) + 1
assert sorted(FAULT_WARNINGS) == list(range(_W0, _W1)), "fault warnings must be contiguous ids"
_FAULT_NAMES = [FAULT_WARNINGS[i] for i in range(_W0, _W1)]
_mul_mat_t_vec = mujoco.mju_mulMatTVec


class PlugPhysics:
    """Base of ``env.InsertionPhysics`` (the floating plug) and ``arm.ArmPhysics`` (the plug on the iiwa).

    A subclass builds ``model`` and ``data``, sets ``_qpos``, ``_qvel`` and ``_act`` (the plug's pose, twist
    and impedance targets as x, y, z, rz, ry, rx), ``moving`` (and ``_bq``, the board's two qpos), then calls
    :meth:`_init_plug`. It may set ``_stop`` (a protective stop's reason, reported as the fault) and
    ``_check_all_finite`` (check every joint for NaN, not only the plug's)."""

    _stop = ""
    _check_all_finite = True

    def _init_plug(self, penetration_limit: float, max_speed: float) -> None:
        model, d = self.model, self.data
        self.penetration_limit = penetration_limit
        self.max_speed = max_speed
        # F/T history: per sensor [user, cursor, nsample times, nsample x 3 values] in d.history. One
        # (2, nsample, 3) view of both sensors' sample values (d.history never moves), so the period's mean is
        # a single reduction.
        ids = [model.sensor("ft_force").id, model.sensor("ft_torque").id]
        n = self._hist_n = int(model.sensor_history[ids[0], 0])
        fa, ta = (int(model.sensor_historyadr[i]) for i in ids)
        h = d.history
        self._ft_samples = np.lib.stride_tricks.as_strided(
            h[fa + 2 + n:], shape=(2, n, 3), strides=((ta - fa) * h.itemsize, 3 * h.itemsize, h.itemsize),
            writeable=False)
        self._mean = np.empty(6)
        self._mean23 = self._mean.reshape(2, 3)
        self._inv_n = 1.0 / n
        # The same samples as two contiguous (n, 3) blocks, for mju_mulMatTVec against ones: it zeroes the
        # result and adds row after row, the in-order sum of the einsum, bit for bit, in less time.
        self._ft_blocks = [(h[a + 2 + n:a + 2 + 4 * n].reshape(n, 3), self._mean[3 * k:3 * k + 3])
                           for k, a in enumerate((fa, ta))]
        self._ones_n = np.ones(n)
        self._tcp_site = model.site("tcp").id
        self._socket_site = model.site("socket_top").id
        self._qpos_all, self._qvel_all = d.qpos, d.qvel  # views: MjData's arrays never move
        self._warn_seen = np.zeros(_W1 - _W0, dtype=np.int64)
        self._warn_total = 0
        self._warn_view = d.warning.number[_W0:_W1]

    def _check_nstep(self, nstep: int) -> None:
        if nstep != self._hist_n:
            raise ValueError(f"nstep={nstep} differs from the F/T history length {self._hist_n}")

    def _ft_mean(self) -> list[float]:
        """The wrench (6 floats) averaged over the last control period's physics steps: the mean needs no
        ordering of the circular buffers, every slot of force and torque is summed."""
        # Each sensor's slots summed in order from +0.0 (as the einsum over ``_ft_samples``; tested bit for
        # bit): mju_mulMatTVec(res, block, ones) is res = 0, then res += row * 1.0 for every row.
        (force, f_res), (torque, t_res) = self._ft_blocks
        ones = self._ones_n
        _mul_mat_t_vec(f_res, force, ones)
        _mul_mat_t_vec(t_res, torque, ones)
        inv = self._inv_n
        return [x * inv for x in self._mean.tolist()]

    def _rebase_warnings(self) -> None:
        """Count MuJoCo's warnings from here on (after a reset)."""
        self._warn_seen[:] = self._warnings()
        self._warn_total = int(self._warn_seen.sum())

    # accessors -----------------------------------------------------------------------------------------
    @property
    def qpos(self) -> np.ndarray:
        return self._qpos

    @property
    def qvel(self) -> np.ndarray:
        return self._qvel

    @property
    def act(self) -> np.ndarray:
        return self._act

    @property
    def board_qpos(self) -> np.ndarray:
        """Board displacement (x, y) from its rest pose, in the base frame (zeros for a static board)."""
        return self.data.qpos[self._bq] if self.moving else np.zeros(2)

    def board_lists(self) -> tuple[list[float], list[float]]:
        """A moving board's displacement and its drive's set point (act 6-7), x and y each, as floats (the
        env's step; views kept, MjData's arrays never move)."""
        try:
            qv, av = self._board_views
        except AttributeError:
            qv, av = self._board_views = (self.data.qpos[self._bq], self.data.act[6:8])
        return qv.tolist(), av.tolist()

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
        return -min(d.contact.dist.tolist()) if d.ncon else 0.0

    def _warnings(self) -> np.ndarray:
        return self._warn_view.copy()

    def control_lists(self) -> tuple[list[float], list[float], list[float] | None]:
        """What the controller reads before a step, as floats: the plug's pose, its impedance targets, and a
        moving board drive's set point (act 6-7; None for a static board)."""
        return self._qpos.tolist(), self._act.tolist(), (self.board_lists()[1] if self.moving else None)

    def state_lists(self) -> tuple[list[float], list[float], list[float] | None, list | None, list | None]:
        """After a step, as floats: the plug's pose and twist, a moving board's displacement (None for a
        static board), and every joint's qpos and qvel where :meth:`fault` checks them all (else None)."""
        board = self.board_lists()[0] if self.moving else None
        return self._qpos.tolist(), self._qvel.tolist(), board, None, None

    def fault(self, wrench, qpos: list[float] | None = None, qvel: list[float] | None = None,
              qpos_all: list[float] | None = None, qvel_all: list[float] | None = None) -> str:
        """Why this state is not a trustworthy simulation ("" if it is): non-finite values, a MuJoCo
        integration warning (MuJoCo resets the data then, hiding the NaN), a protective stop (``_stop``), a
        runaway speed, or contact penetration beyond ``penetration_limit``.

        ``qpos``/``qvel`` (``qpos_all``/``qvel_all``): the plug's pose and twist (every joint's) as lists
        when the caller has them already (the env's step, from :meth:`state_lists`)."""
        d = self.data
        q = self._qpos.tolist() if qpos is None else qpos
        v = self._qvel.tolist() if qvel is None else qvel
        w = wrench.tolist() if isinstance(wrench, np.ndarray) else wrench
        if not math.isfinite(sum(q) + sum(w) + sum(v)) or (
                self._check_all_finite
                and not math.isfinite(sum(self._qpos_all.tolist() if qpos_all is None else qpos_all)
                                      + sum(self._qvel_all.tolist() if qvel_all is None else qvel_all))):
            return "nan"
        if sum(self._warn_view.tolist()) != self._warn_total:
            counts = self._warnings()
            names = [n for n, new, old in zip(_FAULT_NAMES, counts, self._warn_seen, strict=True) if new > old]
            self._warn_seen[:] = counts
            self._warn_total = int(counts.sum())
            if names:
                return "mujoco_warning:" + ",".join(names)
        if self._stop:
            return self._stop
        vx, vy, vz, wz, wy, wx = v
        lin, ang = self.max_speed, 25 * self.max_speed
        if not (abs(vx) <= lin and abs(vy) <= lin and abs(vz) <= lin
                and abs(wz) <= ang and abs(wy) <= ang and abs(wx) <= ang):
            return "divergence"
        # min over a list: the few contacts' distances cost less as floats than as a numpy reduction.
        if d.ncon and -min(d.contact.dist.tolist()) > self.penetration_limit:
            return "penetration"
        return ""
