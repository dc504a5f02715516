"""``RunState``: what a checkpoint keeps of a run besides the learner (``checkpoint/state.json``)."""

from __future__ import annotations

import dataclasses
from typing import Any


@dataclasses.dataclass
class RunState:
    """The run's counters and records, as JSON; every part of the run shares the one instance."""

    episodes: int = 0
    successes: int = 0
    env_steps: int = 0
    takeovers: int = 0
    takeovers_by_actor: dict[str, int] = dataclasses.field(default_factory=dict)
    correction_steps: int = 0
    online_s: float = 0.0
    version: int = 0
    next_index: int = 0
    recent: list[bool] = dataclasses.field(default_factory=list)
    ingested: list[str] = dataclasses.field(default_factory=list)
    best_rate: float = -1.0
    best_at: int | None = None
    best_validated: float = -1.0
    best_validated_at: int | None = None
    validations: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    next_validation: int = 0
    curriculum: dict[str, Any] = dataclasses.field(default_factory=dict)
    actor_restarts: int = 0
    cpu_s: float = 0.0
    episode_seconds: float = 0.0
    """the online episodes' own seconds in their actors (rows' ``seconds``), over ``env_steps``"""
    log_seconds: float = 0.0
    """the part of ``episode_seconds`` their MCAP logs took to write"""
    recent_steps: list[int] = dataclasses.field(default_factory=list)
    """the env steps of the window's episodes (``recent``'s), the newest last: what a validation of the
    current policy at the final levels is likely to take"""
    validation_step_s: float | None = None
    """CPU seconds per env step of a validation episode (no corrector, no log), from one calibration episode"""

    def load(self, data: dict[str, Any]) -> None:
        """Take every field from ``data`` (a checkpoint's), in place: the run's parts hold this instance."""
        fresh = RunState(**data)
        for f in dataclasses.fields(self):
            setattr(self, f.name, getattr(fresh, f.name))
