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
import pathlib
import signal
import sys
import time
from collections.abc import Callable

from shield_data.training.loop import TrainConfig, train


def _child(cfg: TrainConfig) -> None:
    # Ended early by terminate() when another seed wins: exit through Python, so the child's semaphores
    # (torch, multiprocessing) are released instead of reported as leaked by the resource tracker.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    train(cfg)


def _summary(run: pathlib.Path) -> dict | None:
    try:
        cfg = json.loads((run / "config.json").read_text())
    except (OSError, ValueError):
        return None
    return cfg.get("summary")


def _last_log(run: pathlib.Path) -> dict | None:
    try:
        with open(run / "train_log.jsonl", "rb") as fh:
            fh.seek(0, 2)
            fh.seek(max(0, fh.tell() - 4096))
            lines = fh.read().decode(errors="replace").strip().splitlines()
        return json.loads(lines[-1]) if lines else None
    except (OSError, ValueError):
        return None


def train_population(base: TrainConfig, seeds: list[int], *,
                     progress: Callable[[dict[int, dict | None]], None] | None = None,
                     poll_s: float = 1.0) -> tuple[pathlib.Path, dict[int, dict | None]]:
    """Train ``base`` once per seed under ``base.out/seed_<s>``; return (best run dir, summaries by seed)."""
    if len(seeds) == 1:
        cfg = dataclasses.replace(base, seed=seeds[0], out=base.out / f"seed_{seeds[0]}")
        return cfg.out, {seeds[0]: train(cfg)}
    ctx = multiprocessing.get_context("spawn")
    runs = {s: base.out / f"seed_{s}" for s in seeds}
    procs = {s: ctx.Process(target=_child, args=(dataclasses.replace(base, seed=s, out=runs[s]),), daemon=True)
             for s in seeds}
    for p in procs.values():
        p.start()
    winner: int | None = None
    try:
        while any(p.is_alive() for p in procs.values()):
            if progress is not None:
                progress({s: _last_log(r) for s, r in runs.items()})
            for s, p in procs.items():
                summ = _summary(runs[s]) if not p.is_alive() else None
                if summ and summ.get("stop_reason", "").startswith("recent success"):
                    winner = s
            if winner is not None:
                break
            time.sleep(poll_s)
    finally:
        for p in procs.values():
            if p.is_alive():
                p.terminate()
            p.join()
    summaries = {s: _summary(r) for s, r in runs.items()}
    done = {s: v for s, v in summaries.items() if v}
    if not done:
        from shield_data.errors import ShieldDataError

        codes = {s: p.exitcode for s, p in procs.items()}
        raise ShieldDataError(f"every training seed failed (exit codes by seed {codes}); "
                              f"see {base.out}/seed_*/train_log.jsonl")
    best = winner if winner is not None else max(done, key=lambda s: done[s].get("selected_success", 0.0))
    return runs[best], summaries
