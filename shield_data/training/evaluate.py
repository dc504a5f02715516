"""Evaluate a policy over N seeded episodes: k/n, Wilson 95% interval, insertion time; table and JSON."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

import numpy as np

from shield_data.errors import ConfigError
from shield_data.executors import Executor, ExecutorKind, check_executor_fields
from shield_data.files import write_atomic
from shield_data.progress import ProgressSink, StageAdvanced, StageFinished, StageStarted, emit
from shield_data.sim_collect.arm import ROBOTS
from shield_data.sim_collect.collector import (
    EpisodeSetup,
    episode_log_name,
    episode_runner,
    episode_seed,
    run_episode,
)
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import Policy


def wilson_interval(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion k/n."""
    if n <= 0:
        return (0.0, 1.0)
    p = k / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclasses.dataclass
class EvalConfig:
    """Evaluation of one policy on one task.

    Attributes:
        policy: ``scripted``, ``spiral`` (either with overrides, ``spiral:pitch=0.0007``) or a run directory.
        task: task name (``nist-usb``).
        episodes: number of evaluation episodes.
        seed: base seed; episode i uses a seed derived from (seed, i).
        out: where RESULTS.json goes (refuses to overwrite); None writes nothing.
        log_dir: if set, every evaluation episode is also logged to MCAP there.
        epsilon: reset perturbation bound (x, y, z m; rz rad) overriding the task's.
        condition: test condition (perturbation | rot45 | moving).
        robot: the plug's robot (``arm.ROBOTS``: iiwa | floating).
        sweep: run the perturbation-grid protocol instead of random resets.
        sweep_attempts: the sweep's insertions per grid point (the protocol's 10).
        sweep_max_offset: the sweep also ends beyond this x/y ring (m), a safety bound.
        sensor_noise: apply the env's default sensor noise (``sim_collect.noise.SensorNoise``).
        executor: where the episodes run: local (this machine's worker processes) | ray.
        workers: parallel workers (default: this machine's cores; with ray, the CPUs of a Ray started here).
        ray_address: with ``--executor ray``, the cluster to join: auto | HOST:PORT (default: start a Ray here).
    """

    policy: str
    task: str = "nist-usb"
    episodes: int = 200
    seed: int = 0
    out: pathlib.Path | None = None
    log_dir: pathlib.Path | None = None
    epsilon: tuple[float, float, float, float] | None = None
    condition: str = "perturbation"
    robot: str = "iiwa"
    sweep: bool = False
    sweep_attempts: int = 10
    sweep_max_offset: float = 0.01
    sensor_noise: bool = True
    executor: ExecutorKind = "local"
    workers: int | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        check_executor_fields(self.executor, self.workers, self.ray_address, prefix="")
        if self.episodes < 1:
            raise ConfigError("episodes", self.episodes, "must be >= 1")
        if self.robot not in ROBOTS:
            raise ConfigError("robot", self.robot, f"unknown robot; known: {', '.join(ROBOTS)}")
        if self.sweep_attempts < 1:
            raise ConfigError("sweep_attempts", self.sweep_attempts, "must be >= 1")
        if not (math.isfinite(self.sweep_max_offset) and self.sweep_max_offset >= 0):
            raise ConfigError("sweep_max_offset", self.sweep_max_offset, "must be a non-negative length (m)")


def evaluate_policy(env: InsertionEnv, policy: Policy, *, episodes: int, seed: int, policy_id: str,
                    log_dir: pathlib.Path | None = None, progress: ProgressSink | None = None,
                    stage: str | None = None, executor: Executor | None = None,
                    setup: EpisodeSetup | None = None) -> dict[str, Any]:
    """Run the episodes and summarise them (the RESULTS.json schema).

    ``progress`` gets ``StageStarted`` / ``StageAdvanced`` (per episode) / ``StageFinished`` events of the
    stage ``stage`` (default ``eval <policy_id>``). With a worker ``executor`` the episodes run in parallel,
    each worker building its env and policy from ``setup`` (which must describe ``env`` and ``policy``);
    episode i keeps its seed ``episode_seed(seed, i)`` and the summary is computed in episode order, so the
    results equal a single-process run's exactly."""
    stage = stage or f"eval {policy_id}"
    executor, build = episode_runner(env, policy, executor, setup)
    jobs = [{"index": i, "seed": episode_seed(seed, i), "policy_id": policy_id,
             "path": None if log_dir is None else str(pathlib.Path(log_dir) / episode_log_name(i))}
            for i in range(episodes)]
    if log_dir is not None:
        pathlib.Path(log_dir).mkdir(parents=True, exist_ok=True)
    emit(progress, StageStarted(stage, total=episodes, unit="ep"))
    outcomes: list[dict[str, Any]] = [{} for _ in range(episodes)]
    for done, (i, o) in enumerate(executor.map(build, _eval_job, jobs, progress=progress), 1):
        outcomes[i] = o
        emit(progress, StageAdvanced(stage, done=done, total=episodes))
    emit(progress, StageFinished(stage))
    succ_times = [o["time_s"] for o in outcomes if o["success"]]
    k = sum(o["success"] for o in outcomes)
    lo, hi = wilson_interval(k, episodes)
    return {
        "task": env.spec_task.name,
        "condition": env.condition,
        "policy": policy_id,
        "episodes": episodes,
        "successes": k,
        "success_rate": k / episodes,
        "wilson95": [lo, hi],
        "insertion_time_s": {"mean": float(np.mean(succ_times)) if succ_times else None,
                             "median": float(np.median(succ_times)) if succ_times else None},
        "epsilon": env.task.eps.tolist(),
        "seed": seed,
        "sim_faults": sum(o["sim_fault"] for o in outcomes),
        "per_episode": outcomes,
    }


def _eval_job(state: tuple[InsertionEnv, Policy], job: dict[str, Any]) -> dict[str, Any]:
    """One evaluation episode (in whichever process runs it): its outcome as plain values."""
    env, policy = state
    path = None if job["path"] is None else pathlib.Path(job["path"])
    r = run_episode(env, policy, seed=job["seed"], index=job["index"], out_path=path, policy_id=job["policy_id"])
    return {"seed": r.seed, "success": r.success, "steps": r.steps, "time_s": r.duration_s,
            "sim_fault": r.sim_fault}


def results_table(results: list[dict[str, Any]]) -> str:
    """A fixed-width table of several RESULTS dicts."""
    head = f"{'policy':<28} {'task':<10} {'k/n':>9} {'success':>8} {'wilson95':>15} {'t_mean':>7} {'t_med':>7}"
    lines = [head, "-" * len(head)]
    for r in results:
        t = r["insertion_time_s"]
        fmt = lambda v: f"{v:.2f}s" if v is not None else "-"  # noqa: E731
        name = r["policy"] if len(r["policy"]) <= 28 else "…" + r["policy"][-27:]
        lines.append(f"{name:<28} {r['task']:<10} {r['successes']:>4}/{r['episodes']:<4} "
                     f"{100 * r['success_rate']:>7.1f}% [{100 * r['wilson95'][0]:5.1f},{100 * r['wilson95'][1]:5.1f}]% "
                     f"{fmt(t['mean']):>7} {fmt(t['median']):>7}")
    return "\n".join(lines)


def write_results(results: dict[str, Any], out: pathlib.Path) -> None:
    out = pathlib.Path(out)
    if out.exists():
        from shield_data.errors import ShieldDataError

        raise ShieldDataError(f"{out}: exists already, not overwriting")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, json.dumps(results, indent=1))
