"""SAC learner on LeRobot's own SAC (``lerobot.rl.algorithms.sac``, its HIL-SERL stack) and ``gaussian_actor``.

LeRobot's ``SACAlgorithm`` owns the losses, the critic ensemble, its Polyak targets and the temperature; this
part feeds it our replay's minibatches behind the learner protocol (``learner.Learner``: ``run``, the
weights, the state, ``save``), so ``system.Run`` and both loops drive it as they drive DDPG. RLPD (Ball et al. 2023) is this learner with ``RLPDConfig`` (LayerNorm
critics, a 10-critic ensemble subsampled to 2) over ``replay.SymmetricReplay``. Usage::

    learner = SACLearner(SACConfig(), action_dim, indices, scale, seed=0)
    learner.run(replay, num_steps=1000)
    learner.save(run_dir)

How our batches reach it: LeRobot's critic target is ``reward + (1 - done) * discount * (min Q' - alpha log
pi')``. With ``discount = 1`` and ``done = 1 - ndiscount`` (our replay's per-row ``gamma^m``, 0 past a terminal
state), ``reward = nreturn`` and ``next_state = s_{t+m}``, that is exactly the (n-step) soft TD target of our
replay; ``n_step = 1`` is textbook SAC. Observations go in as ``{"observation.state": ObsEncoder(row)}``: our
encoder's fixed scales stand in for LeRobot's normaliser processor, and actions already lie in [-1, 1], the
range of the tanh-squashed Gaussian. The acting policy (actor processes, validation, ``eval``) is the mean
action ``tanh(mu(s))`` (``GaussianMeanActor``), like SHIELD's noise-free DDPG actor.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from shield_data.errors import ConfigError
from shield_data.training.agents import checkpoint
from shield_data.training.agents.learner import LearnerBase
from shield_data.training.agents.networks import ObsEncoder
from shield_data.training.data.replay import Replay

OBS_KEY = "observation.state"
"""LeRobot's ``OBS_STATE``: the one input feature of the gaussian actor (our featurizer's encoded row)."""


@dataclasses.dataclass
class SACConfig:
    """SAC hyper-parameters (LeRobot's ``SACAlgorithmConfig`` defaults where it has the field).

    Attributes:
        hidden: hidden layer sizes of the actor MLP and of each critic head.
        latent_dim: width of LeRobot's state encoder (Linear + LayerNorm + tanh), shared by actor and critics
            and trained by the critic loss only.
        gamma: discount per control step (applied in the replay's targets).
        n_step: horizon of the TD target (1: textbook SAC; the entropy bonus is taken at the bootstrap state).
        actor_lr: Adam learning rate of the actor.
        critic_lr: Adam learning rate of the critics (and the shared encoder).
        temperature_lr: Adam learning rate of log alpha.
        temperature_init: initial temperature alpha.
        target_entropy: entropy target of the temperature; None: LeRobot's -action_dim / 2.
        tau: Polyak averaging rate of the target critics.
        batch_size: minibatch size.
        num_critics: critics in the ensemble.
        num_subsample_critics: critics drawn for each target's min (None: all; RLPD: 2 of 10).
        utd_ratio: minibatches per learner step: ``utd_ratio - 1`` critic-only updates, then one update of
            critics, actor and temperature (RLPD's high update-to-data ratio; 1: off).
        grad_clip: gradient-norm clip of every update.
        critic_layer_norm: LayerNorm in the critic heads' hidden layers. LeRobot's MLP always has it (its
            SAC is HIL-SERL's, itself RLPD-derived); False swaps those LayerNorms for identities, for plain
            SAC critics.
        use_backup_entropy: subtract alpha log pi' in the TD target (soft backup).
        demo_fraction: share of each minibatch drawn from the demonstration rows (``replay.SymmetricReplay``);
            None: uniform over the replay, as DDPGfD samples.
    """

    NAME: ClassVar[str] = "sac"

    hidden: tuple[int, ...] = (256, 256)
    latent_dim: int = 256
    gamma: float = 0.99
    n_step: int = 1
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 3e-4
    temperature_init: float = 1.0
    target_entropy: float | None = None
    tau: float = 0.005
    batch_size: int = 256
    num_critics: int = 2
    num_subsample_critics: int | None = None
    utd_ratio: int = 1
    grad_clip: float = 40.0
    critic_layer_norm: bool = True
    use_backup_entropy: bool = True
    demo_fraction: float | None = None

    def __post_init__(self) -> None:
        n = self.NAME
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError(f"{n}.hidden", self.hidden, "needs at least one layer, each of >= 1 units")
        for f in ("gamma", "tau"):
            if not 0 < getattr(self, f) <= 1:
                raise ConfigError(f"{n}.{f}", getattr(self, f), "must be in (0, 1]")
        for f in ("latent_dim", "n_step", "batch_size", "num_critics", "utd_ratio"):
            if getattr(self, f) < 1:
                raise ConfigError(f"{n}.{f}", getattr(self, f), "must be >= 1")
        for f in ("actor_lr", "critic_lr", "temperature_lr", "temperature_init", "grad_clip"):
            if not getattr(self, f) > 0:
                raise ConfigError(f"{n}.{f}", getattr(self, f), "must be > 0")
        k = self.num_subsample_critics
        if k is not None and not 1 <= k <= self.num_critics:
            raise ConfigError(f"{n}.num_subsample_critics", k, f"must be in [1, num_critics={self.num_critics}]")
        if self.demo_fraction is not None and not 0 < self.demo_fraction < 1:
            raise ConfigError(f"{n}.demo_fraction", self.demo_fraction, "must be in (0, 1) (or None: uniform)")


@dataclasses.dataclass
class RLPDConfig(SACConfig):
    """RLPD (Ball et al. 2023): SAC with symmetric sampling (half demonstrations, half online data),
    LayerNorm critics and a 10-critic ensemble whose target takes the min of 2 random ones. The paper's
    update-to-data ratio of 20 is off by default (``utd_ratio`` 1: the same update budget as the other
    rows); ``--rlpd.utd-ratio 20`` turns it on."""

    NAME: ClassVar[str] = "rlpd"

    num_critics: int = 10
    num_subsample_critics: int | None = 2
    critic_layer_norm: bool = True
    demo_fraction: float | None = 0.5


# ----------------------------------------------------------------------------------------------- networks
def gaussian_policy(obs_dim: int, action_dim: int, hidden: Sequence[int], latent_dim: int) -> Any:
    """LeRobot's ``GaussianActorPolicy`` on one state feature of ``obs_dim`` (our encoded row), CPU."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.gaussian_actor.configuration_gaussian_actor import (
        ActorNetworkConfig,
        GaussianActorConfig,
    )
    from lerobot.policies.gaussian_actor.modeling_gaussian_actor import GaussianActorPolicy

    cfg = GaussianActorConfig(input_features={OBS_KEY: PolicyFeature(FeatureType.STATE, (obs_dim,))},
                              output_features={"action": PolicyFeature(FeatureType.ACTION, (action_dim,))},
                              device="cpu", latent_dim=latent_dim,
                              actor_network_kwargs=ActorNetworkConfig(hidden_dims=list(hidden)))
    return GaussianActorPolicy(cfg)


class GaussianMeanActor(nn.Module):
    """The deterministic action of LeRobot's gaussian actor, ``tanh(mean)``, on a featurizer row: what the
    actor processes, validation and ``eval`` run (published as this module's state dict)."""

    def __init__(self, encoder: ObsEncoder, policy: nn.Module) -> None:
        super().__init__()
        self.encoder = encoder
        self.policy = policy  # lerobot's gaussian_actor ``Policy`` (its encoder, MLP, mean and std heads)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        z = self.policy.encoder({OBS_KEY: self.encoder(state)})
        return torch.tanh(self.policy.mean_layer(self.policy.network(z)))


def mean_actor(indices: list[int], scale: list[float], action_dim: int, hidden: Sequence[int],
               latent_dim: int) -> GaussianMeanActor:
    """A fresh ``GaussianMeanActor`` of this shape (an actor process loads the published weights into it)."""
    return GaussianMeanActor(ObsEncoder(indices, scale),
                             gaussian_policy(len(indices), action_dim, hidden, latent_dim).actor)


# ------------------------------------------------------------------------------------------------ learner
class SACLearner(LearnerBase):
    """LeRobot's ``SACAlgorithm`` behind the learner protocol; see the module doc.

    ``step(batch)`` is one ``SACAlgorithm.update`` (``utd_ratio`` minibatches); ``state_dict`` carries the
    policy, critics, targets, log alpha, the three optimisers, the step count and both generators, so a
    restored learner continues bit-identically."""

    OPTIMIZERS = ("actor", "critic", "temperature")

    def __init__(self, config: SACConfig, action_dim: int, indices: list[int], scale: list[float],
                 *, seed: int = 0) -> None:
        from lerobot.policies.gaussian_actor.configuration_gaussian_actor import CriticNetworkConfig
        from lerobot.rl.algorithms.sac import SACAlgorithm, SACAlgorithmConfig

        self.cfg = config
        torch.manual_seed(seed)
        self.policy = gaussian_policy(len(indices), action_dim, config.hidden, config.latent_dim)
        algo_cfg = SACAlgorithmConfig(
            policy_config=self.policy.config, actor_lr=config.actor_lr, critic_lr=config.critic_lr,
            temperature_lr=config.temperature_lr, discount=1.0,  # gamma^m is in each row's ``done`` (module doc)
            use_backup_entropy=config.use_backup_entropy, critic_target_update_weight=config.tau,
            num_critics=config.num_critics, num_subsample_critics=config.num_subsample_critics,
            critic_network_kwargs=CriticNetworkConfig(hidden_dims=list(config.hidden)),
            temperature_init=config.temperature_init, target_entropy=config.target_entropy,
            utd_ratio=config.utd_ratio, grad_clip_norm=config.grad_clip)
        self.algo = SACAlgorithm(self.policy, algo_cfg)
        if not config.critic_layer_norm:
            for net in (self.algo.critic_ensemble, self.algo.critic_target):
                _drop_layer_norms(net.critics)
        self.optimizers = self.algo.make_optimizers_and_scheduler()
        self.actor = GaussianMeanActor(ObsEncoder(indices, scale), self.policy.actor)
        self.rng = np.random.default_rng([seed, 7])
        self.steps = 0
        self.last_metrics: dict[str, float] = {}

    def _lerobot_batch(self, batch: dict[str, torch.Tensor]) -> dict[str, Any]:
        enc = self.actor.encoder
        return {"state": {OBS_KEY: enc(batch["obs"])}, "action": batch["action"], "reward": batch["nreturn"],
                "next_state": {OBS_KEY: enc(batch["nobs"])}, "done": 1.0 - batch["ndiscount"]}

    def step(self, batch: dict[str, torch.Tensor] | Sequence[dict[str, torch.Tensor]]) -> dict[str, float]:
        """One ``SACAlgorithm.update`` on ``utd_ratio`` minibatches (``UniformReplay.sample``'s fields; one
        dict where ``utd_ratio`` is 1)."""
        batches = [batch] if isinstance(batch, dict) else list(batch)
        if len(batches) != self.cfg.utd_ratio:
            raise ValueError(f"SACLearner.step got {len(batches)} minibatches; utd_ratio is {self.cfg.utd_ratio}")
        stats = self.algo.update(iter([self._lerobot_batch(b) for b in batches]))
        self.steps += 1
        with torch.no_grad():  # the critics' mean estimate on the last batch (report.py plots q_mean)
            last = batches[-1]
            q = self.algo.critic_ensemble({OBS_KEY: self.actor.encoder(last["obs"])}, last["action"])
        m = stats.to_log_dict()
        self.last_metrics = {"critic_loss": m.pop("loss_critic"), "actor_loss": m.pop("loss_actor"),
                             "q_mean": float(q.mean()), **m}
        return self.last_metrics

    def run(self, replay: Replay, num_steps: int) -> dict[str, float]:
        """``num_steps`` updates on minibatches drawn from ``replay`` with the learner's own generator."""
        for _ in range(num_steps):
            self.step([replay.sample(self.rng, self.cfg.batch_size) for _ in range(self.cfg.utd_ratio)])
        return self.last_metrics

    # ------------------------------------------------------------------------------------------ state
    def state_dict(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Every tensor of the learner's state (flat names) and the JSON rest (step count, generator,
        optimiser hyper-parameters)."""
        tensors = {f"policy/{k}": v for k, v in self.policy.state_dict().items()}
        tensors.update({f"algo/{k}": v for k, v in self.algo.state_dict().items()})
        meta: dict = {"steps": self.steps, "rng": self.rng.bit_generator.state}
        for name in self.OPTIMIZERS:
            opt_tensors, meta[f"opt_{name}"] = checkpoint.optimizer_tensors(self.optimizers[name], f"opt_{name}")
            tensors.update(opt_tensors)
        tensors["torch_rng"] = torch.get_rng_state()
        # copies: the shared encoder appears under several names, and safetensors refuses shared storage
        return {k: v.detach().clone().contiguous() for k, v in tensors.items()}, meta

    def load_state_dict(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        self.policy.load_state_dict(checkpoint.prefixed(tensors, "policy/"))
        self.algo.load_state_dict(checkpoint.prefixed(tensors, "algo/"))
        for name in self.OPTIMIZERS:
            checkpoint.load_optimizer(self.optimizers[name], tensors, f"opt_{name}", meta[f"opt_{name}"])
        torch.set_rng_state(tensors["torch_rng"])
        self.steps = int(meta["steps"])
        self.algo.optimization_step = self.steps
        self.rng.bit_generator.state = meta["rng"]

    # ------------------------------------------------------------------------------------ checkpoints
    def save(self, run_dir: pathlib.Path, extra: dict | None = None) -> None:
        """The acting network (``actor.safetensors``: ``GaussianMeanActor``'s state dict), the critics and
        the JSON config (``algo`` and this config under its name); temp names renamed, so a crash keeps the
        last."""
        critic = {k: v for k, v in self.algo.state_dict().items() if k.startswith("critic_ensemble.")}
        cfg = {**(extra or {}), "algo": self.cfg.NAME, self.cfg.NAME: dataclasses.asdict(self.cfg),
               "learner_steps": self.steps}
        checkpoint.save_run(run_dir, {"actor": self.actor.state_dict(), "critic": critic}, self.steps, cfg)


def load_actor(run_dir: pathlib.Path) -> tuple[GaussianMeanActor, dict]:
    """The trained mean actor and the run config of a SAC or RLPD run directory (safetensors + JSON)."""

    def build(cfg: dict) -> GaussianMeanActor:
        algo = cfg["algo"]
        sac = {"sac": SACConfig, "rlpd": RLPDConfig}[algo](**cfg[algo])
        return mean_actor(cfg["obs_indices"], cfg["obs_scale"], len(cfg["action_names"]), sac.hidden, sac.latent_dim)

    return checkpoint.load_run_actor(run_dir, build)


def _drop_layer_norms(module: nn.Module) -> None:
    """Replace every ``nn.LayerNorm`` below ``module`` by an identity (plain SAC critics)."""
    for name, child in module.named_children():
        if isinstance(child, nn.LayerNorm):
            setattr(module, name, nn.Identity())
        else:
            _drop_layer_norms(child)
