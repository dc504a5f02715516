"""A trained (or training) actor network as a sim Policy, and resolution of ``--policy`` specs."""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np
import torch

from shield_data.errors import ConfigError, PolicyError
from shield_data.schema import ActionSource
from shield_data.sim_collect.policies import Policy, is_scripted, make_scripted_policy
from shield_data.sim_collect.tasks import TaskSpec
from shield_data.training.data.features import FeatureStream, Featurizer, WrenchConditioning
from shield_data.training.data.residual import ResidualBase


class ActorPolicy:
    """Deterministic actor on the featurizer's row of ``info["state"]`` (+ ``info["image"]`` for image
    modalities); its encoder picks the modality's parts. A residual featurizer's actor acts on top of its base
    controller (``data.residual``): the action returned, and logged, is the one applied.

    ``modality`` is the observation spec the env must run with (so image modalities render the camera).
    """

    def __init__(self, actor: torch.nn.Module, featurizer: Featurizer | None = None, name: str = "agent",
                 noise: float = 0.0) -> None:
        self.actor, self.name, self.noise = actor, name, noise
        self.featurizer = featurizer
        self.modality = None if featurizer is None else featurizer.modality
        self._rng: np.random.Generator | None = None
        self._reset_pose: list[float] | None = None
        self._stream: FeatureStream | None = None

    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None:
        self._rng = rng
        self._reset_pose = info.get("reset_pose")  # a base-frame featurizer's: run_episode passes it
        self._stream = None if self.featurizer is None else self.featurizer.stream()  # a new episode's rows

    @torch.no_grad()
    def act(self, obs: np.ndarray, info: dict[str, Any]) -> tuple[np.ndarray, ActionSource]:
        state = np.asarray(info["state"], np.float32)
        if self.featurizer is not None:
            if self.featurizer.image and info.get("image") is None:
                raise PolicyError(self.name, f"modality {self.modality} needs the wrist camera (info['image'])")
            if self._stream is None:
                self._stream = self.featurizer.stream()
            state = self._stream.row(state, info.get("image"), reset_pose=self._reset_pose)
        a = self.actor(torch.from_numpy(state)).numpy()
        if self.noise > 0 and self._rng is not None:
            a = np.clip(a + self._rng.normal(0.0, self.noise, a.shape), -1.0, 1.0).astype(np.float32)
        if self.featurizer is not None and self.featurizer.residual is not None:  # the base's action + the network's
            a = self.featurizer.residual.applied(state[self.featurizer.base_action], a)
        return a, ActionSource.AGENT


def resolve_policy(spec: str, task: TaskSpec) -> tuple[Policy, str]:
    """``scripted`` | ``spiral`` (either with field overrides, ``spiral:pitch=0.0007``) | a training run
    directory -> (policy, policy id for logs)."""
    if is_scripted(spec):
        return make_scripted_policy(spec, task), spec
    path = pathlib.Path(spec)
    if not path.exists():
        raise PolicyError(spec, "is neither 'scripted', 'spiral' nor an existing run directory")
    from shield_data.training.agents.registry import load_actor, run_algo

    actor, cfg = load_actor(path)  # by the run's recorded algo: DDPG's actor or SAC's mean action
    algo = run_algo(path)
    if cfg.get("task") and cfg["task"] != task.name:
        raise PolicyError(spec, f"was trained on task {cfg['task']!r}, not {task.name!r}")
    torch.set_num_threads(1)
    modality = cfg.get("modality") or "pose-ft"
    vae = None
    if cfg.get("vae"):
        from shield_data.training.data.vae import load_vae

        vae = load_vae(path / cfg["vae"])
    try:
        featurizer = Featurizer(modality, vae, frame=cfg.get("obs_frame", "reset"), origin=cfg.get("obs_origin"),
                                wrench=WrenchConditioning.from_json(cfg.get("obs_wrench")),
                                residual=ResidualBase.from_json(cfg.get("obs_residual")))
    except ConfigError as exc:
        raise PolicyError(spec, f"run config does not match its files: {exc}") from exc
    return ActorPolicy(actor, featurizer, name=f"{algo}:{path.name}"), f"{algo}:{path.resolve()}"


def policy_modality(policy: Policy) -> str | None:
    """The modality a policy needs its env to run with (None: any; scripted policies read ``info``)."""
    return getattr(policy, "modality", None)
