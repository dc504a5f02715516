"""The composed system (paper Sec. III-IV, Fig. 1, in the Acme shape): ``build_parts`` makes each part from
one ``TrainConfig``.

Parts, each swappable and tested on its own: a learner (``agents.registry``: DDPG, or LeRobot's SAC and RLPD,
``--algo``), a replay (``data.replay``: uniform and never evicting by default; RLPD's symmetric sampler wraps
it), a demonstration source (``data.demos``), the curricula (``acting.curriculum``), the featurizer
(``data.features``), the task, and the spec every actor is built from (``actor_spec``).
"""

from __future__ import annotations

import dataclasses

from shield_data.schema import ActionSource
from shield_data.sim_collect.tasks import TaskSpec
from shield_data.training.acting.curriculum import Curriculum
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.agents.learner import Learner
from shield_data.training.agents.registry import make_learner
from shield_data.training.agents.sac import SACConfig
from shield_data.training.config import TrainConfig
from shield_data.training.data.demos import DemoSource
from shield_data.training.data.episodes import add_episodes
from shield_data.training.data.features import Featurizer
from shield_data.training.data.replay import PrioritizedReplay, Replay, SymmetricReplay, UniformReplay
from shield_data.training.run_dir import RunDir
from shield_data.training.system.actor_spec import ActorSpec


@dataclasses.dataclass
class Parts:
    """The composed system: what ``build_parts`` makes from a ``TrainConfig``."""

    learner: Learner
    replay: Replay
    demos: DemoSource
    curriculum: Curriculum
    featurizer: Featurizer
    task: TaskSpec
    actor_spec: ActorSpec


def make_replay(cfg: TrainConfig, obs_dim: int, action_dim: int) -> Replay:
    """The replay a config asks for: uniform (never evicting) by default, TD-prioritised with
    ``--replay.prioritized``, symmetric (RLPD) where the learner config has a ``demo_fraction`` (with DDPG's
    ``bc_corrections``, the corrections on the demonstrations' side); its targets
    use the chosen learner's ``gamma`` and ``n_step``."""
    lc = cfg.learner
    kw = {"gamma": lc.gamma, "n_step": lc.n_step}
    if cfg.replay.prioritized:
        return PrioritizedReplay(obs_dim, action_dim, alpha=cfg.replay.alpha, beta=cfg.replay.beta, **kw)
    if getattr(lc, "demo_fraction", None) is not None:  # SAC's, RLPD's and DDPG's
        demo_side = (ActionSource.DEMO, ActionSource.CORRECTION) if getattr(lc, "bc_corrections", False) else (
            ActionSource.DEMO,)
        return SymmetricReplay(UniformReplay(obs_dim, action_dim, **kw), lc.demo_fraction, demo_side)
    return UniformReplay(obs_dim, action_dim, **kw)


def actor_spec(cfg: TrainConfig, demos: DemoSource, featurizer: Featurizer) -> ActorSpec:
    """The spec of ``cfg``'s actors (``start_index`` 0: the asynchronous loop sets each start's)."""
    assert cfg.out is not None and cfg.modality is not None  # TrainConfig.__post_init__ fills them
    lc = cfg.learner
    return ActorSpec(
        task=cfg.task, epsilon=None if cfg.epsilon is None else list(cfg.epsilon), modality=cfg.modality,
        robot=cfg.robot, condition=cfg.condition, sensor_noise=cfg.sensor_noise,
        vae=None if cfg.vae is None else str(RunDir(cfg.out).vae), obs_indices=featurizer.indices,
        obs_scale=featurizer.scale, action_dim=demos.action_dim, obs_frame=featurizer.frame,
        obs_origin=featurizer.origin, obs_wrench=dataclasses.asdict(featurizer.wrench),
        obs_residual=None if featurizer.residual is None else featurizer.residual.to_json(), algo=cfg.algo,
        hidden=list(lc.hidden), latent_dim=lc.latent_dim if isinstance(lc, SACConfig) else None,
        corrector=cfg.corrector, seed=cfg.seed, policy_id=f"{cfg.algo}:{cfg.out.name}",
        noise=lc.exploration_noise if isinstance(lc, DDPGConfig) else 0.0, actors=cfg.system.actors,
        deadline_s=cfg.system.heartbeat_deadline_s)


def build_parts(cfg: TrainConfig, demos: DemoSource, featurizer: Featurizer, task: TaskSpec) -> Parts:
    """Compose the parts of ``cfg`` around an opened demonstration source."""
    learner = make_learner(cfg.learner, demos.action_dim, featurizer.indices, featurizer.scale, seed=cfg.seed,
                           critic_indices=featurizer.critic_indices, critic_scale=featurizer.critic_scale)
    replay = make_replay(cfg, featurizer.dim, demos.action_dim)
    add_episodes(replay, featurizer, demos.episodes(reset_poses=featurizer.frame == "base",
                                                    goals=featurizer.privileged))
    curriculum = Curriculum.for_task(task, cfg.curriculum)
    return Parts(learner, replay, demos, curriculum, featurizer, task, actor_spec(cfg, demos, featurizer))
