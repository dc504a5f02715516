"""Residual learning on top of the integrator's spiral search (Silver et al. 2018; Johannink et al. 2019).

The applied action is the spiral's plus ``scale`` times the network's, ``clip(a_spiral + scale * a_net, -1, 1)``.
A network that outputs 0 acts as the spiral does, so learning only has to correct the search where it fails
(a plug caught at a corner of the lead-in, a slow search) instead of rediscovering it.

The spiral keeps a state of its own (its phase, where along the spiral it is), which a network on the pose and
wrench alone cannot see. So the spiral's action and that state (:func:`spiral_progress`) are appended to every
row the networks see (:data:`COLUMNS`), and the critic scores the residual in that context.

The spiral reads only ``observation.state`` (the pose and the wrench), which every log records, so a logged
episode's spiral actions are recomputed exactly as the actor computed them online: :class:`ResidualRun` over the
episode's states in order, from its first. A replay row's action is the residual: the logged (applied) action
less the spiral's, over ``scale``, clipped to the network's range. A demonstration by the same spiral is then a
residual of 0 at every step, and a correction is what it did beyond the spiral. The logs keep the applied
action, so a residual run's dataset is an ordinary dataset.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from shield_data import schema
from shield_data.errors import ConfigError
from shield_data.sim_collect.policies import SpiralSearch, make_scripted_policy, parse_scripted
from shield_data.sim_collect.tasks import TaskSpec, get_task

PROGRESS_NAMES = ["search_approach", "search_spiral", "search_insert", "search_radius"]
"""What :func:`spiral_progress` gives: the spiral's phase (one-hot) and its radius over ``max_radius``."""
COLUMNS = [f"base_{n}" for n in schema.ACTION_NAMES_XYZRZ] + PROGRESS_NAMES
"""The columns a residual run appends to each row: the spiral's action, then its progress."""


def spiral_progress(spiral: SpiralSearch) -> np.ndarray:
    """The search's own state after its last action (float32, :data:`PROGRESS_NAMES`): what a residual on
    top of it needs to know beside its action, where along the spiral it is."""
    r = spiral.cfg.pitch * spiral.theta / (2 * math.pi) / spiral.cfg.max_radius
    return np.array([spiral.phase == "approach", spiral.phase == "spiral", spiral.phase == "insert", r], np.float32)


@dataclasses.dataclass(frozen=True)
class ResidualConfig:
    """Residual learning on a base controller.

    Args:
        base: the base controller: a spiral spec, ``spiral`` or ``spiral:key=value,...`` (the task's spiral
            tuning with those overrides, as ``--policy`` takes it); None: off, the network's action is applied
            as it is.
        scale: the residual's reach: network action 1.0 adds this much to the base's normalised action.
    """

    base: str | None = None
    scale: float = 0.5

    def __post_init__(self) -> None:
        if self.base is not None:
            name, _ = parse_scripted(self.base)  # refuses an unknown policy or field, naming the spec
            if name != "spiral":
                raise ConfigError("residual.base", self.base, "must be a spiral spec (spiral[:key=value,...]): the "
                                  "scripted demonstrator reads the socket's true pose, which a robot does not know")
        if not (math.isfinite(self.scale) and 0 < self.scale <= 2):
            raise ConfigError("residual.scale", self.scale, "must be in (0, 2]")

    @property
    def on(self) -> bool:
        return self.base is not None

    @classmethod
    def from_json(cls, d: dict[str, Any] | None) -> ResidualConfig:
        """A recorded config (``config.json["train"]["residual"]``); none recorded: off."""
        return cls(**(d or {}))


class ResidualRun:
    """The base spiral through one episode, one state at a time; ``step`` gives a row's :data:`COLUMNS`."""

    def __init__(self, policy: SpiralSearch) -> None:
        self.policy = policy
        self._started = False

    def step(self, state: np.ndarray) -> np.ndarray:
        info = {"state": np.asarray(state, np.float32)}
        if not self._started:  # the episode's first state is its reset's (the tare's)
            self.policy.reset(np.random.default_rng(0), info)
            self._started = True
        action, _ = self.policy.act(info["state"], info)
        return np.concatenate([action, spiral_progress(self.policy)]).astype(np.float32)


class ResidualBase:
    """A :class:`ResidualConfig` bound to its task's spiral tuning: the base's columns for a row, and the
    maps between the network's action and the applied one."""

    def __init__(self, cfg: ResidualConfig, task: TaskSpec | str) -> None:
        if not cfg.on:
            raise ConfigError("residual.base", cfg.base, "no base controller to build")
        self.cfg = cfg
        self.task = get_task(task) if isinstance(task, str) else task
        self.width = len(COLUMNS)
        self.names = list(COLUMNS)
        self.scale_vector = [1.0] * self.width  # actions and progress are O(1) already
        self.run()  # refuses overrides the task's tuning cannot take, here rather than in an actor

    def run(self) -> ResidualRun:
        policy = make_scripted_policy(str(self.cfg.base), self.task)
        assert isinstance(policy, SpiralSearch)
        return ResidualRun(policy)

    def columns(self, states: np.ndarray) -> np.ndarray:
        """(N, width) float32 columns of one whole episode's (N, 18) ``observation.state`` rows, from its first."""
        run = self.run()
        out = np.empty((len(states), self.width), np.float32)
        for i, s in enumerate(np.asarray(states, np.float32)):
            out[i] = run.step(s)
        return out

    def applied(self, base_action: np.ndarray, net_action: np.ndarray) -> np.ndarray:
        """The action the env gets: the base's plus the scaled residual, clipped to the action range."""
        return np.clip(base_action + self.cfg.scale * net_action, -1.0, 1.0).astype(np.float32)

    def residual(self, base_action: np.ndarray, applied: np.ndarray) -> np.ndarray:
        """The network action that best explains ``applied`` over ``base_action`` (the replay's action)."""
        return np.clip((applied - base_action) / self.cfg.scale, -1.0, 1.0).astype(np.float32)

    def to_json(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self.cfg), "task": self.task.name}

    @classmethod
    def from_json(cls, d: dict[str, Any] | None) -> ResidualBase | None:
        """A recorded base (``config.json["obs_residual"]``); None recorded: no residual."""
        if not d:
            return None
        return cls(ResidualConfig(base=d["base"], scale=float(d["scale"])), str(d["task"]))
