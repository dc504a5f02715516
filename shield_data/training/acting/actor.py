"""The actor part: rolls out an actor network in sim, with an optional corrector, logging each episode.

The same ``EpisodeActor`` runs inside the synchronous loop (sharing the learner's network) and inside each
actor process of the asynchronous system (loading the weights the learner publishes). A corrector
(``none`` | ``scripted`` | ``teleop``) wraps the network's policy; the steps it takes over are labelled
``ActionSource.CORRECTION`` in the MCAP log, so they reach the dataset and the replay as such. Usage::

    actor = EpisodeActor(env, network, featurizer, corrector=make_corrector("scripted", task))
    result = actor.run(index=0, seed=123, out_path=path, options={"epsilon": ...}, takeovers_left=10)
"""

from __future__ import annotations

import contextlib
import dataclasses
import pathlib
import time
from collections.abc import Callable
from typing import Any, Literal

import torch

from shield_data.errors import ConfigError
from shield_data.sim_collect.collector import EpisodeResult, episode_log_name, run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import Policy
from shield_data.training.acting.policy import ActorPolicy
from shield_data.training.data.features import Featurizer

CorrectorKind = Literal["none", "scripted", "teleop"]
CORRECTORS: tuple[str, ...] = ("none", "scripted", "teleop")

Wrap = Callable[[Policy, int | None], Policy]
"""A corrector factory: (the agent's policy, takeovers allowed in this episode or None) -> the policy run."""


def make_corrector(kind: str, task: Any, *, teleop_device: Any = None) -> Wrap | None:
    """The corrector of ``--corrector KIND`` for a TaskSpec: None for ``none``; ``scripted`` is the task's
    scripted corrector (``sim_collect.corrector``); ``teleop`` wraps a ``teleop.TeleopDevice`` (the
    keyboard device on the MuJoCo viewer when none is given)."""
    if kind == "none":
        return None
    if kind == "scripted":
        from shield_data.sim_collect.corrector import make_corrector as scripted

        return lambda policy, left: scripted(policy, task, max_takeovers=left)
    if kind == "teleop":
        from shield_data.sim_collect.teleop import KeyboardDevice, TeleopPolicy

        device = teleop_device or KeyboardDevice(control_hz=task.control_hz)
        return lambda policy, left: TeleopPolicy(device, policy)
    raise ConfigError("corrector", kind, f"unknown corrector; known: {', '.join(CORRECTORS)}")


def open_teleop(actor: EpisodeActor, stack: contextlib.ExitStack) -> None:
    """For ``--corrector teleop``: open the MuJoCo passive viewer on the actor's env (needs a display) and
    let its keyboard device correct the agent; the viewer stays open until ``stack`` closes."""
    from shield_data.sim_collect.teleop import TeleopPolicy, keyboard_teleop

    device = stack.enter_context(keyboard_teleop(actor.env)).device
    actor.corrector = lambda policy, left: TeleopPolicy(device, policy)


@dataclasses.dataclass
class ActorResult:
    """An episode's result and what the corrector did in it."""

    result: EpisodeResult
    takeovers: int
    correction_steps: int
    seconds: float = 0.0
    """wall seconds the episode took in its actor (what the CPU budget prices a validation episode by)"""

    def report_row(self, *, level: int, options: dict[str, Any], version: int, learner_steps: int,
                   actor: int) -> dict[str, Any]:
        """The episode's report row: what an actor process sends the learner, and what the synchronous
        loop hands its books."""
        r = self.result
        return {"index": r.index, "seed": r.seed, "path": episode_log_name(r.index), "success": r.success,
                "steps": r.steps, "sim_fault": r.sim_fault, "version": version, "learner_steps": learner_steps,
                "takeovers": self.takeovers, "correction_steps": self.correction_steps, "level": level,
                "options": {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()},
                "actor": actor, "seconds": self.seconds, "t": time.time()}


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
        t0 = time.perf_counter()
        try:
            r = run_episode(self.env, policy, seed=seed, index=index, out_path=out_path,
                            policy_id=self.policy_id, keep=True, options=options, extra_meta=meta)
        finally:
            self.network.train(was_training)
        steps = int(getattr(policy, "corrected_steps", getattr(policy, "engaged_steps", 0)))
        takeovers = int(getattr(policy, "takeovers", 1 if steps else 0))  # a teleop episode: one engagement
        return ActorResult(r, takeovers, steps, time.perf_counter() - t0)


def correction_shares(budget: int, actors: int) -> list[int]:
    """The run's correction budget split among its actors: each actor counts its own takeovers exactly,
    so the run never exceeds the budget however far an actor runs ahead of the learner's books."""
    return [budget // actors + (1 if i < budget % actors else 0) for i in range(actors)]


def takeovers_allowed(control: dict[str, Any], actor_id: int, taken: int) -> int | None:
    """Takeovers an actor may make in its next episode (at most one), or None (no budget: no corrector).

    ``taken`` is the actor's own count of its takeovers, which may be ahead of the learner's
    (``control["takeovers_counted"]``): its episodes not yet received are subtracted too."""
    left = control.get("corrections_left")
    if left is None:
        return None
    counted = control["takeovers_counted"][actor_id]
    return min(1, max(0, left[actor_id] - max(0, taken - counted)))
