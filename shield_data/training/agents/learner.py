"""The learner protocol: what the system needs of a learner, whichever algorithm it is (``registry``).

``Learner`` is the interface ``system.Run`` and both loops drive: updates on a replay (the offline phase on
the demonstrations and the online phase alike), the acting network's weights out (published to actors,
validated, shipped) and in, the full state (``state_dict``, a checkpoint file) and the run files.
``LearnerBase`` is the part every learner shares. The learner knows nothing of demonstrations,
environments or curricula.
"""

from __future__ import annotations

import pathlib
from typing import Any, Protocol

import numpy as np
import torch
from torch import nn

from shield_data.training.agents.checkpoint import read_learner_state, save_learner_state
from shield_data.training.data.replay import Replay

Weights = dict[str, torch.Tensor]
"""An acting network's state dict: what goes to the actors as safetensors and what ships."""


class Learner(Protocol):
    """A learner: ``ddpg.DDPGLearner`` (DDPGfD) or ``sac.SACLearner`` (LeRobot's SAC; RLPD)."""

    actor: nn.Module
    """the acting network (observation row -> action in [-1, 1]) whose weights are published"""
    steps: int
    """updates made so far (offline and online)"""
    last_metrics: dict[str, float]
    """the losses and the Q estimate of the last update"""

    def run(self, replay: Replay, num_steps: int) -> dict[str, float]:
        """``num_steps`` updates on minibatches of ``replay`` (offline on the dataset, or online)."""
        ...

    def weights(self) -> Weights:
        """A copy of the acting network's weights."""
        ...

    def load_weights(self, weights: Weights) -> None:
        """Put ``weights`` into the acting network."""
        ...

    def state_dict(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        """Every tensor of the learner's state and the JSON rest: a restored learner continues bit-identically."""
        ...

    def load_state_dict(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None: ...

    def save_state(self, path: pathlib.Path) -> None:
        """The full state as one safetensors file, written whole or not at all."""
        ...

    def restore_state(self, path: pathlib.Path) -> None: ...

    def save(self, run_dir: pathlib.Path, extra: dict[str, Any] | None = None) -> None:
        """The run's files: ``actor.safetensors``, ``critic.safetensors`` and ``config.json`` (with ``extra``)."""
        ...


class LearnerBase:
    """What every learner shares: weights out and in, the deterministic action, the state file."""

    actor: nn.Module

    def state_dict(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        raise NotImplementedError

    def load_state_dict(self, tensors: dict[str, torch.Tensor], meta: dict[str, Any]) -> None:
        raise NotImplementedError

    def weights(self) -> Weights:
        return {k: v.detach().clone() for k, v in self.actor.state_dict().items()}

    def load_weights(self, weights: Weights) -> None:
        self.actor.load_state_dict(weights)

    @torch.no_grad()
    def act(self, state: np.ndarray) -> np.ndarray:
        """The acting network's (deterministic) action for one observation row."""
        return self.actor(torch.from_numpy(np.asarray(state, np.float32))).numpy()

    def save_state(self, path: pathlib.Path) -> None:
        """The full learner state as ``path`` (safetensors; the JSON rest in its metadata), written to a
        temp name and renamed, so a crash keeps the previous one."""
        save_learner_state(path, *self.state_dict())

    def restore_state(self, path: pathlib.Path) -> None:
        self.load_state_dict(*read_learner_state(path))
