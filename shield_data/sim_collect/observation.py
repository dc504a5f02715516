"""Observation specs: which state components and whether the wrist image a policy sees, by modality name.

The env's full state row is ``schema.STATE_NAMES`` (relative pose, reset-frame twist, wrench) followed by
the TCP-frame twist (:data:`TCP_VEL_NAMES`), which the ``vision-ft`` modality uses instead of any pose.
Non-image modalities observe a flat float32 Box of their ``observation.state`` components; image modalities
observe a Dict ``{"state": Box float32, "image": Box uint8 (H, W, 3)}``. :data:`MODALITIES` is the one
registry of the specs (the dataset card, the feature maps and training read it here).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from shield_data import schema
from shield_data.errors import ConfigError
from shield_data.geometry import rotate_inverse_rotvec

TCP_VEL_NAMES = ["tcp_vel_x", "tcp_vel_y", "tcp_vel_z", "tcp_vel_rx", "tcp_vel_ry", "tcp_vel_rz"]
"""TCP twist in the TCP (plug) frame, m/s and rad/s: what a robot without a calibrated base pose reports."""

EXT_STATE_NAMES = schema.STATE_NAMES + TCP_VEL_NAMES
"""The env's extended state row: ``observation.state`` then the TCP-frame twist."""

_PARTS = {**schema.STATE_SLICES, "velocity_tcp": slice(18, 24)}

IMAGE_KEY = "image"
STATE_KEY = "state"
CAMERA_NAME = "wrist"
"""The camera's name in logs and ``Episode.images`` (the MJCF camera is ``wrist_cam``)."""


@dataclasses.dataclass(frozen=True)
class ObservationSpec:
    """One modality: the extended-state parts a policy observes, and whether it sees the wrist image."""

    name: str
    parts: tuple[str, ...]
    image: bool = False

    def indices(self) -> list[int]:
        """Indices into the extended state row (for ``pose`` / ``pose-ft``, into ``observation.state``)."""
        idx: list[int] = []
        for p in self.parts:
            s = _PARTS[p]
            idx.extend(range(s.start, s.stop))
        return idx

    def state_names(self) -> list[str]:
        return [EXT_STATE_NAMES[i] for i in self.indices()]


MODALITIES: dict[str, ObservationSpec] = {
    "pose": ObservationSpec("pose", ("pose", "velocity")),
    "pose-ft": ObservationSpec("pose-ft", ("pose", "velocity", "wrench")),
    "pose-ft-vision": ObservationSpec("pose-ft-vision", ("pose", "velocity", "wrench"), image=True),
    "vision-ft": ObservationSpec("vision-ft", ("velocity_tcp", "wrench"), image=True),
}
"""Paper Fig. 3's input modalities: proprioception; + F/T; + F/T + wrist camera; and the moving-HDMI
modality, TCP-frame velocity + F/T + camera with no pose at all."""


def get_modality(name: str) -> ObservationSpec:
    """The spec of modality ``name``; a ``ConfigError`` naming the known ones otherwise."""
    try:
        return MODALITIES[name]
    except KeyError:
        raise ConfigError("modality", name, f"unknown modality; known: {', '.join(MODALITIES)}") from None


def tcp_frame_twist(pose_rel: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """TCP-frame twists (..., 6) from relative poses (..., 6: position, rotation vector) and reset-frame
    twists (..., 6): ``R_rel^T v`` for both halves, for converting logged states to the ``vision-ft`` row."""
    pose_rel, velocity = np.asarray(pose_rel, float), np.asarray(velocity, float)
    rv = pose_rel[..., 3:6]
    return np.concatenate(
        [rotate_inverse_rotvec(rv, velocity[..., :3]), rotate_inverse_rotvec(rv, velocity[..., 3:])], axis=-1
    )
