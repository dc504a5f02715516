"""The network input row of a modality, the same for dataset transitions and for the online actor.

* ``pose`` / ``pose-ft``: the 18-dim ``observation.state`` row (the networks' encoder picks the parts).
* image modalities (``pose-ft-vision``, ``vision-ft``): the extended state (``observation.state`` + the
  TCP-frame twist, :data:`observation.EXT_STATE_NAMES`) followed by the frozen beta-VAE features (latent
  means) of the wrist frame, paper Sec. IV-B. The VAE is never trained here: its features are computed
  once per frame and stored in the replay.

The pose part is in the frame of the episode's reset pose (the paper's relative coordinates, Sec. III-D).
``frame="base"`` is the relative-coordinates-off ablation: the pose and twist in one fixed frame of the
robot base (:func:`base_frame_states`), the same for every episode and every board location.

The wrist wrench can be conditioned as an integrator conditions an F/T signal (:class:`WrenchConditioning`):
tared at reset, low-passed by an EMA, and a short history of it appended to the row. Each is causal, over one
episode's rows in order, so ``Featurizer.rows`` of a logged episode and a :class:`FeatureStream` stepped
through it online give the same rows.

An asymmetric critic (``--ddpg.asymmetric``) also sees the sim's privileged goal: the socket's nominal pose in
the episode's reset frame (:func:`goal_in_reset_frame`, :data:`GOAL_NAMES`), appended to each replay row
after everything the actor observes. It is read from the episode's meta (``nominal_pose``, ``reset_pose``),
which a sim log records exactly and a real robot does not know (it knows only the taught pose): a real
robot's dataset trains without it. Acting rows (:class:`FeatureStream`) never carry it.

A residual run (``--residual.base``, :mod:`shield_data.training.data.residual`) appends its base spiral's
action and progress to every row, recomputed from the raw states in order (before a privileged goal).

Rows are built from logged quantities only (the TCP-frame twist is derived from the relative pose and the
reset-frame twist with :func:`observation.tcp_frame_twist`), so a dataset row and the row the actor sees in
sim agree exactly.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from shield_data import geometry, schema
from shield_data.errors import ConfigError, DatasetError
from shield_data.sim_collect.observation import EXT_STATE_NAMES, get_modality, tcp_frame_twist
from shield_data.training.data.residual import ResidualBase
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


GOAL_NAMES = ["goal_x", "goal_y", "goal_z", "goal_yaw"]
"""The privileged goal columns of an asymmetric critic's rows: the socket's nominal TCP pose in the reset frame."""
GOAL_SCALE = schema.STATE_SCALE[0:3] + schema.STATE_SCALE[5:6]


def goal_in_reset_frame(meta: Mapping[str, Any], where: object = "episode meta") -> np.ndarray:
    """The socket's nominal TCP pose ``(x, y, z, yaw)`` in the episode's reset frame, float32 (4,): where the
    plug must go, as the sim placed it. ``meta`` is an episode's (``nominal_pose``, ``reset_pose``, both
    ``(x, y, z, rx, ry, yaw)`` in the base frame); a ``DatasetError`` naming ``where`` when it lacks them
    or the socket moves (a moving socket has no one goal per episode)."""
    if meta.get("socket_motion") is not None:
        raise DatasetError(where, f"the socket moves ({meta['socket_motion']!r}): the asymmetric critic's "
                                  "goal is one pose per episode; train without --ddpg.asymmetric")
    try:
        nominal = np.asarray(meta["nominal_pose"], np.float64)
        reset = np.asarray(meta["reset_pose"], np.float64)
    except KeyError as e:
        raise DatasetError(where, f"no meta.{e.args[0]}: the asymmetric critic needs the sim's socket pose, "
                                  "which a real robot's log does not have; train without --ddpg.asymmetric") from None
    if nominal.shape != (6,) or reset.shape != (6,) or not (np.all(np.isfinite(nominal)) and np.all(np.isfinite(reset))):
        raise DatasetError(where, f"meta.nominal_pose {meta['nominal_pose']!r} / meta.reset_pose "
                                  f"{meta['reset_pose']!r}: expected 6 finite numbers each")
    xyz = geometry.rotz(reset[5]).T @ (nominal[:3] - reset[:3])
    yaw = (nominal[5] - reset[5] + np.pi) % (2 * np.pi) - np.pi
    return np.array([*xyz, yaw], np.float32)


WRENCH = slice(12, 18)
"""The wrench's columns in ``observation.state`` (force N, torque Nm, sensor frame)."""


@dataclasses.dataclass(frozen=True)
class WrenchConditioning:
    """How the wrist wrench reaches the networks.

    Args:
        tare: subtract the episode's first wrench (at reset, before contact) from every later one: what an
            integrator's tare removes, the sensor's per-episode bias and the plug's weight.
        ema: weight of the past in an exponential moving average of the (tared) wrench, ``w_t = ema * w_{t-1}
            + (1 - ema) * x_t`` from ``w_0 = x_0``, a time constant of ``-1 / ln(ema)`` control steps (0.5:
            1.4 steps, 72 ms at 20 Hz); 0: off.
        history: conditioned wrench frames in the row: the current one in place and the ``history - 1``
            before it appended after the row (the episode's first frame repeated before its start).
    """

    tare: bool = False
    ema: float = 0.0
    history: int = 1

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema < 1.0:
            raise ConfigError("wrench.ema", self.ema, "must be in [0, 1) (0: off)")
        if not 1 <= self.history <= 8:
            raise ConfigError("wrench.history", self.history, "must be 1 (off) to 8 frames")

    @property
    def on(self) -> bool:
        return self.tare or self.ema > 0 or self.history > 1

    @property
    def extra(self) -> int:
        """Columns the history appends to a row."""
        return 6 * (self.history - 1)

    @classmethod
    def from_json(cls, d: dict[str, Any] | None) -> WrenchConditioning:
        """A recorded conditioning (``config.json["obs_wrench"]``); none recorded: off."""
        return cls(**(d or {}))


@dataclasses.dataclass
class WrenchCarry:
    """A conditioning's state after an episode's rows so far: the tare, the EMA, the last frames."""

    offset: np.ndarray
    ema: np.ndarray
    past: list[np.ndarray]


def condition_wrench(wrench: np.ndarray, cond: WrenchConditioning,
                     carry: WrenchCarry | None = None) -> tuple[np.ndarray, np.ndarray, WrenchCarry]:
    """Condition (N, 6) float32 wrench rows of one episode, in order, continuing from ``carry`` (None: the
    episode's first row is ``wrench[0]``). Returns the conditioned rows, their (N, extra) history columns
    (the newest frame before a row first) and the carry after them."""
    wrench = np.asarray(wrench, np.float32)
    out = np.empty_like(wrench)
    hist = np.empty((len(wrench), cond.extra), np.float32)
    a = np.float32(cond.ema)
    for i, x in enumerate(wrench):
        if carry is None:
            offset = x.copy() if cond.tare else np.zeros(6, np.float32)
            x = x - offset
            carry = WrenchCarry(offset, x, [x] * (cond.history - 1))
        else:
            x = x - carry.offset
            carry.ema = a * carry.ema + (np.float32(1) - a) * x if cond.ema > 0 else x
        out[i] = carry.ema
        if cond.extra:
            hist[i] = np.concatenate(carry.past[::-1])
            carry.past = [*carry.past[1:], carry.ema]
    assert carry is not None or len(wrench) == 0
    return out, hist, carry  # type: ignore[return-value]


class Featurizer:
    """Builds rows for one modality; ``indices`` and ``scale`` are what the networks' encoder selects.

    Args:
        modality: observation spec name (``observation.MODALITIES``).
        vae: the frozen encoder of image modalities; must be None for the others.
        frame: the frame of the observed pose (:data:`FRAMES`); ``base`` needs ``origin`` and each row's
            episode reset pose.
        origin: ``(x, y, z, yaw)`` of the fixed base-frame origin of ``frame="base"`` (the trained
            location's nominal pose, kept by the run so every location is seen in the same frame).
        wrench: the wrench's conditioning (off by default); a modality must observe the wrench to take one.
        privileged: append the privileged goal (:data:`GOAL_NAMES`) to every row ``rows`` builds, for an
            asymmetric critic: ``critic_indices`` / ``critic_scale`` select it, ``indices`` / ``scale`` (the
            actor's) never do, and ``stream`` rows (acting) do not carry it.
        residual: the base controller of a residual run (``data.residual``): its action and progress are
            appended to every row (before a privileged goal), computed from the raw states in order.
    """

    def __init__(self, modality: str, vae: BetaVAE | None = None, *, frame: str = "reset",
                 origin: tuple[float, float, float, float] | list[float] | None = None,
                 wrench: WrenchConditioning | None = None, privileged: bool = False,
                 residual: ResidualBase | None = None) -> None:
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
        self.wrench = wrench or WrenchConditioning()
        if self.wrench.on:
            if not set(range(12, 18)) <= set(spec.indices()):
                raise ConfigError("wrench", dataclasses.asdict(self.wrench),
                                  f"modality {modality} observes no wrench to condition")
            self.indices = self.indices + list(range(self.dim, self.dim + self.wrench.extra))
            self.scale = self.scale + schema.STATE_SCALE[WRENCH] * (self.wrench.history - 1)
            self.names = self.names + [f"{n}_prev{k}" for k in range(1, self.wrench.history)
                                       for n in schema.STATE_NAMES[WRENCH]]
            self.dim += self.wrench.extra
        self._core_dim = self.dim  # the columns ``_rows`` builds
        self.residual = residual
        if residual is not None:
            self.indices = self.indices + list(range(self.dim, self.dim + residual.width))
            self.scale = self.scale + residual.scale_vector
            self.names = self.names + residual.names
            self.dim += residual.width
        self.privileged = privileged
        self.critic_indices, self.critic_scale = list(self.indices), list(self.scale)
        if privileged:
            self.critic_indices += list(range(self.dim, self.dim + len(GOAL_NAMES)))
            self.critic_scale += GOAL_SCALE
            self.dim += len(GOAL_NAMES)

    @property
    def acting_dim(self) -> int:
        """Columns of an acting row (``stream``): the replay row less the privileged goal."""
        return self.dim - (len(GOAL_NAMES) if self.privileged else 0)

    @property
    def base_action(self) -> slice:
        """A residual run's columns of the base controller's action in a row."""
        return slice(self._core_dim, self._core_dim + len(schema.ACTION_NAMES_XYZRZ))

    def stream(self) -> FeatureStream:
        """The rows of one episode, one state at a time (acting): the conditioning's causal state carried."""
        return FeatureStream(self)

    def rows(self, states: np.ndarray, images: np.ndarray | None = None, *, reset_pose: np.ndarray | None = None,
             goal: np.ndarray | None = None, batch: int = 1024) -> np.ndarray:
        """float32 (N, dim) rows of the (N, 18) ``observation.state`` rows of one whole episode (from its
        first) and, for image modalities, their uint8 (N, H, W, 3) wrist frames; ``reset_pose``: the
        episode's (``frame="base"``); ``goal``: its privileged goal (:func:`goal_in_reset_frame`), which a
        ``privileged`` featurizer needs."""
        rows = self._rows(states, images, reset_pose=reset_pose, batch=batch)[0]
        if self.residual is not None:
            rows = np.concatenate([rows, self.residual.columns(states)], axis=1)
        if not self.privileged:
            return rows
        if goal is None or np.shape(goal) != (len(GOAL_NAMES),):
            raise ValueError(f"an asymmetric critic's rows need the episode's goal ({len(GOAL_NAMES)} values), "
                             f"got {None if goal is None else np.shape(goal)}")
        return np.concatenate([rows, np.broadcast_to(np.asarray(goal, np.float32), (len(rows), len(GOAL_NAMES)))],
                              axis=1)

    def _rows(self, states: np.ndarray, images: np.ndarray | None = None, *, reset_pose: np.ndarray | None = None,
              batch: int = 1024, carry: WrenchCarry | None = None) -> tuple[np.ndarray, WrenchCarry | None]:
        """``rows`` continuing an episode from a conditioning's ``carry``; returns the carry after them too."""
        states = np.asarray(states, np.float32)
        if states.ndim != 2 or states.shape[1] != len(schema.STATE_NAMES):
            raise ValueError(f"states must be (N, {len(schema.STATE_NAMES)}), got {states.shape}")
        if self.frame == "base":
            if reset_pose is None:
                raise ValueError("observation frame 'base' needs the episode's reset pose (episode meta "
                                 "'reset_pose'), and this episode has none")
            states = base_frame_states(states, reset_pose, np.asarray(self.origin))
        hist = None
        if self.wrench.on:
            states = states.copy()
            states[:, WRENCH], hist, carry = condition_wrench(states[:, WRENCH], self.wrench, carry)
        if not self.image:
            return (states if hist is None else np.concatenate([states, hist], axis=1)), carry
        if images is None or len(images) != len(states):
            raise ValueError(f"modality {self.modality} needs one wrist frame per state: "
                             f"{len(states)} states, {None if images is None else len(images)} frames")
        assert self.vae is not None
        out = np.empty((len(states), self._core_dim), np.float32)
        n18, end = len(schema.STATE_NAMES), self._core_dim - self.wrench.extra
        out[:, :n18] = states
        out[:, n18:n18 + 6] = tcp_frame_twist(states[:, 0:6], states[:, 6:12])
        for i in range(0, len(states), batch):
            out[i:i + batch, n18 + 6:end] = self.vae.features(images[i:i + batch])
        if hist is not None:
            out[:, end:] = hist
        return out, carry


class FeatureStream:
    """One episode's rows as its states arrive (an actor's): the first ``row`` is the episode's first state.
    Acting rows never carry a privileged goal (``Featurizer.acting_dim`` columns)."""

    def __init__(self, featurizer: Featurizer) -> None:
        self.featurizer = featurizer
        self._carry: WrenchCarry | None = None
        self._base = None if featurizer.residual is None else featurizer.residual.run()

    def row(self, state: np.ndarray, image: np.ndarray | None = None, *,
            reset_pose: np.ndarray | None = None) -> np.ndarray:
        rows, self._carry = self.featurizer._rows(np.asarray(state)[None],
                                                  None if image is None else np.asarray(image)[None],
                                                  reset_pose=reset_pose, carry=self._carry)
        if self._base is None:
            return rows[0]
        return np.concatenate([rows[0], self._base.step(state)])
