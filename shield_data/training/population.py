"""Train several seeds of the same DDPGfD config in parallel processes and keep the best.

Seeds of RL runs differ a lot; on a multi-core machine training k seeds costs no more wall-clock than one,
and selecting by the on-policy success of the last window (the actor has no exploration noise, so online
episodes are evaluations of the current policy) makes the outcome far more reliable. Each seed is a full
run directory; the first to reach the target success ends the others.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import os
import pathlib
import signal
import sys
import time

from shield_data.errors import ShieldDataError
from shield_data.executors import watch_parent
from shield_data.progress import Note, ProgressSink, StopReason, emit, from_dict
from shield_data.training.config import TrainConfig
from shield_data.training.run_dir import TRAIN_LOG, RunDir
from shield_data.training.system.transport import LineTail
from shield_data.training.train import train

ORPHANED = signal.SIGUSR1
"""What a seed's parent watch sends to its own process. Not SIGINT: a run started in the background by a
non-interactive shell (``nohup``, ``cmd &`` in a script) inherits SIGINT ignored, and the seed would train on."""


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _child(cfg: TrainConfig, parent: int | None = None) -> None:
    # Ended early by terminate() when another seed wins: exit through Python, so the child's semaphores
    # (torch, multiprocessing) are released instead of reported as leaked by the resource tracker.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if parent is not None:  # the population's process killed: stop as on Ctrl-C, leaving a resumable run
        signal.signal(ORPHANED, _interrupt)
        watch_parent(parent, lambda: os.kill(os.getpid(), ORPHANED))
    try:
        train(cfg)
    except KeyboardInterrupt:  # the run has saved its checkpoint and said so in its logs
        sys.exit(130)


def _summary(run: pathlib.Path) -> dict | None:
    try:
        return RunDir(run).read_config().get("summary")
    except ShieldDataError:  # not written yet, or torn
        return None


def reached_target(summary: dict | None) -> bool:
    """Whether a run's summary says its online phase stopped at the target success (``StopReason.TARGET``)."""
    return bool(summary) and summary.get("stop") == StopReason.TARGET.value


class _EventTail(LineTail):
    """Follows a child's ``progress.jsonl``: each call returns the events of the complete lines added since."""

    def read(self) -> list:
        try:
            lines = self.lines()
        except OSError:  # unreadable for now: try again next time
            return []
        events = []
        for line in lines:
            try:
                events.append(from_dict(json.loads(line)))
            except (ValueError, KeyError, TypeError):  # not an event line: skip, never stop the parent
                continue
        return events


def train_population(base: TrainConfig, seeds: list[int], *, progress: ProgressSink | None = None,
                     poll_s: float = 1.0) -> tuple[pathlib.Path, dict[int, dict | None]]:
    """Train ``base`` once per seed under ``base.out/seed_<s>``; return (best run dir, summaries by seed).

    ``progress`` gets every seed's typed events as its run emits them (``TrainProgress`` and
    ``TrainFinished`` carry the seed; each ``Note`` of a parallel seed gets a ``seed S:`` prefix), read back from
    the children's ``progress.jsonl``. A summary carries its ``seed`` and typed ``stop``.
    """
    if len(seeds) == 1:
        cfg = dataclasses.replace(base, seed=seeds[0], out=base.out / f"seed_{seeds[0]}")
        return cfg.out, {seeds[0]: train(cfg, progress=progress)}
    ctx = multiprocessing.get_context("spawn")
    runs = {s: base.out / f"seed_{s}" for s in seeds}
    tails = {s: _EventTail(RunDir(r).progress_log) for s, r in runs.items()}
    procs = {s: ctx.Process(target=_child, args=(dataclasses.replace(base, seed=s, out=runs[s]), os.getpid()),
                            daemon=True) for s in seeds}

    def forward() -> None:
        if progress is None:
            return
        for s, tail in tails.items():
            for event in tail.read():
                if isinstance(event, Note):
                    event = Note(f"seed {s}: {event.text}")
                emit(progress, event)

    for p in procs.values():
        p.start()
    winner: int | None = None
    try:
        while any(p.is_alive() for p in procs.values()):
            forward()
            for s, p in procs.items():
                if not p.is_alive() and reached_target(_summary(runs[s])):
                    winner = s
            if winner is not None:
                break
            time.sleep(poll_s)
    finally:
        for p in procs.values():
            if p.is_alive():
                p.terminate()
            p.join()
    forward()  # the last events of the seeds that finished
    summaries = {s: _summary(r) for s, r in runs.items()}
    done = {s: v for s, v in summaries.items() if v}
    if not done:
        codes = {s: p.exitcode for s, p in procs.items()}
        raise ShieldDataError(f"every training seed failed (exit codes by seed {codes}); "
                              f"see {base.out}/seed_*/{TRAIN_LOG}")
    best = winner if winner is not None else max(done, key=lambda s: done[s].get("selected_success", 0.0))
    return runs[best], summaries
