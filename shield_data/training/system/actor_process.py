"""An actor process of the asynchronous trainer: ``python -m shield_data.training.system.actor_process RUN_DIR ID``.

It reads the run's actor spec (``live/actor_spec.json``, written by the learner), then loops: take the
latest published weights and control block (``transport.WeightStore``), roll out one episode in its own
sim with the corrector, log it to ``online_logs/episode_NNNNNN.mcap``, report it (``actors/actor_ID.jsonl``).
Episode indices are ``ID, ID + N, ...`` above the spec's start index, skipping any whose log exists, so a
restarted actor rejoins without overwriting anything. It stops on the control block's stop flag, when the
learner's heartbeat goes stale (a dead learner), or on SIGINT/SIGTERM, finishing its open log as aborted.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import signal
import sys
import time
from typing import Any

import torch

from shield_data.sim_collect.collector import episode_log_name, episode_seed
from shield_data.training.system.transport import Heartbeat, ReportWriter, WeightStore

SPEC = "live/actor_spec.json"
WEIGHTS = "live/actor.safetensors"
LEARNER_ALIVE = "live/learner.alive"


def actor_alive(run_dir: pathlib.Path, actor_id: int) -> pathlib.Path:
    return run_dir / "live" / f"actor_{actor_id}.alive"


def actor_report(run_dir: pathlib.Path, actor_id: int) -> pathlib.Path:
    return run_dir / "actors" / f"actor_{actor_id}.jsonl"


class _Beating:
    """Wraps a policy: touches the heartbeat at every step (rate-limited), so a stall shows mid-episode."""

    def __init__(self, inner: Any, heartbeat: Heartbeat) -> None:
        self.inner, self.heartbeat = inner, heartbeat
        self.name = inner.name
        self.modality = getattr(inner, "modality", None)

    def reset(self, rng, info) -> None:
        self.inner.reset(rng, info)

    def act(self, obs, info):
        self.heartbeat.beat()
        return self.inner.act(obs, info)


def build_actor(spec: dict[str, Any]):
    """The env, network and EpisodeActor an actor spec describes (also used by the learner's validation)."""
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.actor import EpisodeActor, make_corrector
    from shield_data.training.agents.registry import actor_network
    from shield_data.training.data.features import Featurizer

    task = get_task(spec["task"])
    if spec.get("epsilon") is not None:
        task = task.replace(epsilon=tuple(spec["epsilon"]))
    vae = None
    if spec.get("vae"):
        from shield_data.training.data.vae import load_vae

        vae = load_vae(pathlib.Path(spec["vae"]))
    featurizer = Featurizer(spec["modality"], vae, frame=spec.get("obs_frame", "reset"), origin=spec.get("obs_origin"))
    env = InsertionEnv(task, spec["modality"], robot=spec["robot"], condition=spec["condition"],
                       sensor_noise=spec["sensor_noise"])
    network = actor_network(spec)  # the run's algo's acting network (DDPG's actor, SAC's mean action)
    corrector = make_corrector(spec.get("corrector", "none"), task)
    return EpisodeActor(env, network, featurizer, corrector=corrector, policy_id=spec["policy_id"],
                        noise=spec.get("noise", 0.0))


def run_actor(run_dir: pathlib.Path, actor_id: int, *, watch_parent: bool = True) -> int:
    """Actor ``actor_id`` of ``run_dir`` until the stop flag or a stale learner heartbeat; ``watch_parent``
    also stops it when its parent process changes (a subprocess of the learner; off in a Ray worker, whose
    parent is Ray's: there the heartbeat and the stop flag alone end it)."""
    from shield_data.training.acting.actor import open_teleop, takeovers_allowed

    run_dir = pathlib.Path(run_dir)
    spec = json.loads((run_dir / SPEC).read_text())
    torch.set_num_threads(1)
    n_actors, deadline = int(spec["actors"]), float(spec["deadline_s"])
    # built before the first beat: until then the learner allows its longer STARTUP_S (imports and the sim;
    # a SAC run's network imports LeRobot's policies, which alone can take longer than the deadline)
    actor = build_actor(spec)
    heartbeat = Heartbeat(actor_alive(run_dir, actor_id), period_s=float(spec.get("heartbeat_s", 0.5)))
    actor.policy = _Beating(actor.policy, heartbeat)
    stack = contextlib.ExitStack()
    if spec.get("corrector") == "teleop":  # a person at this actor's viewer corrects it
        open_teleop(actor, stack)
    store = WeightStore(run_dir / WEIGHTS)
    reports = ReportWriter(actor_report(run_dir, actor_id))
    logs = run_dir / "online_logs"
    logs.mkdir(parents=True, exist_ok=True)
    ppid = os.getppid()
    index = int(spec["start_index"]) + actor_id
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
            if (watch_parent and os.getppid() != ppid) or Heartbeat.age(run_dir / LEARNER_ALIVE) > deadline:
                print(f"actor {actor_id}: the learner is gone; stopping", file=sys.stderr)
                return 0
            if control is None:  # no weights yet
                time.sleep(0.05)
                continue
            allowed = control.get("allowed_env_steps")
            if allowed is not None and control["env_steps"] + sent > allowed:  # the learner is behind: wait
                time.sleep(0.005)
                continue
            while (logs / episode_log_name(index)).exists():
                index += n_actors
            if index >= control.get("max_episodes", float("inf")):  # the run's last episode is taken: wait
                time.sleep(0.05)
                continue
            seed = episode_seed(int(spec["seed"]) + 1_000_003, index)
            meta = {"learner_steps": learner_steps, "phase": "online", "curriculum_level": control["level"],
                    "actor": actor_id, "weights_version": version}
            out = actor.run(index=index, seed=seed, out_path=logs / episode_log_name(index),
                            options=control["options"], meta=meta, takeovers_left=takeovers_allowed(control, actor_id, taken))
            reports.write(out.report_row(level=control["level"], options=control["options"], version=version,
                                         learner_steps=learner_steps, actor=actor_id))
            sent += out.result.steps
            taken += out.takeovers
            index += n_actors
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

    def _stop(signum, frame):  # SIGTERM: leave like Ctrl-C, finishing the open log as aborted
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _stop)
    return run_actor(pathlib.Path(argv[0]), int(argv[1]))


if __name__ == "__main__":
    sys.exit(main())
