"""The asynchronous trainer's validator process, ``python -m shield_data.training.system.validator RUN_DIR``, and
the learner's handle on it (``ValidatorProcess``).

The validator checks candidate weights on held-out seeds beside the actors (Acme's evaluator), so the
learner keeps updating while a candidate is checked. It reads the run's actor spec and builds its own sim
and network without corrector or noise. It then loops: take a validation request
(``RunDir.validation_request``: the candidate's tensors, and in its metadata the request id, the seed
blocks of its rounds, the episodes per round and the successes a round needs), run the rounds
(:func:`run_round`, the same function the learner runs in place), stopping at the first failed
round, and append one JSON line per request to ``actors/validator.jsonl``. Nothing is pickled. It stops on
the request's stop flag, when the learner's heartbeat goes stale or its parent changes, or on SIGTERM.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import time
from collections.abc import Callable
from typing import Any, Protocol

import torch

from shield_data.training.agents.learner import Weights
from shield_data.training.run_dir import RunDir
from shield_data.training.system.actor_process import exit_now, learner_gone, stop_on_sigterm
from shield_data.training.system.actor_spec import ActorSpec, build_actor
from shield_data.training.system.launchers import end_process, gone
from shield_data.training.system.seeds import validation_seed
from shield_data.training.system.transport import Heartbeat, ReportTail, ReportWriter, WeightStore


class _Runs(Protocol):
    def run(self, *, index: int, seed: int, out_path: None, options: dict[str, Any], meta: dict[str, Any]) -> Any: ...


def run_round(actor: _Runs, *, seed: int, block: int, episodes: int, need: int, early_stop: bool,
              options: dict[str, Any], on_episode: Callable[[], None] | None = None,
              block_size: int | None = None, first: int = 0) -> tuple[int, int]:
    """One round: the actor's current weights on ``episodes`` episodes of seed block ``block`` (of
    ``block_size`` episodes, None: ``episodes``) from its episode ``first``; with ``early_stop``, stop once the
    round has passed (``need`` successes) or can no longer pass. Returns (successes, episodes run)."""
    allowed = episodes - need
    size = episodes if block_size is None else block_size
    assert first + episodes <= size, (first, episodes, size)
    k = fails = ran = 0
    for j in range(first, first + episodes):
        r = actor.run(index=j, seed=validation_seed(seed, block, size, j), out_path=None, options=options,
                      meta={"phase": "validation"}).result
        ran += 1
        if on_episode is not None:
            on_episode()
        k += int(r.success)
        fails += int(not r.success)
        if early_stop and (fails > allowed or k >= need):
            break
    return k, ran


def run_validator(run_dir: pathlib.Path, *, watch_parent: bool = True) -> int:
    """The validator of ``run_dir`` until a stop flag, a stale learner heartbeat or a new parent."""
    run = RunDir(run_dir)
    spec = ActorSpec.read(run.actor_spec)
    torch.set_num_threads(1)
    actor = build_actor(spec.for_validation())  # before the first beat: the learner allows its startup time until then
    heartbeat = Heartbeat(run.validator_alive, period_s=spec.heartbeat_s)
    store = WeightStore(run.validation_request)
    reports = ReportWriter(run.validator_report)
    ppid = os.getppid() if watch_parent else None
    try:
        while True:
            heartbeat.beat()
            if learner_gone(run, spec.deadline_s, ppid):
                print("validator: the learner is gone; stopping", file=sys.stderr)
                return 0
            got = store.poll()
            if got is None:
                time.sleep(0.02)
                continue
            state, meta = got
            req = meta["control"]
            if req.get("stop"):
                return 0
            actor.load_weights(state)
            rounds = []
            for block in req["blocks"]:
                t = time.process_time()
                k, ran = run_round(actor, seed=int(req["seed"]), block=int(block), episodes=int(req["episodes"]),
                                   need=int(req["need"]), early_stop=True, options=req["options"],
                                   on_episode=heartbeat.beat)
                rounds.append({"block": int(block), "successes": k, "episodes": ran,
                               "seconds": time.process_time() - t})  # CPU: the budget's price
                if k < int(req["need"]):
                    break
            reports.write({"request": req["request"], "learner_steps": meta["learner_steps"], "rounds": rounds})
    except KeyboardInterrupt:
        return 0
    finally:
        reports.close()


class ValidatorProcess:
    """The learner's handle on the validator process of a run: a request goes out as a weight file, the
    process is started at the first one (and restarted when it dies or stalls), the verdict comes back as a
    report line."""

    def __init__(self, run: RunDir, deadline_s: float, startup_s: float) -> None:
        self.run, self.deadline_s, self.startup_s = run, deadline_s, startup_s
        self.requests = WeightStore(run.validation_request)
        self.verdicts = ReportTail(run.validator_report)
        self.proc: subprocess.Popen | None = None
        self.started = 0.0

    def send(self, weights: Weights, *, version: int, learner_steps: int, request: dict[str, Any]) -> bool:
        """Hand ``request`` (with the candidate's ``weights``) over; returns whether this started the process."""
        self.requests.publish(weights, version=version, learner_steps=learner_steps, control=request)
        if self.proc is not None:
            return False
        self.start()
        return True

    def start(self) -> subprocess.Popen:
        with open(self.run.validator_log, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "shield_data.training.system.validator",
                                          str(self.run.root)], stdout=log, stderr=subprocess.STDOUT,
                                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.started = time.monotonic()
        return self.proc

    def verdict(self, request_id: str) -> dict[str, Any] | None:
        """The verdict of request ``request_id`` if it has come (one a restarted validator repeated is skipped)."""
        for row in self.verdicts.read():
            if row.get("request") == request_id:
                return row
        return None

    def gone(self) -> str:
        """Why the process must be restarted (it exited, or its heartbeat is stale: killed then); "" while
        it lives and beats, or before it started."""
        if self.proc is None:
            return ""
        return gone(self.proc, self.started, self.run.validator_alive, self.deadline_s, self.startup_s)

    def stop(self) -> bool:
        """End the process; returns whether one was running."""
        if self.proc is None:
            return False
        end_process(self.proc)
        return True


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m shield_data.training.system.validator RUN_DIR", file=sys.stderr)
        return 2
    stop_on_sigterm()
    return run_validator(pathlib.Path(argv[0]))


if __name__ == "__main__":
    exit_now(main())
