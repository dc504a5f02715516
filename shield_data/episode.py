"""The one in-memory episode shape every stage passes on: metadata plus aligned per-step arrays."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from shield_data.schema import ActionSource


@dataclasses.dataclass
class Episode:
    """One episode of T control steps.

    State arrays have T+1 rows (``t_ns[k]`` is the time of state k; row T is the final state after the
    last action). Step arrays have T rows: ``action[k]`` is applied at ``t_ns[k]``; ``reward[k]``,
    ``terminated[k]`` and ``truncated[k]`` label the transition k -> k+1.

    Attributes:
        meta: JSON-able episode metadata (task, seed, epsilon, nominal/reset pose, policy, success, ...).
        t_ns: int64 (T+1,) integer nanoseconds (sim time for simulated episodes).
        pose_rel: float64 (T+1, 6) TCP pose relative to the reset pose: position m, rotation vector rad.
        pose_abs: float64 (T+1, 7) TCP pose in the base frame: position m, quaternion (w, x, y, z).
        velocity: float64 (T+1, 6) TCP twist in the reset frame (m/s, rad/s).
        wrench: float64 (T+1, 6) wrist force/torque (N, N*m), averaged over the control period.
        action: float32 (T, A) normalised action in [-1, 1].
        source: int8 (T,) ActionSource values.
        reward: float32 (T,) sparse reward labels.
        terminated: bool (T,); truncated: bool (T,).
        complete: False when the log ended without a footer (a crash) and was recovered in part.
        images: camera name -> uint8 (T+1, H, W, 3) RGB frames aligned with the states (may be lazy).
    """

    meta: dict[str, Any]
    t_ns: np.ndarray
    pose_rel: np.ndarray
    pose_abs: np.ndarray
    velocity: np.ndarray
    wrench: np.ndarray
    action: np.ndarray
    source: np.ndarray
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    complete: bool = True
    images: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return int(len(self.action))

    def state(self) -> np.ndarray:
        """float32 (T+1, 18) ``observation.state`` rows (see ``schema.STATE_NAMES``)."""
        return np.concatenate([self.pose_rel, self.velocity, self.wrench], axis=1).astype(np.float32)

    @property
    def success(self) -> bool:
        return bool(self.meta.get("success", bool(self.reward.size and self.reward[-1] > 0)))

    def source_counts(self) -> dict[str, int]:
        return {s.label: int(np.sum(self.source == s.value)) for s in ActionSource}

    def validate(self) -> None:
        """Check the array shapes agree; raises ValueError naming the first array that does not."""
        t = self.num_steps
        for name in ("t_ns", "pose_rel", "pose_abs", "velocity", "wrench"):
            if len(getattr(self, name)) != t + 1:
                raise ValueError(f"episode field {name} has {len(getattr(self, name))} rows, expected {t + 1}")
        for name in ("source", "reward", "terminated", "truncated"):
            if len(getattr(self, name)) != t:
                raise ValueError(f"episode field {name} has {len(getattr(self, name))} rows, expected {t}")
