"""Curricula (paper Sec. III-C, V-C): a task curriculum that grows the reset perturbation, and an action-space
curriculum that grows the maximum commanded speed, each as the agent becomes reliable.

A curriculum only chooses each online episode's reset options; the learner and the replay never know it
exists. Both carry their state (``state_dict`` / ``load_state_dict``), so a resumed run continues at the
level it had reached. Usage::

    cur = Curriculum.for_task(task, CurriculumConfig())
    options = cur.options()            # env.reset(options=options)
    cur.update(success)                # after the episode
"""

from __future__ import annotations

import collections
import dataclasses
from typing import Any

from shield_data.errors import ConfigError

ACTION_CURRICULUM_START = {"hdmi-moving": 0.25}
"""Tasks whose action-space curriculum is on by default, and its first speed fraction (the paper used one
for HDMI, whose fast socket tempts a fresh policy into hard collisions)."""


@dataclasses.dataclass
class CurriculumConfig:
    """Task (perturbation) and action-space curricula.

    Attributes:
        start_fraction: the first level's perturbation bound as a fraction of the task's epsilon (1.0: off).
        levels: number of perturbation levels from ``start_fraction`` to 1.0 (geometric).
        promote_at: rolling success rate at the current level that moves a curriculum on.
        window: episodes in that rolling window.
        action_scale_start: the first fraction of the task's maximum speed that action 1.0 commands (1.0:
            off); None: the task's default (``ACTION_CURRICULUM_START``, else off).
        action_growth: factor by which the speed fraction grows at each promotion, up to 1.0 (the task's cap).
    """

    start_fraction: float = 0.25
    levels: int = 4
    promote_at: float = 0.8
    window: int = 20
    action_scale_start: float | None = None
    action_growth: float = 2.0

    def __post_init__(self) -> None:
        if not 0 < self.start_fraction <= 1:
            raise ConfigError("curriculum.start_fraction", self.start_fraction, "must be in (0, 1]")
        if self.levels < 1:
            raise ConfigError("curriculum.levels", self.levels, "must be >= 1")
        if not 0 <= self.promote_at <= 1:
            raise ConfigError("curriculum.promote_at", self.promote_at, "must be in [0, 1]")
        if self.window < 1:
            raise ConfigError("curriculum.window", self.window, "must be >= 1")
        if self.action_scale_start is not None and not 0 < self.action_scale_start <= 1:
            raise ConfigError("curriculum.action_scale_start", self.action_scale_start, "must be in (0, 1]")
        if not self.action_growth > 1:
            raise ConfigError("curriculum.action_growth", self.action_growth, "must be > 1")


class _Promoter:
    """A rolling window of successes that says when to move on (cleared at each promotion)."""

    def __init__(self, promote_at: float, window: int) -> None:
        self.promote_at = promote_at
        self.recent: collections.deque[bool] = collections.deque(maxlen=window)

    def ready(self, success: bool) -> bool:
        self.recent.append(bool(success))
        if len(self.recent) == self.recent.maxlen and sum(self.recent) / len(self.recent) >= self.promote_at:
            self.recent.clear()
            return True
        return False

    def window(self) -> tuple[int, int]:
        """(successes, episodes) in the window since the last promotion."""
        return sum(self.recent), len(self.recent)


class PerturbationCurriculum:
    """The task curriculum: geometric levels of the reset perturbation bound.

    ``socket``: the moving socket's (start range m, speed m/s) at the final level, scaled by the same
    fractions (the HDMI task's curriculum knobs); None for tasks without a circling socket."""

    def __init__(self, target: tuple[float, ...], config: CurriculumConfig | None = None,
                 socket: tuple[float, float] | None = None) -> None:
        self.cfg = config or CurriculumConfig()
        self.target = tuple(float(t) for t in target)
        self.socket = None if socket is None else (float(socket[0]), float(socket[1]))
        n, f0 = self.cfg.levels, self.cfg.start_fraction
        self.fractions = [f0 ** (1 - i / (n - 1)) if n > 1 else 1.0 for i in range(n)]
        self.level = 0 if f0 < 1 else n - 1
        self._promoter = _Promoter(self.cfg.promote_at, self.cfg.window)

    @property
    def final(self) -> bool:
        return self.level == len(self.fractions) - 1

    def window(self) -> tuple[int, int]:
        """(successes, episodes) at the current level since its promotion, in the rolling window."""
        return self._promoter.window()

    def options(self) -> dict[str, Any]:
        f = self.fractions[self.level]
        out: dict[str, Any] = {"epsilon": tuple(t * f for t in self.target)}
        if self.socket is not None:
            out["socket_range"], out["socket_speed"] = self.socket[0] * f, self.socket[1] * f
        return out

    def update(self, success: bool) -> bool:
        """Record an episode at the current level; returns True when this promoted to the next level. At the
        last level the window only rolls (nothing to promote to), so it reads as that level's recent success."""
        if self.final:
            self._promoter.recent.append(bool(success))
            return False
        if self._promoter.ready(success):
            self.level += 1
            return True
        return False

    def state_dict(self) -> dict[str, Any]:
        return {"level": self.level, "recent": list(self._promoter.recent)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.level = int(state["level"])
        self._promoter.recent.clear()
        self._promoter.recent.extend(bool(s) for s in state["recent"])


class ActionCurriculum:
    """The action-space curriculum: the speed fraction starts at ``start`` and is multiplied by ``growth``
    at each promotion, up to 1.0 (the task's maximum speed)."""

    def __init__(self, start: float, config: CurriculumConfig | None = None) -> None:
        self.cfg = config or CurriculumConfig()
        self.start = float(start)
        self.scale = self.start
        self._promoter = _Promoter(self.cfg.promote_at, self.cfg.window)

    @property
    def final(self) -> bool:
        return self.scale >= 1.0

    def options(self) -> dict[str, Any]:
        return {"action_scale": self.scale}

    def update(self, success: bool) -> bool:
        if self._promoter.ready(success) and not self.final:
            self.scale = min(1.0, self.scale * self.cfg.action_growth)
            return True
        return False

    def state_dict(self) -> dict[str, Any]:
        return {"scale": self.scale, "recent": list(self._promoter.recent)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.scale = float(state["scale"])
        self._promoter.recent.clear()
        self._promoter.recent.extend(bool(s) for s in state["recent"])


class Curriculum:
    """Both curricula together: merged reset options, each promoted on its own window; ``final`` once both
    are at their last level (the stopping window counts only such episodes)."""

    def __init__(self, task: PerturbationCurriculum, action: ActionCurriculum) -> None:
        self.task, self.action = task, action

    @classmethod
    def for_task(cls, spec: Any, config: CurriculumConfig | None = None) -> Curriculum:
        """The curricula of a TaskSpec: its epsilon, its circling socket's knobs, its action-curriculum
        default."""
        from shield_data.sim_collect.tasks import CircleMotion

        config = config or CurriculumConfig()
        circle = spec.motion if isinstance(spec.motion, CircleMotion) else None
        socket = None if circle is None else (circle.socket_range, circle.socket_speed)
        start = config.action_scale_start
        if start is None:
            start = ACTION_CURRICULUM_START.get(spec.name, 1.0)
        return cls(PerturbationCurriculum(spec.epsilon, config, socket=socket), ActionCurriculum(start, config))

    @property
    def level(self) -> int:
        return self.task.level

    @property
    def final(self) -> bool:
        return self.task.final and self.action.final

    def level_window(self) -> tuple[int, int]:
        """(successes, episodes) at the task curriculum's current level, in its rolling promotion window."""
        return self.task.window()

    def options(self) -> dict[str, Any]:
        return {**self.task.options(), **self.action.options()}

    def update(self, success: bool) -> list[str]:
        """Record an episode; returns a note per promotion it caused."""
        notes = []
        if self.task.update(success):
            notes.append(f"task curriculum: level {self.task.level} (epsilon "
                         f"{[round(e, 5) for e in self.task.options()['epsilon']]})")
        if self.action.update(success):
            notes.append(f"action-space curriculum: speed x{self.action.scale:.3g} of the task's maximum")
        return notes

    def state_dict(self) -> dict[str, Any]:
        return {"task": self.task.state_dict(), "action": self.action.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.task.load_state_dict(state["task"])
        self.action.load_state_dict(state["action"])
