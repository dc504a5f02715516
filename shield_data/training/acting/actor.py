"""The actor part: rolls out an actor network in sim, with an optional corrector, logging each episode.

The same ``EpisodeActor`` runs inside the synchronous loop (sharing the learner's network), inside each
actor process of the asynchronous system and in the validations (loading the weights the learner
publishes). A corrector (``corrector.make_corrector``) wraps the network's policy; the steps it takes over
are labelled ``ActionSource.CORRECTION`` in the MCAP log, so they reach the dataset and the replay as such.
Usage::

    actor = EpisodeActor(env, network, featurizer, corrector=make_corrector("scripted", task))
    result = actor.run(index=0, seed=123, out_path=path, options={"epsilon": ...}, takeovers_left=10)
"""

from __future__ import annotations

import dataclasses
import pathlib
import time
from typing import Any

import torch

from shield_data.sim_collect.collector import EpisodeResult, episode_log_name, run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import Policy
from shield_data.training.acting.corrector import Wrap
from shield_data.training.acting.policy import ActorPolicy
from shield_data.training.data.features import Featurizer


@dataclasses.dataclass
class ActorResult:
    """An episode's result and what the corrector did in it."""

    result: EpisodeResult
    takeovers: int
    correction_steps: int
    seconds: float = 0.0
    """CPU seconds the episode took in its actor process (what the CPU budget prices a validation episode by:
    wall seconds would charge it for whatever else the machine runs)"""

    def report_row(self, *, level: int, options: dict[str, Any], version: int, learner_steps: int,
                   actor: int) -> dict[str, Any]:
        """The episode's report row: what an actor process sends the learner, and what the synchronous
        loop hands its books."""
        r = self.result
        return {"index": r.index, "seed": r.seed, "path": episode_log_name(r.index), "success": r.success,
                "steps": r.steps, "sim_fault": r.sim_fault, "version": version, "learner_steps": learner_steps,
                "takeovers": self.takeovers, "correction_steps": self.correction_steps, "level": level,
                "options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
                "actor": actor, "seconds": self.seconds, "log_seconds": r.log_cpu_s, "t": time.time()}


class EpisodeActor:
    """Runs episodes of ``network`` (an ``Actor`` module) in ``env``; see the module doc."""

    def __init__(self, env: InsertionEnv, network: torch.nn.Module, featurizer: Featurizer, *,
                 corrector: Wrap | None = None, policy_id: str = "ddpgfd", noise: float = 0.0) -> None:
        self.env, self.network, self.featurizer = env, network, featurizer
        self.corrector, self.policy_id = corrector, policy_id
        self.policy = ActorPolicy(network, featurizer, name="ddpgfd", noise=noise)

    def load_weights(self, state: dict[str, torch.Tensor]) -> None:
        self.network.load_state_dict(state)

    def run(self, *, index: int, seed: int, out_path: pathlib.Path | None, options: dict[str, Any],
            meta: dict[str, Any], takeovers_left: int | None = None) -> ActorResult:
        """One episode from ``seed`` with reset ``options``; logged to ``out_path`` (MCAP) when given, kept
        in memory (``result.episode``) for the replay."""
        policy: Policy = self.policy
        if self.corrector is not None and (takeovers_left is None or takeovers_left > 0):
            policy = self.corrector(self.policy, takeovers_left)
        was_training = self.network.training
        self.network.eval()
        t0 = time.process_time()
        try:
            r = run_episode(self.env, policy, seed=seed, index=index, out_path=out_path,
                            policy_id=self.policy_id, keep=True, options=options, extra_meta=meta)
        finally:
            self.network.train(was_training)
        steps = int(getattr(policy, "corrected_steps", getattr(policy, "engaged_steps", 0)))
        takeovers = int(getattr(policy, "takeovers", 1 if steps else 0))  # a teleop episode: one engagement
        return ActorResult(r, takeovers, steps, time.process_time() - t0)

