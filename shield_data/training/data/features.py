"""The network input row of a modality, the same for dataset transitions and for the online actor.

* ``pose`` / ``pose-ft``: the 18-dim ``observation.state`` row (the networks' encoder picks the parts).
* image modalities (``pose-ft-vision``, ``vision-ft``): the extended state (``observation.state`` + the
  TCP-frame twist, :data:`observation.EXT_STATE_NAMES`) followed by the frozen beta-VAE features (latent
  means) of the wrist frame, paper Sec. IV-B. The VAE is never trained here: its features are computed
  once per frame and stored in the replay.

The pose part is in the frame of the episode's reset pose (the paper's relative coordinates, Sec. III-D).
``frame="base"`` is the relative-coordinates-off ablation: the pose and twist in one fixed frame of the
robot base (:func:`base_frame_states`), the same for every episode and every board location.

Rows are built from logged quantities only (the TCP-frame twist is derived from the relative pose and the
reset-frame twist with :func:`observation.tcp_frame_twist`), so a dataset row and the row the actor sees in
sim agree exactly.
"""

from __future__ import annotations

import numpy as np

from shield_data import geometry, schema
from shield_data.errors import ConfigError
from shield_data.sim_collect.observation import EXT_STATE_NAMES, get_modality, tcp_frame_twist
from shield_data.training.data.vae import BetaVAE

EXT_SCALE = schema.STATE_SCALE + schema.STATE_SCALE[6:12]
"""Fixed O(1) scales of the extended state: the TCP-frame twist uses the reset-frame twist's."""

FEATURE_SCALE = 1.0
"""beta-VAE latent means are close to unit variance by construction (KL to N(0, I))."""


FRAMES = ("reset", "base")
"""The frames the observed pose can be in: ``reset`` (relative coordinates, the default) | ``base``."""


def base_frame_states(states: np.ndarray, reset_pose: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """``observation.state`` rows (N, 18) with the pose and twist moved from the episode's reset frame into
    the fixed frame ``origin`` ``(x, y, z, yaw)`` of the robot base; the wrench stays in the sensor frame.

    ``reset_pose`` is the episode's ``(x, y, z, rx, ry, yaw)`` in the base frame (``episode_meta``): the
    reset frame is the base frame turned by the reset yaw about z and moved to the reset position."""
    out = np.array(states, np.float64)
    reset_pose, origin = np.asarray(reset_pose, np.float64), np.asarray(origin, np.float64)
    turn = geometry.rotz(reset_pose[5] - origin[3])  # the reset frame's axes in the origin frame
    out[:, 0:3] = (reset_pose[:3] - origin[:3]) @ geometry.rotz(origin[3]) + out[:, 0:3] @ turn.T
    q = geometry.quat_mul(np.array(geometry.yaw_quat(reset_pose[5] - origin[3])),
                          geometry.rotvecs_to_quats(out[:, 3:6]))
    out[:, 3:6] = geometry.quat_to_rotvec(q)
    out[:, 6:9] = out[:, 6:9] @ turn.T
    out[:, 9:12] = out[:, 9:12] @ turn.T
    return out.astype(np.float32)


class Featurizer:
    """Builds rows for one modality; ``indices`` and ``scale`` are what the networks' encoder selects.

    Args:
        modality: observation spec name (``observation.MODALITIES``).
        vae: the frozen encoder of image modalities; must be None for the others.
        frame: the frame of the observed pose (:data:`FRAMES`); ``base`` needs ``origin`` and each row's
            episode reset pose.
        origin: ``(x, y, z, yaw)`` of the fixed base-frame origin of ``frame="base"`` (the trained
            location's nominal pose, kept by the run so every location is seen in the same frame).
    """

    def __init__(self, modality: str, vae: BetaVAE | None = None, *, frame: str = "reset",
                 origin: tuple[float, float, float, float] | list[float] | None = None) -> None:
        if frame not in FRAMES:
            raise ConfigError("obs_frame", frame, f"unknown observation frame; known: {', '.join(FRAMES)}")
        if (frame == "base") != (origin is not None) or (origin is not None and len(origin) != 4):
            raise ConfigError("obs_origin", origin, f"frame {frame!r} takes {'an (x, y, z, yaw)' if frame == 'base' else 'no'} origin")
        self.frame = frame
        self.origin = None if origin is None else [float(v) for v in origin]
        spec = get_modality(modality)
        self.modality, self.image = modality, spec.image
        if spec.image and vae is None:
            raise ConfigError("vae", None, f"modality {modality} observes the wrist camera: pass a pretrained "
                                           "VAE directory (shield-data pretrain-vae)")
        if not spec.image and vae is not None:
            raise ConfigError("vae", "given", f"modality {modality} observes no image; drop the VAE")
        self.vae = vae
        if spec.image:
            assert vae is not None
            n_ext = len(EXT_STATE_NAMES)
            self.latent = vae.latent
            self.indices = spec.indices() + list(range(n_ext, n_ext + vae.latent))
            self.scale = [EXT_SCALE[i] for i in spec.indices()] + [FEATURE_SCALE] * vae.latent
            self.dim = n_ext + vae.latent
            self.names = EXT_STATE_NAMES + [f"vae_{i}" for i in range(vae.latent)]
        else:
            self.latent = 0
            self.indices = spec.indices()
            self.scale = [schema.STATE_SCALE[i] for i in self.indices]
            self.dim = len(schema.STATE_NAMES)
            self.names = list(schema.STATE_NAMES)

    def rows(self, states: np.ndarray, images: np.ndarray | None = None, *, reset_pose: np.ndarray | None = None,
             batch: int = 1024) -> np.ndarray:
        """float32 (N, dim) rows of (N, 18) ``observation.state`` rows of one episode and, for image
        modalities, their uint8 (N, H, W, 3) wrist frames; ``reset_pose``: the episode's (``frame="base"``)."""
        states = np.asarray(states, np.float32)
        if states.ndim != 2 or states.shape[1] != len(schema.STATE_NAMES):
            raise ValueError(f"states must be (N, {len(schema.STATE_NAMES)}), got {states.shape}")
        if self.frame == "base":
            if reset_pose is None:
                raise ValueError("observation frame 'base' needs the episode's reset pose (episode meta "
                                 "'reset_pose'), and this episode has none")
            states = base_frame_states(states, reset_pose, np.asarray(self.origin))
        if not self.image:
            return states
        if images is None or len(images) != len(states):
            raise ValueError(f"modality {self.modality} needs one wrist frame per state: "
                             f"{len(states)} states, {None if images is None else len(images)} frames")
        assert self.vae is not None
        out = np.empty((len(states), self.dim), np.float32)
        n18 = len(schema.STATE_NAMES)
        out[:, :n18] = states
        out[:, n18:n18 + 6] = tcp_frame_twist(states[:, 0:6], states[:, 6:12])
        for i in range(0, len(states), batch):
            out[i:i + batch, n18 + 6:] = self.vae.features(images[i:i + batch])
        return out

    def row(self, state: np.ndarray, image: np.ndarray | None = None, *,
            reset_pose: np.ndarray | None = None) -> np.ndarray:
        """One row, for acting."""
        return self.rows(np.asarray(state)[None], None if image is None else np.asarray(image)[None],
                         reset_pose=reset_pose)[0]
