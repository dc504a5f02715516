"""Sensor noise at the observation boundary: wrist F/T white noise, bias and drift, pose/velocity noise, latency."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from shield_data.errors import ConfigError

__all__ = ["NOISE_STREAM", "NoiseProcess", "NoiseStreams", "SensorNoise"]

NOISE_STREAM = 0x6E6F6973
"""Tag mixed with the episode seed for the noise generator, so noise never draws from the physics' stream."""


@dataclasses.dataclass(frozen=True)
class SensorNoise:
    """What the robot's sensors add to the true signals (levels and sources: ``docs/sensors.md``).

    Every level is a standard deviation in SI units; the defaults model an ATI Mini45 (SI-145-5) wrist
    F/T sensor and a KUKA iiwa's joint encoders. Noise is applied to what the policy sees and what is
    logged as measured, never to the physics. ``SensorNoise.none()`` is the exact-signal form.
    """

    force_std: float = 0.0625
    """white noise of each 20 Hz force sample, per axis (N): the Mini45's 1/16 N resolution taken as 1 sigma."""
    torque_std: float = 1.0 / 752.0
    """white noise of each 20 Hz torque sample, per axis (N*m): the Mini45's 1/752 N*m resolution as 1 sigma."""
    force_bias_std: float = 0.25
    """spread across episodes of the constant force offset left after taring, per axis (N)."""
    torque_bias_std: float = 0.005
    """spread across episodes of the constant torque offset left after taring, per axis (N*m)."""
    force_drift: float = 0.02
    """random-walk intensity of the force zero drift (N/sqrt(s)): its std grows as force_drift * sqrt(t)."""
    torque_drift: float = 0.0004
    """random-walk intensity of the torque zero drift (N*m/sqrt(s))."""
    pos_std: float = 4e-5
    """white noise of the measured TCP position, per axis (m): joint-encoder noise through the arm's levers."""
    rot_std: float = 6e-5
    """white noise of the measured TCP orientation, per rotation-vector component (rad; about 0.0034 deg)."""
    lin_vel_std: float = 2e-4
    """white noise of the measured TCP linear velocity, per axis (m/s; 1% of the 2 cm/s top speed)."""
    ang_vel_std: float = 2e-3
    """white noise of the measured TCP angular velocity, per axis (rad/s)."""
    action_latency: int = 0
    """control periods between the policy's action and its effect (0 or 1; off by default: a real cell's
    command latency is a few ms, well under the 50 ms period)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "action_latency":
                if v not in (0, 1) or isinstance(v, bool):
                    raise ConfigError("sensor_noise.action_latency", v, "must be 0 or 1 control periods")
            elif not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"sensor_noise.{f.name}", v, "must be a finite number >= 0")

    @classmethod
    def none(cls) -> SensorNoise:
        """No noise, no bias, no drift, no latency: the exact signals."""
        return cls(**{f.name: 0 for f in dataclasses.fields(cls)})

    @property
    def enabled(self) -> bool:
        """Whether any level (or the latency) is non-zero."""
        return any(getattr(self, f.name) != 0 for f in dataclasses.fields(self))

    def as_meta(self, enabled: bool = True) -> dict[str, Any]:
        """The settings as logged in the episode metadata (``enabled`` False: off for this episode)."""
        on = enabled and self.enabled
        return {"enabled": on, **{f.name: (getattr(self, f.name) if on else 0) for f in dataclasses.fields(self)}}

    def start(self, rng: np.random.Generator, control_hz: float) -> NoiseProcess:
        """This episode's noise process, drawing its bias now from ``rng``."""
        return NoiseProcess(self, rng, control_hz)


class NoiseStreams:
    """Per-episode noise generators derived from the episode seed, apart from the env's own generator.

    A seeded reset starts a fresh ``SeedSequence([seed, NOISE_STREAM])``; each reset takes its next child,
    so a seed always gives the same noise and the physics' random stream is untouched."""

    def __init__(self) -> None:
        self._seq: np.random.SeedSequence | None = None

    def generator(self, seed: int | None) -> np.random.Generator:
        if seed is not None:
            self._seq = np.random.SeedSequence([int(seed), NOISE_STREAM])
        elif self._seq is None:
            self._seq = np.random.SeedSequence()  # unseeded env: fresh entropy, as gymnasium does
        return np.random.default_rng(self._seq.spawn(1)[0])


class NoiseProcess:
    """One episode's noise: a constant F/T bias, a random-walk F/T drift, and white noise on every sample.

    ``measure`` maps the true 12-float relative pose/twist row and 6-float wrench to the measured ones;
    the first call (the reset observation) does not advance the drift, each later call advances it by one
    control period. Each call draws 24 normals, whatever the levels, so the stream is fixed by the seed."""

    def __init__(self, cfg: SensorNoise, rng: np.random.Generator, control_hz: float) -> None:
        self.cfg, self.rng = cfg, rng
        f, t = cfg.force_std, cfg.torque_std
        dt = 1.0 / control_hz
        fd, td = cfg.force_drift * math.sqrt(dt), cfg.torque_drift * math.sqrt(dt)
        p, r, v, w = cfg.pos_std, cfg.rot_std, cfg.lin_vel_std, cfg.ang_vel_std
        # draw order: pose/twist white (12), F/T white (6), drift increments (6)
        self._scale = np.array([p] * 3 + [r] * 3 + [v] * 3 + [w] * 3 + [f] * 3 + [t] * 3 + [fd] * 3 + [td] * 3)
        fb, tb = cfg.force_bias_std, cfg.torque_bias_std
        self.bias = rng.standard_normal(6) * np.array([fb] * 3 + [tb] * 3)
        self.drift = np.zeros(6)
        self._first = True
        self._pending = np.zeros(4, dtype=np.float32)
        self.last_pose_noise = np.zeros(6)

    def measure(self, row: list[float], wrench: list[float]) -> tuple[list[float], list[float]]:
        """(measured row of 12, measured wrench of 6) from the true ones."""
        z = self.rng.standard_normal(24) * self._scale
        if self._first:
            self._first = False
        else:
            self.drift += z[18:24]
        self.last_pose_noise = z[:6]
        meas_row = (np.asarray(row) + z[:12]).tolist()
        meas_w = (np.asarray(wrench) + z[12:18] + self.bias + self.drift).tolist()
        return meas_row, meas_w

    def delay(self, action: Any) -> Any:
        """The action to apply now under ``action_latency``: the previous one (zeros first) when 1."""
        if self.cfg.action_latency == 0:
            return action
        out, self._pending = self._pending, np.array(action, dtype=np.float32, copy=True)
        return out


def perturb_abs_pose(pose: np.ndarray, noise6: np.ndarray, c0: float, s0: float) -> np.ndarray:
    """The measured absolute TCP pose (x, y, z, qw, qx, qy, qz) that matches a relative-pose noise.

    ``noise6``: the position and rotation-vector noise in the reset frame, whose yaw is (c0, s0) = (cos, sin);
    both are turned into the base frame, the rotation applied on the left (small-angle: the same as adding
    it to the relative rotation vector)."""
    from shield_data.geometry import quat_mul1, rotvec_to_quat

    dx, dy, dz, rx, ry, rz = noise6.tolist()
    out = np.array(pose, dtype=float)
    out[:3] += (c0 * dx - s0 * dy, s0 * dx + c0 * dy, dz)
    out[3:] = quat_mul1(rotvec_to_quat((c0 * rx - s0 * ry, s0 * rx + c0 * ry, rz)), out[3:])
    return out
