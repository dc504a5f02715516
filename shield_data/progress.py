"""Structured progress: the typed events long-running library code emits, and the sink protocol it emits to.

Library code never prints and never formats progress for people; it calls ``sink(event)`` with one of the
events below (``sink`` may be None: use :func:`emit`). The CLI renders events (a tqdm bar on a terminal,
one line per event in a log file); other callers may collect them, forward them across processes (every
event is a flat frozen dataclass of plain values: :func:`to_dict` / :func:`from_dict`) or ignore them.

Usage::

    def collect(..., progress: ProgressSink | None = None):
        emit(progress, StageStarted("collect", total=n, unit="ep"))
        for i in range(n):
            ...
            emit(progress, StageAdvanced("collect", done=i + 1, total=n))
        emit(progress, StageFinished("collect"))
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol


class StopReason(enum.StrEnum):
    """Why a training run ended its online phase (recorded in the summary instead of a free-text prefix)."""

    TARGET = "target"  # the rolling success window reached the target
    EPISODES = "episodes"  # the online episode budget was spent
    TIME = "time"  # the online wall-clock budget was spent
    OFFLINE_ONLY = "offline_only"  # no online phase was asked for


@dataclasses.dataclass(frozen=True)
class StageStarted:
    """A counted stage began (``total`` None when unknown)."""

    stage: str
    total: int | None = None
    unit: str = "it"


@dataclasses.dataclass(frozen=True)
class StageAdvanced:
    """A counted stage reached ``done`` items (absolute, so a lost event is harmless)."""

    stage: str
    done: int
    total: int | None = None


@dataclasses.dataclass(frozen=True)
class StageFinished:
    """A counted stage ended."""

    stage: str


@dataclasses.dataclass(frozen=True)
class Note:
    """A one-line human-readable remark (e.g. a curriculum promotion); rendered as is."""

    text: str


@dataclasses.dataclass(frozen=True)
class TrainProgress:
    """One online training episode ended (or the offline phase advanced: ``phase == "offline"``, ``episode == 0``).

    Attributes:
        seed: the run's training seed.
        phase: ``offline`` or ``online``.
        episode: online episodes done so far (0 in the offline phase).
        learner_steps: gradient updates done so far.
        recent_success: success rate of the rolling window at the final curriculum level.
        final_episodes: episodes in that window (0 until the final level is reached).
        level_success: success rate at the current curriculum level, in its rolling promotion window.
        level_episodes: episodes in that window (it restarts at each promotion).
        curriculum_level: the task curriculum's level.
        elapsed_s: wall seconds since the run started.
        budget_left_s: wall seconds left of the online budget (None in the offline phase).
        replay: transitions in the replay.
    """

    seed: int
    phase: str
    episode: int
    learner_steps: int
    recent_success: float = 0.0
    curriculum_level: int = 0
    elapsed_s: float = 0.0
    budget_left_s: float | None = None
    replay: int = 0
    final_episodes: int = 0
    level_success: float = 0.0
    level_episodes: int = 0


@dataclasses.dataclass(frozen=True)
class TrainFinished:
    """A training run ended, with its typed stop reason."""

    seed: int
    stop_reason: StopReason
    online_episodes: int
    selected_success: float


Event = StageStarted | StageAdvanced | StageFinished | Note | TrainProgress | TrainFinished
_EVENTS: dict[str, type] = {c.__name__: c for c in (StageStarted, StageAdvanced, StageFinished, Note,
                                                     TrainProgress, TrainFinished)}


class ProgressSink(Protocol):
    """Anything that takes events: ``sink(event)``."""

    def __call__(self, event: Event, /) -> None: ...


def emit(sink: ProgressSink | Callable[[Event], None] | None, event: Event) -> None:
    """Send ``event`` to ``sink`` if there is one."""
    if sink is not None:
        sink(event)


def tracked[T](items: Iterable[T], sink: ProgressSink | Callable[[Event], None] | None, stage: str,
               total: int | None, unit: str = "ep") -> Iterator[T]:
    """Iterate ``items``, emitting ``stage``'s start, each item done (absolute count) and its end to ``sink``."""
    emit(sink, StageStarted(stage, total=total, unit=unit))
    done = 0
    for item in items:
        yield item
        done += 1
        emit(sink, StageAdvanced(stage, done=done, total=total))
    emit(sink, StageFinished(stage))  # not on an error: the renderer's close() ends an abandoned stage


def to_dict(event: Event) -> dict[str, Any]:
    """A JSON-able dict of ``event`` with its type name under ``"event"``."""
    d = dataclasses.asdict(event)
    d["event"] = type(event).__name__
    for k, v in d.items():
        if isinstance(v, enum.Enum):
            d[k] = v.value
    return d


def from_dict(d: dict[str, Any]) -> Event:
    """The event :func:`to_dict` made (unknown fields are ignored, so old logs stay readable)."""
    cls = _EVENTS[d["event"]]
    kw = {f.name: d[f.name] for f in dataclasses.fields(cls) if f.name in d}
    if cls is TrainFinished:
        kw["stop_reason"] = StopReason(kw["stop_reason"])
    return cls(**kw)
