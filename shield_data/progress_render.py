"""Renders typed progress events for people: tqdm bars on a terminal, rate-bounded plain lines in a log."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import IO, Any

from shield_data.progress import (
    Event,
    Note,
    StageAdvanced,
    StageFinished,
    StageStarted,
    TrainFinished,
    TrainProgress,
)


def _clock(seconds: float) -> str:
    """``75.2`` -> ``1:15``; ``3725`` -> ``1:02:05``."""
    s = max(0, int(round(seconds)))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def train_stage(seed: int) -> str:
    """The stage name a training seed's progress is shown under."""
    return f"train seed {seed}"


def describe_train(ev: TrainProgress) -> str:
    """A training progress event as text (its episode count is the stage's count): the current curriculum
    level's rolling success beside the final level's stopping window, updates, elapsed time and the time
    budget left."""
    if ev.phase != "online":
        return f"offline, {ev.learner_steps} updates, {_clock(ev.elapsed_s)} elapsed"
    left = "" if ev.budget_left_s is None else f", {_clock(ev.budget_left_s)} left"
    return (f"level {ev.curriculum_level} success {ev.level_success:.2f} ({ev.level_episodes} ep), "
            f"final-level success {ev.recent_success:.2f} ({ev.final_episodes} ep), {ev.learner_steps} updates, "
            f"{_clock(ev.elapsed_s)} elapsed{left}")


class _Stage:
    """What the renderer remembers of one stage."""

    def __init__(self, total: int | None, unit: str, now: float, base: int = 0) -> None:
        self.total, self.unit = total, unit
        self.t0 = now
        self.base = base  # what was done before this process (a resumed run's episodes): not in the rate
        self.done = base
        self.last_line = -float("inf")  # clock of the last plain line
        self.printed_done: int | None = None
        self.bar: Any = None
        self.postfix = ""


class ProgressRenderer:
    """A :class:`~shield_data.progress.ProgressSink` that shows events to a person.

    On a terminal every stage gets a tqdm bar (rate, ETA; training seeds their episodes, success, level and
    time left as the postfix). Off a terminal (output redirected to a file) each stage prints plain lines:
    its first item done, then at most one every ``interval_s`` seconds, then its last, so a log file shows live
    progress without a line per item.

    Usage::

        with ProgressRenderer() as show:
            collect(..., progress=show)
    """

    def __init__(self, stream: IO[str] | None = None, *, tty: bool | None = None, interval_s: float = 5.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream if stream is not None else sys.stderr
        if tty is None:
            isatty = getattr(self.stream, "isatty", None)
            tty = bool(isatty and isatty())
        self.tty = tty
        self.interval_s = interval_s
        self.clock = clock
        self.stages: dict[str, _Stage] = {}
        self._positions = 0

    # ----------------------------------------------------------------------------------------- sink
    def __call__(self, event: Event, /) -> None:
        if isinstance(event, StageStarted):
            self._start(event.stage, event.total, event.unit)
        elif isinstance(event, StageAdvanced):
            self._advance(event.stage, event.done, event.total, "")
        elif isinstance(event, StageFinished):
            self._finish(event.stage, "")
        elif isinstance(event, TrainProgress):
            stage = train_stage(event.seed)
            if stage not in self.stages:  # the rate counts the episodes after the first event (a resumed run)
                self._start(stage, None, "ep", base=max(event.episode, 0))
            self._advance(stage, max(event.episode, 0), None, describe_train(event))
        elif isinstance(event, TrainFinished):
            stage = train_stage(event.seed)
            self._finish(stage, f"stopped ({event.stop_reason.value}) after {event.online_episodes} online "
                                f"episodes, selected success {event.selected_success:.2f}")
        elif isinstance(event, Note):
            self._line(event.text)

    def close(self, *, quiet: bool = False) -> None:
        """Finish every stage still open (a bar left by an interrupted run); ``quiet``: without a last line."""
        for stage in list(self.stages):
            if quiet:
                st = self.stages.pop(stage)
                if st.bar is not None:
                    st.bar.close()
            else:
                self._finish(stage, "")

    def __enter__(self) -> ProgressRenderer:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.close(quiet=exc_type is not None)  # an error's own line stays the last word

    # -------------------------------------------------------------------------------------- stages
    def _start(self, stage: str, total: int | None, unit: str, base: int = 0) -> None:
        if stage in self.stages:
            self._finish(stage, "")
        st = self.stages[stage] = _Stage(total, unit, self.clock(), base)
        if self.tty:
            from tqdm import tqdm

            st.bar = tqdm(total=total, desc=stage, unit=unit, dynamic_ncols=True, file=self.stream,
                          position=self._positions, leave=True, initial=base)
            self._positions += 1

    def _advance(self, stage: str, done: int, total: int | None, postfix: str) -> None:
        st = self.stages.get(stage)
        if st is None:
            self._start(stage, total, "it")
            st = self.stages[stage]
        if total is not None:
            st.total = total
        st.done, st.postfix = done, postfix
        if st.bar is not None:
            if total is not None and st.bar.total != total:
                st.bar.total = total
            st.bar.n = done
            if postfix:
                st.bar.set_postfix_str(postfix, refresh=False)
            st.bar.refresh()
        else:
            first = st.printed_done is None
            self._plain(stage, st, force=first or (st.total is not None and done >= st.total))

    def _finish(self, stage: str, summary: str) -> None:
        st = self.stages.pop(stage, None)
        if st is None:
            if summary:
                self._line(f"{stage}: {summary}")
            return
        if st.bar is not None:
            st.bar.close()
            self._positions = max(0, self._positions - 1)
            if summary:
                self._line(f"{stage}: {summary}")
            return
        if (st.done and st.printed_done != st.done) or summary:
            text = f"{stage}: {self._count(st)} in {_clock(self.clock() - st.t0)}"
            if st.postfix and st.printed_done != st.done:
                text += f": {st.postfix}"
            self._line(text + (f"; {summary}" if summary else ""))

    # ---------------------------------------------------------------------------------------- text
    def _count(self, st: _Stage) -> str:
        return f"{st.done}/{st.total} {st.unit}" if st.total is not None else f"{st.done} {st.unit}"

    def _plain(self, stage: str, st: _Stage, *, force: bool) -> None:
        now = self.clock()
        if not force and now - st.last_line < self.interval_s:
            return
        st.last_line, st.printed_done = now, st.done
        text = f"{stage}: {self._count(st)}"
        elapsed = now - st.t0
        if st.done > st.base and elapsed > 0:
            rate = (st.done - st.base) / elapsed
            text += f" ({rate:.2f} {st.unit}/s"
            if st.total is not None and st.done < st.total:
                text += f", ETA {_clock((st.total - st.done) / rate)}"
            text += ")"
        if st.postfix:
            text += f": {st.postfix}"
        self._line(text)

    def _line(self, text: str) -> None:
        if self.tty and any(st.bar is not None for st in self.stages.values()):
            from tqdm import tqdm

            tqdm.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)
