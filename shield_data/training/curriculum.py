"""Task curricula (paper Sec. V-C): grow the reset perturbation as the agent becomes reliable.

A curriculum only chooses each online episode's reset options; the learner and the replay never know it
exists. Usage::

    cur = PerturbationCurriculum(target=(0.002, 0.002, 0.001, 0.0))   # + socket=(0.06, 0.025) for HDMI
    options = cur.options()            # env.reset(options=options)
    cur.update(success)                # after the episode
"""

from __future__ import annotations

import collections
import dataclasses

from shield_data.errors import ConfigError


@dataclasses.dataclass
class CurriculumConfig:
    """Perturbation curriculum.

    Attributes:
        start_fraction: the first level's bound as a fraction of the task's epsilon (1.0 disables it).
        levels: number of levels from ``start_fraction`` to 1.0 (geometric).
        promote_at: rolling success rate at the current level that moves to the next level.
        window: episodes in that rolling window.
        action_scale_start: the first level's action scale (action-space curriculum; 1.0 disables it).
    """

    start_fraction: float = 0.25
    levels: int = 4
    promote_at: float = 0.8
    window: int = 20
    action_scale_start: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.start_fraction <= 1:
            raise ConfigError("curriculum.start_fraction", self.start_fraction, "must be in (0, 1]")
        if self.levels < 1:
            raise ConfigError("curriculum.levels", self.levels, "must be >= 1")
        if not 0 <= self.promote_at <= 1:
            raise ConfigError("curriculum.promote_at", self.promote_at, "must be in [0, 1]")
        if self.window < 1:
            raise ConfigError("curriculum.window", self.window, "must be >= 1")
        if not 0 < self.action_scale_start <= 1:
            raise ConfigError("curriculum.action_scale_start", self.action_scale_start, "must be in (0, 1]")


class PerturbationCurriculum:
    """Geometric levels of the reset perturbation bound (and optionally the action scale).

    ``socket``: the moving socket's (start range m, speed m/s) at the final level, scaled by the same
    fractions (the HDMI task's curriculum knobs); None for tasks without a circling socket."""

    def __init__(self, target: tuple[float, ...], config: CurriculumConfig | None = None,
                 socket: tuple[float, float] | None = None) -> None:
        self.cfg = config or CurriculumConfig()
        self.target = tuple(float(t) for t in target)
        self.socket = None if socket is None else (float(socket[0]), float(socket[1]))
        n = self.cfg.levels
        f0 = self.cfg.start_fraction
        self.fractions = [f0 ** (1 - i / (n - 1)) if n > 1 else 1.0 for i in range(n)]
        a0 = self.cfg.action_scale_start
        self.scales = [a0 ** (1 - i / (n - 1)) if n > 1 else 1.0 for i in range(n)]
        self.level = 0 if f0 < 1 or a0 < 1 else n - 1
        self._recent: collections.deque[bool] = collections.deque(maxlen=self.cfg.window)

    @property
    def final(self) -> bool:
        return self.level == len(self.fractions) - 1

    def options(self) -> dict:
        f = self.fractions[self.level]
        out = {"epsilon": tuple(t * f for t in self.target), "action_scale": self.scales[self.level]}
        if self.socket is not None:
            out["socket_range"], out["socket_speed"] = self.socket[0] * f, self.socket[1] * f
        return out

    def update(self, success: bool) -> bool:
        """Record an episode at the current level; returns True when this promoted to the next level."""
        self._recent.append(bool(success))
        full = len(self._recent) == self.cfg.window
        if not self.final and full and sum(self._recent) / len(self._recent) >= self.cfg.promote_at:
            self.level += 1
            self._recent.clear()
            return True
        return False
