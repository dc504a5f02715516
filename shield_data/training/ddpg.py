"""DDPG learner with 1-step + n-step TD targets, Polyak-averaged target networks and L2 regularisation.

The learner knows nothing of demonstrations, environments or curricula: DDPGfD is this learner plus a
replay that holds demonstrations as the agent's own data (see ``training.loop``). Usage::

    learner = DDPGLearner(config, obs_dim_full, action_dim, indices, scale, seed=0)
    learner.run(replay, rng, num_steps=1000)
    learner.save(run_dir)
"""

from __future__ import annotations

import copy
import dataclasses
import json
import pathlib

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn

from shield_data.errors import ConfigError
from shield_data.training.networks import Actor, Critic, ObsEncoder
from shield_data.training.replay import UniformReplay
from shield_data.training.run_dir import NOT_A_RUN, is_run_dir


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
        exploration_noise: std of Gaussian action noise while acting; SHIELD uses none.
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

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or min(self.hidden) < 1:
            raise ConfigError("ddpg.hidden", self.hidden, "needs at least one layer, each of >= 1 units")
        for f in ("gamma", "tau"):
            if not 0 < getattr(self, f) <= 1:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be in (0, 1]")
        for f in ("n_step", "batch_size"):
            if getattr(self, f) < 1:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be >= 1")
        for f in ("actor_lr", "critic_lr"):
            if not getattr(self, f) > 0:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be > 0")
        for f in ("n_step_weight", "weight_decay", "exploration_noise"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f"ddpg.{f}", getattr(self, f), "must be >= 0")


class DDPGLearner:
    """Owns actor, critic, their targets and optimisers; ``step`` does one gradient update."""

    def __init__(self, config: DDPGConfig, action_dim: int, indices: list[int], scale: list[float],
                 *, seed: int = 0) -> None:
        self.cfg = config
        torch.manual_seed(seed)
        self.actor = Actor(ObsEncoder(indices, scale), action_dim, config.hidden)
        self.critic = Critic(ObsEncoder(indices, scale), action_dim, config.hidden)
        self.actor_t = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_t = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr,
                                          weight_decay=config.weight_decay, foreach=True)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr,
                                           weight_decay=config.weight_decay, foreach=True)
        self._online = [p for net in (self.actor, self.critic) for p in net.parameters()]
        self._target = [p for net in (self.actor_t, self.critic_t) for p in net.parameters()]
        self.steps = 0
        self.last_metrics: dict[str, float] = {}

    def step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        cfg = self.cfg
        with torch.no_grad():  # one target pass over s' and s_{t+n} together
            both = torch.cat([batch["next_obs"], batch["nobs"]])
            q_next = self.critic_t(both, self.actor_t(both))
            b = batch["obs"].shape[0]
            y1 = batch["reward"] + batch["discount1"] * q_next[:b]
            yn = batch["nreturn"] + batch["ndiscount"] * q_next[b:]
        q = self.critic(batch["obs"], batch["action"])
        critic_loss = nn.functional.mse_loss(q, y1) + cfg.n_step_weight * nn.functional.mse_loss(q, yn)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        self.critic.requires_grad_(False)
        actor_loss = -self.critic(batch["obs"], self.actor(batch["obs"])).mean()
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()
        self.critic.requires_grad_(True)

        with torch.no_grad():
            torch._foreach_lerp_(self._target, self._online, cfg.tau)
        self.steps += 1
        self.last_metrics = {"critic_loss": float(critic_loss.detach()), "actor_loss": float(actor_loss.detach()),
                             "q_mean": float(q.detach().mean())}
        return self.last_metrics

    def run(self, replay: UniformReplay, rng: np.random.Generator, num_steps: int) -> dict[str, float]:
        for _ in range(num_steps):
            self.step(replay.sample(rng, self.cfg.batch_size))
        return self.last_metrics

    @torch.no_grad()
    def act(self, state: np.ndarray) -> np.ndarray:
        return self.actor(torch.from_numpy(np.asarray(state, np.float32))).numpy()

    # ------------------------------------------------------------------------------------ checkpoints
    def save(self, run_dir: pathlib.Path, extra: dict | None = None) -> None:
        """safetensors weights + JSON config; written to temp names and renamed, so a crash keeps the last."""
        run_dir = pathlib.Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        for name, net in (("actor", self.actor), ("critic", self.critic)):
            tmp = run_dir / f".{name}.safetensors.tmp"
            save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp),
                      metadata={"format": "pt", "learner_steps": str(self.steps)})
            tmp.replace(run_dir / f"{name}.safetensors")
        cfg = {"ddpg": dataclasses.asdict(self.cfg), "learner_steps": self.steps, **(extra or {})}
        tmp = run_dir / ".config.json.tmp"
        tmp.write_text(json.dumps(cfg, indent=1))
        tmp.replace(run_dir / "config.json")


def load_actor(run_dir: pathlib.Path) -> tuple[Actor, dict]:
    """The trained actor and the run config of a run directory (safetensors + JSON; no pickle)."""
    from shield_data.errors import PolicyError

    run_dir = pathlib.Path(run_dir)
    cfg_path, w_path = run_dir / "config.json", run_dir / "actor.safetensors"
    if not is_run_dir(run_dir):
        raise PolicyError(run_dir, NOT_A_RUN)
    try:
        cfg = json.loads(cfg_path.read_text())
        ddpg = DDPGConfig(**cfg["ddpg"])
        actor = Actor(ObsEncoder(cfg["obs_indices"], cfg["obs_scale"]), len(cfg["action_names"]), ddpg.hidden)
        actor.load_state_dict(load_file(str(w_path)))
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise PolicyError(run_dir, f"cannot load the actor: {type(exc).__name__}: {exc}") from exc
    actor.eval()
    return actor, cfg
