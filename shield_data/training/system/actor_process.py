"""An actor process of the asynchronous trainer: ``python -m shield_data.training.system.actor_process RUN_DIR ID``.

It reads the run's actor spec (``RunDir.actor_spec``, written by the learner), then loops: take the latest
published weights and control block (``transport.WeightStore``), roll out one episode in its own sim with
the corrector, log it to ``online_logs/episode_NNNNNN.mcap``, report it (``actors/actor_ID.jsonl``).
Episode indices are ``ID, ID + N, ...`` above the spec's start index, skipping any whose log exists, so a
restarted actor rejoins without overwriting anything. It stops on the control block's stop flag, when the
learner's heartbeat goes stale (a dead learner), or on SIGINT/SIGTERM, finishing its open log as aborted.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import signal
import sys
import time
from typing import Any

import numpy as np
import torch

from shield_data.sim_collect.policies import Policy
from shield_data.training.acting.corrector import takeovers_allowed, viewer_teleop
from shield_data.training.run_dir import RunDir
from shield_data.training.system.actor_spec import ActorSpec, build_actor
from shield_data.training.system.seeds import online_seed
from shield_data.training.system.transport import Heartbeat, ReportWriter, WeightStore


class _Beating:
    """Wraps a policy: touches the heartbeat at every step (rate-limited), so a stall shows mid-episode."""

    def __init__(self, inner: Policy, heartbeat: Heartbeat) -> None:
        self.inner, self.heartbeat = inner, heartbeat
        self.name = inner.name
        self.modality = getattr(inner, "modality", None)

    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None:
        self.inner.reset(rng, info)

    def act(self, obs: Any, info: dict[str, Any]) -> Any:
        self.heartbeat.beat()
        return self.inner.act(obs, info)


def learner_gone(run: RunDir, deadline_s: float, ppid: int | None) -> bool:
    """Whether the learner of ``run`` is gone: its heartbeat older than ``deadline_s``, or (``ppid``: a
    subprocess of it) this process's parent changed."""
    return (ppid is not None and os.getppid() != ppid) or Heartbeat.age(run.learner_alive) > deadline_s


def run_actor(run_dir: pathlib.Path, actor_id: int, *, watch_parent: bool = True) -> int:
    """Actor ``actor_id`` of ``run_dir`` until the stop flag or a stale learner heartbeat; ``watch_parent``
    also stops it when its parent process changes (a subprocess of the learner; off in a Ray worker, whose
    parent is Ray's: there the heartbeat and the stop flag alone end it)."""
    run = RunDir(run_dir)
    spec = ActorSpec.read(run.actor_spec)
    torch.set_num_threads(1)
    # built before the first beat: until then the learner allows its longer STARTUP_S (imports and the sim;
    # a SAC run's network imports LeRobot's policies, which alone can take longer than the deadline)
    actor = build_actor(spec)
    heartbeat = Heartbeat(run.actor_alive(actor_id), period_s=spec.heartbeat_s)
    actor.policy = _Beating(actor.policy, heartbeat)
    stack = contextlib.ExitStack()
    if spec.corrector == "teleop":  # a person at this actor's viewer corrects it
        actor.corrector = viewer_teleop(actor.env, stack)
    store = WeightStore(run.weights)
    reports = ReportWriter(run.actor_report(actor_id))
    run.online_logs.mkdir(parents=True, exist_ok=True)
    ppid = os.getppid() if watch_parent else None
    index = spec.start_index + actor_id
    control: dict[str, Any] | None = None
    version = -1
    learner_steps = 0
    sent = 0  # env steps this actor produced since the weights it holds were published
    taken = 0  # this actor's takeovers, as it counts them (the learner's count may lag)
    try:
        while True:
            heartbeat.beat()
            got = store.poll()
            if got is not None:
                state, meta = got
                actor.load_weights(state)
                control, version, learner_steps = meta["control"], meta["version"], meta["learner_steps"]
                sent = 0
                if control.get("takeovers_counted") is not None:  # a restarted actor: its earlier takeovers
                    taken = max(taken, control["takeovers_counted"][actor_id])
            if control is not None and control.get("stop"):
                return 0
            if learner_gone(run, spec.deadline_s, ppid):
                print(f"actor {actor_id}: the learner is gone; stopping", file=sys.stderr)
                return 0
            if control is None:  # no weights yet
                time.sleep(0.05)
                continue
            allowed = control.get("allowed_env_steps")
            if allowed is not None and control["env_steps"] + sent > allowed:  # the learner is behind: wait
                time.sleep(0.005)
                continue
            while run.online_log(index).exists():
                index += spec.actors
            if index >= control.get("max_episodes", float("inf")):  # the run's last episode is taken: wait
                time.sleep(0.05)
                continue
            meta = {"learner_steps": learner_steps, "phase": "online", "curriculum_level": control["level"],
                    "actor": actor_id, "weights_version": version}
            out = actor.run(index=index, seed=online_seed(spec.seed, index), out_path=run.online_log(index),
                            options=control["options"], meta=meta, takeovers_left=takeovers_allowed(control, actor_id, taken))
            reports.write(out.report_row(level=control["level"], options=control["options"], version=version,
                                         learner_steps=learner_steps, actor=actor_id))
            sent += out.result.steps
            taken += out.takeovers
            index += spec.actors
    except KeyboardInterrupt:
        return 0
    finally:
        reports.close()
        stack.close()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print("usage: python -m shield_data.training.system.actor_process RUN_DIR ACTOR_ID", file=sys.stderr)
        return 2
    stop_on_sigterm()
    return run_actor(pathlib.Path(argv[0]), int(argv[1]))


def exit_now(rc: int) -> None:
    """Leave the process with ``rc`` once its files are closed, skipping the interpreter's teardown: freeing
    torch and MuJoCo costs an actor process about 0.6 CPU-s, which the run's CPU budget would pay at every
    stop (its logs and reports are closed by then; only stdout and stderr need a flush)."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def stop_on_sigterm() -> None:
    """SIGTERM leaves like Ctrl-C (an actor finishes its open log as aborted)."""

    def _stop(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)


if __name__ == "__main__":
    exit_now(main())
