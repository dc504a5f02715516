"""The run's two logs, closed and flushed however the run ends: ``train_log.jsonl`` (metrics, one line per
offline chunk, online episode and validation round) and ``progress.jsonl`` (every progress event,
``progress.to_dict``, flushed per event so a parent process can follow it: ``population.py``)."""

from __future__ import annotations

import contextlib
import json
from typing import Any, TextIO

from shield_data import progress as progress_events
from shield_data.progress import Event, ProgressSink, emit
from shield_data.training.run_dir import RunDir


class RunLog:
    """Both logs of ``run``; events before the logs open are logged when they do."""

    def __init__(self, run: RunDir, sink: ProgressSink | None, *, append: bool = False) -> None:
        self.run, self.sink, self.mode = run, sink, "a" if append else "x"
        self._metrics: TextIO | None = None
        self._events: TextIO | None = None
        self._pending: list[Event] = []

    def __enter__(self) -> RunLog:
        with contextlib.ExitStack() as stack:
            self._metrics = stack.enter_context(open(self.run.train_log, self.mode))
            self._events = stack.enter_context(open(self.run.progress_log, self.mode))
            stack.pop_all()
        for event in self._pending:
            self._write_event(event)
        self._pending.clear()
        return self

    def __exit__(self, *exc: object) -> None:
        for fh in (self._metrics, self._events):
            if fh is not None:
                fh.close()

    def metrics(self, row: dict[str, Any], *, flush: bool = False) -> None:
        assert self._metrics is not None
        self._metrics.write(json.dumps(row) + "\n")
        if flush:
            self._metrics.flush()

    def event(self, event: Event) -> None:
        """Emit ``event`` to the sink and log it."""
        if self._events is None:
            self._pending.append(event)
        else:
            self._write_event(event)
        emit(self.sink, event)

    def _write_event(self, event: Event) -> None:
        assert self._events is not None
        self._events.write(json.dumps(progress_events.to_dict(event)) + "\n")
        self._events.flush()
