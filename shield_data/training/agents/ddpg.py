"""DDPG learner with 1-step + n-step TD targets, Polyak-averaged target networks and L2 regularisation.

The learner knows nothing of demonstrations, environments or curricula: DDPGfD is this learner plus a
replay that holds demonstrations as the agent's own data (see ``training.system``). Usage::

    learner = DDPGLearner(config, action_dim, indices, scale, seed=0)
    learner.run(replay, num_steps=1000)
    learner.save(run_dir)
"""

from __future__ import annotations

import copy
import dataclasses
import pathlib

import numpy as np
import torch
from torch import nn

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource
from shield_data.training.agents import checkpoint
from shield_data.training.agents.learner import LearnerBase
from shield_data.training.agents.networks import Actor, Critic, ObsEncoder
from shield_data.training.data.replay import Replay

BACKENDS = ("torch", "jax")
"""What can run the DDPG update (``DDPGConfig.backend``)."""


@dataclasses.dataclass
class DDPGConfig:
    """DDPG hyper-parameters.

    Attributes:
        hidden: hidden layer sizes of actor and critic.
        gamma: discount per control step.
        n_step: horizon of the n-step TD target.
        n_step_weight: weight of the n-step TD loss beside the 1-step loss.
        actor_lr: Adam learning rate of the actor.
        critic_lr: Adam learning rate of the critic.
        weight_decay: L2 regularisation (Adam weight decay) of both networks.
        tau: Polyak averaging rate of the target networks.
        batch_size: minibatch size.
        exploration_noise: std of Gaussian action noise while acting; SHIELD uses none (the paper found it
            worse).
        critic_layer_norm: LayerNorm in the critic's hidden layers (as in RLPD).
        target_bounds: clamp the TD targets to this range; the sparse binary reward bounds every true Q to
            [0, 1], and an unbounded bootstrap let the critic diverge at +-3 mm (Q ~ 113). None: unbounded.
        grad_clip: clip the critic's and the actor's gradient norm to this (None: off).
        bc_weight: weight of a behaviour-cloning loss on demonstration samples, Q-filtered (Nair et al.
            2018: only where the critic rates the demo action above the actor's); 0: off, as in SHIELD.
        bc_filter: apply that Q filter. Off, every demonstration sample is cloned (as TD3+BC does): on the
            realistic cell the critic over-rates the actions the demos never took, the filter then rejects
            the demos, and the offline actor drives the plug sideways at full speed (issue 20).
        bc_half_life: learner updates over which the BC weight halves (from ``bc_weight`` at the first
            update); None: constant. The demos anchor the actor while the critic is poor, then let the critic
            take over.
        bc_floor: what the halving BC weight decays to instead of 0 (its excess over the floor halves every
            half-life): the demos keep anchoring the actor after the critic has taken over. No effect without
            a half-life; a floor above ``bc_weight`` is ``bc_weight`` (so ``--ddpg.bc-weight 0`` still turns BC
            off).
        bc_corrections: clone the corrector's steps too, beside the demonstrations' (HIL-SERL puts a
            person's corrections into the demonstration share).
        demo_fraction: share of each minibatch drawn from the demonstration rows (and the corrections',
            with ``bc_corrections``: HIL-SERL's demonstration buffer), the rest from the agent's
            (``replay.SymmetricReplay``, as RLPD samples); None: uniform over the replay, as DDPGfD samples, so
            the demonstrations' share of a batch shrinks as the online episodes grow.
        backend: what runs the update: ``jax`` (the update compiled whole by XLA, ``ddpg_jax.JaxDDPGLearner``:
            2-2.5x the updates per CPU second; the same weights and run files) or ``torch`` (eager PyTorch).
        critics: heads of the critic ensemble. Above 1 each head learns its own TD loss, the target takes the
            targets' minimum (clipped double-Q: TD3, RLPD and SERL's remedy for over-estimation) and the
            actor ascends their mean.
        asymmetric: the critic also sees the sim's privileged goal, the socket's pose in the reset frame
            (``features.GOAL_NAMES``, from each episode's meta); the actor sees only what a robot would. It needs
            sim episodes (online, and the demos' dataset from sim): a real robot's dataset trains without it.
    """

    hidden: tuple[int, ...] = (256, 256)
    gamma: float = 0.99
    n_step: int = 10
    n_step_weight: float = 1.0
    actor_lr: float = 1e-4
    critic_lr: float = 1e-3
    weight_decay: float = 1e-4
    tau: float = 0.005
    batch_size: int = 256
    exploration_noise: float = 0.0
    critic_layer_norm: bool = True
    target_bounds: tuple[float, float] | None = (0.0, 1.0)
    grad_clip: float | None = None
    bc_weight: float = 0.0
    bc_filter: bool = True
    bc_half_life: int | None = None
    bc_floor: float = 0.0
    bc_corrections: bool = False
    demo_fraction: float | None = None
    critics: int = 1
    backend: str = "jax"
    asymmetric: bool = False

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError("ddpg.hidden", self.hidden, "needs at least one layer, each of >= 1 units")
        for f in ("gamma", "tau"):
            if not 0 < getattr(self, f) <= 1:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be in (0, 1]")
        for f in ("n_step", "batch_size", "critics"):
            if getattr(self, f) < 1:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be >= 1")
        for f in ("actor_lr", "critic_lr"):
            if not getattr(self, f) > 0:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be > 0")
        for f in ("n_step_weight", "weight_decay", "exploration_noise", "bc_weight", "bc_floor"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be >= 0")
        if self.target_bounds is not None:
            lo, hi = (float(b) for b in self.target_bounds)
            if not lo < hi:
                raise ConfigError("ddpg.target_bounds", self.target_bounds, "needs low < high")
            self.target_bounds = (lo, hi)
        if self.backend not in BACKENDS:
            raise ConfigError("ddpg.backend", self.backend, f"unknown; known: {', '.join(BACKENDS)}")
        if self.bc_half_life is not None and self.bc_half_life < 1:
            raise ConfigError("ddpg.bc_half_life", self.bc_half_life, "must be >= 1 update (or None: constant)")
        if self.demo_fraction is not None and not 0 < self.demo_fraction < 1:
            raise ConfigError("ddpg.demo_fraction", self.demo_fraction, "must be in (0, 1) (or None: uniform)")
        if self.grad_clip is not None and not self.grad_clip > 0:
            raise ConfigError("ddpg.grad_clip", self.grad_clip, "must be > 0 (or None: off)")

    def bc_weight_at(self, steps: int) -> float:
        """The BC term's weight after ``steps`` learner updates: ``bc_weight``, its excess over ``bc_floor``
        (at most ``bc_weight``) halving every ``bc_half_life`` updates where a half-life is set."""
        if self.bc_half_life is None:
            return self.bc_weight
        floor = min(self.bc_floor, self.bc_weight)
        return floor + (self.bc_weight - floor) * 0.5 ** (steps / self.bc_half_life)


class DDPGLearner(LearnerBase):
    """Owns actor, critic, their targets, optimisers and the minibatch generator.

    ``step(batch)`` does one gradient update; ``run(replay, n)`` samples and steps n times; ``state_dict`` /
    ``load_state_dict`` and ``save_state`` / ``restore_state`` carry its full state (networks, targets,
    optimisers, step count, generators), so a restored learner continues bit-identically."""

    def __init__(self, config: DDPGConfig, action_dim: int, indices: list[int], scale: list[float],
                 *, seed: int = 0, critic_indices: list[int] | None = None,
                 critic_scale: list[float] | None = None) -> None:
        """``indices`` / ``scale``: the replay row's columns the actor sees; ``critic_indices`` /
        ``critic_scale``: the critic's (an asymmetric critic's add the privileged goal; None: the actor's)."""
        self.cfg = config
        torch.manual_seed(seed)
        self.actor = Actor(ObsEncoder(indices, scale), action_dim, config.hidden)
        self.critic = Critic(ObsEncoder(indices if critic_indices is None else critic_indices,
                                        scale if critic_scale is None else critic_scale), action_dim, config.hidden,
                             layer_norm=config.critic_layer_norm, ensemble=config.critics)
        self.actor_t = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_t = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr,
                                          weight_decay=config.weight_decay, fused=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr,
                                           weight_decay=config.weight_decay, fused=True)
        self._online = [p for net in (self.actor, self.critic) for p in net.parameters()]
        self._target = [p for net in (self.actor_t, self.critic_t) for p in net.parameters()]
        self.rng = np.random.default_rng([seed, 7])
        self.steps = 0
        self.last_metrics: dict[str, float] = {}

    def step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One update of critic, actor and targets on ``batch`` (``UniformReplay.sample``'s fields; a
        ``weight`` field, from a prioritised replay, weights the TD losses)."""
        cfg = self.cfg
        with torch.no_grad():  # one target pass over s' and s_{t+n} together
            both = torch.cat([batch["next_obs"], batch["nobs"]])
            a_next = self.actor_t(both)
            q_next = self.critic_t(both, a_next) if cfg.critics == 1 else self.critic_t.all(both, a_next).amin(0)
            b = batch["obs"].shape[0]
            y1 = batch["reward"] + batch["discount1"] * q_next[:b]
            yn = batch["nreturn"] + batch["ndiscount"] * q_next[b:]
            if cfg.target_bounds is not None:
                y1, yn = (y.clamp_(*cfg.target_bounds) for y in (y1, yn))
        if cfg.critics == 1:
            q = self.critic(batch["obs"], batch["action"])
            td = (q - y1) ** 2 + cfg.n_step_weight * (q - yn) ** 2
        else:  # each head its own TD loss (their sum, so each head learns at the single critic's rate)
            q_all = self.critic.all(batch["obs"], batch["action"])
            td = ((q_all - y1) ** 2 + cfg.n_step_weight * (q_all - yn) ** 2).sum(0)
            q = q_all.mean(0)
        weight = batch.get("weight")
        critic_loss = td.mean() if weight is None else (weight * td).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        if cfg.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.critic.parameters(), cfg.grad_clip, foreach=True)
        self.critic_opt.step()

        self.critic.requires_grad_(False)
        pi = self.actor(batch["obs"])
        q_pi = self.critic(batch["obs"], pi)
        actor_loss = -q_pi.mean()
        metrics = {}
        if cfg.bc_weight > 0:  # behaviour cloning on the demonstration samples, Q-filtered unless bc_filter is off
            demo = batch["source"] == int(ActionSource.DEMO)
            if cfg.bc_corrections:
                demo = demo | (batch["source"] == int(ActionSource.CORRECTION))
            better = ((q.detach() > q_pi.detach()) & demo) if cfg.bc_filter else demo
            bc = ((pi - batch["action"]) ** 2).sum(-1)
            bc_loss = (bc * better).sum() / demo.sum().clamp(min=1)
            w = cfg.bc_weight_at(self.steps)
            actor_loss = actor_loss + w * bc_loss
            metrics["bc_loss"], metrics["bc_weight"] = float(bc_loss.detach()), w
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        if cfg.grad_clip is not None:
            nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip, foreach=True)
        self.actor_opt.step()
        self.critic.requires_grad_(True)

        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, cfg.tau)
        self.steps += 1
        self.last_metrics = {"critic_loss": float(critic_loss.detach()), "actor_loss": float(actor_loss.detach()),
                             "q_mean": float(q.detach().mean()), **metrics}
        self._last_td = td.detach()
        return self.last_metrics

    def run(self, replay: Replay, num_steps: int) -> dict[str, float]:
        """``num_steps`` updates on minibatches drawn from ``replay`` with the learner's own generator."""
        for _ in range(num_steps):
            batch = replay.sample(self.rng, self.cfg.batch_size)
            self.step(batch)
            replay.update(batch, self._last_td)
        return self.last_metrics

    # ------------------------------------------------------------------------------------------ state
    def state_dict(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Every tensor of the learner's state (flat names) and the JSON rest (step count, generators,
        optimiser hyper-parameters)."""
        tensors: dict[str, torch.Tensor] = {}
        for name in ("actor", "critic", "actor_t", "critic_t"):
            for k, v in getattr(self, name).state_dict().items():
                tensors[f"{name}/{k}"] = v.detach().clone().contiguous()
        meta: dict = {"steps": self.steps, "rng": self.rng.bit_generator.state}
        for name in ("actor_opt", "critic_opt"):
            opt_tensors, meta[name] = checkpoint.optimizer_tensors(getattr(self, name), name)
            tensors.update(opt_tensors)
        tensors["torch_rng"] = torch.get_rng_state()
        return tensors, meta

    def load_state_dict(self, tensors: dict[str, torch.Tensor], meta: dict) -> None:
        for name in ("actor", "critic", "actor_t", "critic_t"):
            getattr(self, name).load_state_dict(checkpoint.prefixed(tensors, f"{name}/"))
        for name in ("actor_opt", "critic_opt"):
            checkpoint.load_optimizer(getattr(self, name), tensors, name, meta[name])
        torch.set_rng_state(tensors["torch_rng"])
        self.steps = int(meta["steps"])
        self.rng.bit_generator.state = meta["rng"]

    # ------------------------------------------------------------------------------------ checkpoints
    def save(self, run_dir: pathlib.Path, extra: dict | None = None) -> None:
        """safetensors weights + JSON config; written to temp names and renamed, so a crash keeps the last."""
        cfg = {"ddpg": dataclasses.asdict(self.cfg), "learner_steps": self.steps, **(extra or {})}
        checkpoint.save_run(run_dir, {"actor": self.actor.state_dict(), "critic": self.critic.state_dict()}, self.steps, cfg)


def load_actor(run_dir: pathlib.Path) -> tuple[Actor, dict]:
    """The trained actor and the run config of a run directory (safetensors + JSON; no pickle)."""

    def build(cfg: dict) -> Actor:
        hidden = DDPGConfig(**cfg["ddpg"]).hidden
        return Actor(ObsEncoder(cfg["obs_indices"], cfg["obs_scale"]), len(cfg["action_names"]), hidden)

    return checkpoint.load_run_actor(run_dir, build)
