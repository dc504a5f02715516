"""``ActorSpec``: what an actor (or the validator) builds its sim, observation rows and network from.

The learner writes it once per asynchronous start (``RunDir.actor_spec``, JSON); each actor process and the
validator process read it back, and the synchronous loop and the learner's own validation build from it in
place. ``build_actor`` is the one place that turns a spec into an ``EpisodeActor``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Any

from shield_data.training.acting.actor import EpisodeActor


@dataclasses.dataclass(frozen=True)
class ActorSpec:
    """An actor's world, observation, network and place in the system.

    Attributes:
        task: sim task name.
        epsilon: the reset perturbation bound overriding the task's (None: the task's).
        modality: the observation spec the network sees.
        robot: the plug's robot (``arm.ROBOTS``).
        condition: the test condition.
        sensor_noise: the env's default sensor noise on.
        vae: the run's copy of the frozen VAE (image modalities), else None.
        obs_indices: the network encoder's indices into the observation row.
        obs_scale: the encoder's fixed scales.
        action_dim: action components.
        obs_frame: the frame of the observed pose (``features.FRAMES``).
        obs_origin: the base frame's origin where ``obs_frame`` is ``base``.
        obs_wrench: the wrench's conditioning (``features.WrenchConditioning`` as a dict).
        obs_residual: a residual run's base controller (``residual.ResidualBase.to_json``), else None.
        algo: the learner whose acting network this is (``registry.ALGOS``).
        hidden: the acting network's hidden layers.
        latent_dim: a SAC actor's latent width (None for DDPG).
        corrector: the corrector of the actor's episodes (``corrector.CORRECTORS``).
        seed: the run's seed (online episode seeds, ``seeds.online_seed``).
        policy_id: the policy id of the episodes' logs.
        noise: std of the Gaussian action noise while acting.
        actors: actor processes of the run (episode indices ``ID, ID + actors, ...``).
        deadline_s: the learner's heartbeat deadline (an actor stops when the learner's is older).
        heartbeat_s: seconds between an actor's heartbeats.
        start_index: the first episode index of this start (a resumed run's next).
    """

    task: str
    epsilon: list[float] | None
    modality: str
    robot: str
    condition: str
    sensor_noise: bool
    vae: str | None
    obs_indices: list[int]
    obs_scale: list[float]
    action_dim: int
    obs_frame: str
    obs_origin: list[float] | None
    algo: str
    hidden: list[int]
    latent_dim: int | None
    corrector: str
    seed: int
    policy_id: str
    noise: float
    actors: int
    deadline_s: float
    heartbeat_s: float = 0.5
    start_index: int = 0
    obs_wrench: dict[str, Any] = dataclasses.field(default_factory=dict)
    obs_residual: dict[str, Any] | None = None

    def for_validation(self) -> ActorSpec:
        """The spec a validation runs: no corrector and no exploration noise."""
        return dataclasses.replace(self, corrector="none", noise=0.0)

    def write(self, path: pathlib.Path) -> None:
        from shield_data.files import write_atomic

        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, json.dumps(dataclasses.asdict(self)))

    @classmethod
    def read(cls, path: pathlib.Path) -> ActorSpec:
        return cls(**json.loads(pathlib.Path(path).read_text()))


def build_actor(spec: ActorSpec) -> EpisodeActor:
    """The env, network and ``EpisodeActor`` an actor spec describes."""
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.corrector import make_corrector
    from shield_data.training.agents.registry import actor_network
    from shield_data.training.data.features import Featurizer, WrenchConditioning
    from shield_data.training.data.residual import ResidualBase

    task = get_task(spec.task)
    if spec.epsilon is not None:
        task = task.replace(epsilon=tuple(spec.epsilon))
    from shield_data.training.data.vae import load_vae

    vae = load_vae(pathlib.Path(spec.vae)) if spec.vae else None
    featurizer = Featurizer(spec.modality, vae, frame=spec.obs_frame, origin=spec.obs_origin,
                            wrench=WrenchConditioning.from_json(spec.obs_wrench),
                            residual=ResidualBase.from_json(spec.obs_residual))
    env = InsertionEnv(task, spec.modality, robot=spec.robot, condition=spec.condition,
                       sensor_noise=spec.sensor_noise)
    # the run's algo's acting network (DDPG's actor, SAC's mean action)
    network = actor_network(spec.algo, spec.obs_indices, spec.obs_scale, spec.action_dim, spec.hidden, spec.latent_dim)
    corrector = make_corrector(spec.corrector, task)
    return EpisodeActor(env, network, featurizer, corrector=corrector, policy_id=spec.policy_id, noise=spec.noise)
