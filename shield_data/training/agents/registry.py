"""The learners ``shield-data train --algo`` chooses from, and the acting network each one publishes.

``ddpgfd`` is ``ddpg.DDPGLearner`` (config ``--ddpg.*``); ``sac`` is ``sac.SACLearner`` on LeRobot's SAC
(``--sac.*``); ``rlpd`` is the same learner with ``sac.RLPDConfig`` (``--rlpd.*``) over the symmetric
sampler. The actor processes, the learner's validation and ``eval`` build the acting network from the
run's recorded algo here, so each loads the weights its learner published.
"""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

from torch import nn

from shield_data.errors import ConfigError, PolicyError
from shield_data.training.agents import ddpg, sac
from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner
from shield_data.training.agents.learner import Learner
from shield_data.training.agents.networks import Actor, ObsEncoder
from shield_data.training.agents.sac import SACConfig, SACLearner, mean_actor
from shield_data.training.run_dir import RunDir

ALGOS = {"ddpgfd": "ddpg", "sac": "sac", "rlpd": "rlpd"}
"""Each ``--algo`` and the ``TrainConfig`` field of its learner config."""
LearnerConfig = DDPGConfig | SACConfig
"""A learner's hyper-parameters (``sac.RLPDConfig`` is a ``SACConfig``)."""


def make_learner(config: LearnerConfig, action_dim: int, indices: list[int], scale: list[float], *,
                 seed: int, critic_indices: list[int] | None = None,
                 critic_scale: list[float] | None = None) -> Learner:
    """The learner of ``config``: ``DDPGLearner`` (or its JAX-compiled update) or ``SACLearner``, seeded.
    ``critic_indices`` / ``critic_scale``: an asymmetric critic's columns (``Featurizer.critic_indices``)."""
    if isinstance(config, DDPGConfig):
        critic = {"critic_indices": critic_indices, "critic_scale": critic_scale}
        if config.backend == "jax":
            from shield_data.training.agents.ddpg_jax import JaxDDPGLearner  # jax is imported only where used

            return JaxDDPGLearner(config, action_dim, indices, scale, seed=seed, **critic)
        return DDPGLearner(config, action_dim, indices, scale, seed=seed, **critic)
    if critic_indices is not None and list(critic_indices) != list(indices):
        raise ConfigError("algo", type(config).__name__, "only DDPGfD has an asymmetric critic (--ddpg.asymmetric)")
    return SACLearner(config, action_dim, indices, scale, seed=seed)


def actor_network(algo: str, indices: list[int], scale: list[float], action_dim: int, hidden: Sequence[int],
                  latent_dim: int | None) -> nn.Module:
    """A fresh acting network of ``algo``'s learner, for published weights."""
    if algo == "ddpgfd":
        return Actor(ObsEncoder(indices, scale), action_dim, tuple(hidden))
    assert latent_dim is not None, "a SAC actor has a latent width"
    return mean_actor(indices, scale, action_dim, hidden, latent_dim)


def run_algo(run_dir: pathlib.Path) -> str:
    """The algo a run directory recorded (``ddpgfd`` for runs from before ``--algo``, and where the config
    cannot be read: the loader then names what is wrong)."""
    try:
        return str(RunDir(run_dir).read_config().get("algo", "ddpgfd"))
    except PolicyError:
        return "ddpgfd"


def load_actor(run_dir: pathlib.Path) -> tuple[nn.Module, dict]:
    """The trained acting network and the run config of a run directory, by its recorded algo."""
    algo = run_algo(run_dir)
    if algo not in ALGOS:
        raise PolicyError(run_dir, f"was trained with algo {algo!r}; known: {', '.join(ALGOS)}")
    return (ddpg.load_actor if algo == "ddpgfd" else sac.load_actor)(run_dir)
