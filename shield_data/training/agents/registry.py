"""The learners ``shield-data train --algo`` chooses from, and the acting network each one publishes.

``ddpgfd`` is ``ddpg.DDPGLearner`` (config ``--ddpg.*``); ``sac`` is ``sac.SACLearner`` on LeRobot's SAC
(``--sac.*``); ``rlpd`` is the same learner with ``sac.RLPDConfig`` (``--rlpd.*``) over the symmetric
sampler. The actor processes, the learner's validation and ``eval`` build the acting network from the
run's recorded algo here, so each loads the weights its learner published.
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

from torch import nn

from shield_data.errors import PolicyError

ALGOS = {"ddpgfd": "ddpg", "sac": "sac", "rlpd": "rlpd"}
"""Each ``--algo`` and the ``TrainConfig`` field of its learner config."""


def learner_config(cfg: Any) -> Any:
    """The learner config of ``cfg`` (a ``loop.TrainConfig``) for its ``algo``."""
    return getattr(cfg, ALGOS[getattr(cfg, "algo", "ddpgfd")])


def make_learner(cfg: Any, action_dim: int, indices: list[int], scale: list[float]) -> Any:
    """The learner part of ``cfg``: ``DDPGLearner`` or ``SACLearner``, seeded with ``cfg.seed``."""
    lc = learner_config(cfg)
    if getattr(cfg, "algo", "ddpgfd") == "ddpgfd":
        from shield_data.training.agents.ddpg import DDPGLearner

        return DDPGLearner(lc, action_dim, indices, scale, seed=cfg.seed)
    from shield_data.training.agents.sac import SACLearner

    return SACLearner(lc, action_dim, indices, scale, seed=cfg.seed)


def actor_network(spec: dict[str, Any]) -> nn.Module:
    """A fresh acting network of an actor spec (``system.build_parts``), for published weights."""
    algo = spec.get("algo", "ddpgfd")
    if algo == "ddpgfd":
        from shield_data.training.agents.networks import Actor, ObsEncoder

        return Actor(ObsEncoder(spec["obs_indices"], spec["obs_scale"]), spec["action_dim"], tuple(spec["hidden"]))
    from shield_data.training.agents.sac import mean_actor

    return mean_actor(spec["obs_indices"], spec["obs_scale"], spec["action_dim"], spec["hidden"], spec["latent_dim"])


def run_algo(run_dir: pathlib.Path) -> str:
    """The algo a run directory recorded (``ddpgfd`` for runs from before ``--algo``, and where the config
    cannot be read: the loader then names what is wrong)."""
    try:
        return str(json.loads((pathlib.Path(run_dir) / "config.json").read_text()).get("algo", "ddpgfd"))
    except (OSError, ValueError, AttributeError):
        return "ddpgfd"


def load_actor(run_dir: pathlib.Path) -> tuple[nn.Module, dict]:
    """The trained acting network and the run config of a run directory, by its recorded algo."""
    algo = run_algo(run_dir)
    if algo == "ddpgfd":
        from shield_data.training.agents.ddpg import load_actor as load
    elif algo in ALGOS:
        from shield_data.training.agents.sac import load_actor as load
    else:
        raise PolicyError(run_dir, f"was trained with algo {algo!r}; known: {', '.join(ALGOS)}")
    return load(run_dir)
