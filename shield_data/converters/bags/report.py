"""What a bag import read: each stream's rate and staleness, and each episode the boundaries found."""

from __future__ import annotations

import dataclasses
import math

__all__ = ["AlignmentReport", "EpisodeSummary", "StreamReport"]


@dataclasses.dataclass
class StreamReport:
    """How one mapped stream was read and aligned.

    Attributes:
        role: ``pose``, ``velocity``, ``wrench``, ``action``, ``correction``, ``reward``, ``success``,
            ``boundary`` or ``image:<name>``.
        topic, msgtype: the bag topic and its message type.
        method: how it was sampled at ticks (``-`` for streams read as events: success, boundary).
        stamp: ``header`` or ``log``: which time the messages were aligned by.
        messages: messages of the topic in the bag.
        rate_hz: the measured rate (1 / median interval between stamps; 0 for fewer than 2 messages).
        ticks: ticks sampled over the kept episodes.
        max_staleness_s: the largest age of a chosen sample at a tick (kept episodes).
        staleness_limit_s: the limit applied (``None``: no limit, for labels).
        stale_ticks: ticks over the limit that were kept (``on_stale = "hold"``).
        clipped: action values clipped to [-1, 1].
    """

    role: str
    topic: str
    msgtype: str
    method: str
    stamp: str
    messages: int
    rate_hz: float
    ticks: int = 0
    max_staleness_s: float = 0.0
    staleness_limit_s: float | None = None
    stale_ticks: int = 0
    clipped: int = 0


@dataclasses.dataclass
class EpisodeSummary:
    """One episode the boundaries found: kept (``dropped`` is None) or dropped and why."""

    index: int
    start_s: float
    duration_s: float
    steps: int
    ended_by: str
    success: bool | None = None
    corrections: int = 0
    dropped: str | None = None


@dataclasses.dataclass
class AlignmentReport:
    """What :func:`read_bag_episodes` read: the bag, each stream's rate and staleness, each episode."""

    bag: str
    storage: str
    fps: float
    streams: dict[str, StreamReport] = dataclasses.field(default_factory=dict)
    episodes: list[EpisodeSummary] = dataclasses.field(default_factory=list)

    @property
    def kept(self) -> list[EpisodeSummary]:
        return [e for e in self.episodes if e.dropped is None]

    @property
    def dropped(self) -> list[EpisodeSummary]:
        return [e for e in self.episodes if e.dropped is not None]

    def table(self) -> str:
        """A plain-text table of the streams and the episodes, for the CLI."""
        head = (
            f"bag {self.bag} ({self.storage}): {len(self.kept)} episodes kept, {len(self.dropped)} dropped, "
            f"control clock {self.fps:g} Hz"
        )
        cols = (
            "stream",
            "topic",
            "type",
            "rate Hz",
            "msgs",
            "method",
            "stamp",
            "ticks",
            "max stale ms",
            "limit ms",
            "stale",
            "clipped",
        )
        rows = [cols]
        for s in self.streams.values():
            limit = (
                "-"
                if s.staleness_limit_s is None or math.isinf(s.staleness_limit_s)
                else f"{1e3 * s.staleness_limit_s:.0f}"
            )
            rows.append(
                (
                    s.role,
                    s.topic,
                    s.msgtype.replace("/msg/", "/"),
                    f"{s.rate_hz:.1f}",
                    str(s.messages),
                    s.method,
                    s.stamp,
                    str(s.ticks),
                    f"{1e3 * s.max_staleness_s:.1f}",
                    limit,
                    str(s.stale_ticks),
                    str(s.clipped),
                )
            )
        ecols = ("episode", "start s", "duration s", "steps", "ended by", "success", "corrections", "dropped")
        erows = [ecols] + [
            (
                str(e.index),
                f"{e.start_s:.2f}",
                f"{e.duration_s:.2f}",
                str(e.steps),
                e.ended_by,
                "-" if e.success is None else str(e.success).lower(),
                str(e.corrections),
                e.dropped or "",
            )
            for e in self.episodes
        ]
        return "\n".join([head, format_rows(rows), format_rows(erows)])

    def __str__(self) -> str:
        return self.table()


def format_rows(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)
