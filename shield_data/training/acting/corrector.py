"""The corrector glue of the actor: which corrector wraps the agent's policy, and how a run's correction
budget is shared out among its actors.

A corrector (``none`` | ``scripted`` | ``teleop``) wraps the network's policy; the steps it takes over are
labelled ``ActionSource.CORRECTION`` in the MCAP log, so they reach the dataset and the replay as such.
The correctors themselves are ``sim_collect.corrector`` (scripted) and ``sim_collect.teleop``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any, Literal

from shield_data.errors import ConfigError
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import Policy
from shield_data.sim_collect.tasks import TaskSpec

CorrectorKind = Literal["none", "scripted", "teleop"]
CORRECTORS: tuple[str, ...] = ("none", "scripted", "teleop")

Wrap = Callable[[Policy, int | None], Policy]
"""A corrector factory: (the agent's policy, takeovers allowed in this episode or None) -> the policy run."""


def make_corrector(kind: str, task: TaskSpec, *, teleop_device: Any = None) -> Wrap | None:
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


def viewer_teleop(env: InsertionEnv, stack: contextlib.ExitStack) -> Wrap:
    """For ``--corrector teleop``: the corrector of the keyboard device on the MuJoCo passive viewer of
    ``env`` (opened here; needs a display), which stays open until ``stack`` closes."""
    from shield_data.sim_collect.teleop import TeleopPolicy, keyboard_teleop

    device = stack.enter_context(keyboard_teleop(env)).device
    return lambda policy, left: TeleopPolicy(device, policy)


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
