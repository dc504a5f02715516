"""Validation of candidate weights on held-out seeds, and the asynchronous trainer's validator process:
``python -m shield_data.training.system.validator RUN_DIR``.

The validation itself (``run_round``) is one function whichever process runs it: the synchronous loop and
the learner's final selection call it in place, the validator process calls it for the asynchronous loop,
so the learner keeps updating while a candidate is checked (Acme's evaluator beside the actors). Episode j
of seed block b is seeded ``episode_seed(seed + VALIDATION_SEED_OFFSET, b * n + j)`` in both.

The process reads the run's actor spec (``live/actor_spec.json``) and builds its own sim and network
without corrector or noise. It then loops: take a validation request (``live/validation.safetensors``:
the candidate's tensors, and in its metadata the request id, the seed blocks of its rounds, the episodes
per round and the successes a round needs), run the rounds, stopping at the first failed round, and
append one JSON line per request to ``actors/validator.jsonl``. Nothing is pickled. It stops on the
request's stop flag, when the learner's heartbeat goes stale or its parent changes, or on SIGTERM.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import torch

from shield_data.sim_collect.collector import episode_seed
from shield_data.training.system.actor_process import LEARNER_ALIVE, SPEC, build_actor
from shield_data.training.system.transport import Heartbeat, ReportWriter, WeightStore

VALIDATION_SEED_OFFSET = 2_000_003
"""Episode j of validation block b (``validation_episodes`` n each): ``episode_seed(s + VALIDATION_SEED_OFFSET,
b * n + j)``; disjoint from the training stream and from evaluation seeds, which the caller chooses
(``shield-data eval --seed``). Each validation takes the next block."""
REQUEST = "live/validation.safetensors"
ALIVE = "live/validator.alive"
REPORT = "actors/validator.jsonl"
LOG = "actors/validator.log"


def validation_actor(spec: dict[str, Any]):
    """The EpisodeActor a validation runs: the run's actor spec without corrector or exploration noise."""
    return build_actor({**spec, "corrector": "none", "noise": 0.0})


def run_round(actor: Any, *, seed: int, block: int, episodes: int, need: int, early_stop: bool,
              options: dict[str, Any], on_episode: Callable[[], None] | None = None) -> tuple[int, int]:
    """One round: the actor's current weights on seed block ``block`` of ``episodes`` episodes; with
    ``early_stop``, stop once the round has passed (``need`` successes) or can no longer pass. Returns
    (successes, episodes run)."""
    allowed = episodes - need
    k = fails = ran = 0
    for j in range(episodes):
        r = actor.run(index=j, seed=episode_seed(seed + VALIDATION_SEED_OFFSET, block * episodes + j), out_path=None,
                      options=options, meta={"phase": "validation"}).result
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
    run_dir = pathlib.Path(run_dir)
    spec = json.loads((run_dir / SPEC).read_text())
    torch.set_num_threads(1)
    deadline = float(spec["deadline_s"])
    actor = validation_actor(spec)  # before the first beat: the learner allows its startup time until then
    heartbeat = Heartbeat(run_dir / ALIVE, period_s=float(spec.get("heartbeat_s", 0.5)))
    store = WeightStore(run_dir / REQUEST)
    reports = ReportWriter(run_dir / REPORT)
    ppid = os.getppid()
    try:
        while True:
            heartbeat.beat()
            if (watch_parent and os.getppid() != ppid) or Heartbeat.age(run_dir / LEARNER_ALIVE) > deadline:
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
                t = time.perf_counter()
                k, ran = run_round(actor, seed=int(req["seed"]), block=int(block), episodes=int(req["episodes"]),
                                   need=int(req["need"]), early_stop=True, options=req["options"],
                                   on_episode=heartbeat.beat)
                rounds.append({"block": int(block), "successes": k, "episodes": ran,
                               "seconds": time.perf_counter() - t})
                if k < int(req["need"]):
                    break
            reports.write({"request": req["request"], "learner_steps": meta["learner_steps"], "rounds": rounds})
    except KeyboardInterrupt:
        return 0
    finally:
        reports.close()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m shield_data.training.system.validator RUN_DIR", file=sys.stderr)
        return 2

    def _stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    return run_validator(pathlib.Path(argv[0]))


if __name__ == "__main__":
    sys.exit(main())
