"""Run a policy in the insertion env and log every episode to its own MCAP file."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from shield_data import schema
from shield_data.episode import Episode
from shield_data.errors import ConfigError, LogError, LogExistsError
from shield_data.executors import Executor, InProcess, in_process
from shield_data.logs import EpisodeBuffer, EpisodeSink, EpisodeWriter, FanOutSink, TimedSink
from shield_data.progress import ProgressSink, StageAdvanced, StageFinished, StageStarted, emit
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.observation import CAMERA_NAME
from shield_data.sim_collect.policies import SCRIPTED_POLICIES, Policy, is_scripted, make_scripted_policy
from shield_data.sim_collect.tasks import TaskSpec, get_task

LOG_CHUNK_BYTES = 32 * 1024
"""MCAP chunk size of collected logs: about 30 control steps, the most a kill -9 can lose."""


def episode_seed(seed: int, index: int) -> int:
    """A well-mixed 32-bit seed for episode ``index`` of a run seeded with ``seed``."""
    return int(np.random.SeedSequence([seed, index]).generate_state(1)[0])


@dataclasses.dataclass
class EpisodeResult:
    """What a finished episode reports to the caller (the log holds the rest)."""

    index: int
    seed: int
    success: bool
    steps: int
    duration_s: float
    terminated: bool
    truncated: bool
    sim_fault: bool
    path: pathlib.Path | None
    episode: Episode | None = None
    insertion_time_s: float | None = None
    log_cpu_s: float = dataclasses.field(default=0.0, compare=False)
    """CPU seconds its MCAP log took to write (0 unlogged, or kept from an earlier run): a measurement, not
    part of the result (two runs of one episode compare equal)"""


@dataclasses.dataclass(frozen=True)
class EpisodeSetup:
    """How a worker process builds a run's env and policy: plain values only, nothing live is sent to it.

    It must describe the env and policy the caller built for itself (the CLI builds both from the same
    fields), so that every episode runs the same wherever it runs.

    Attributes:
        task: task name (``sim_collect.tasks``).
        policy: ``scripted`` | ``spiral`` | a training run directory.
        epsilon: reset perturbation bound overriding the task's.
        modality: the env's observation modality (None: the policy's, else the task's).
        robot: the plug's robot.
        condition: the test condition.
        camera: the env's ``camera`` argument.
        sensor_noise: the env's ``sensor_noise`` argument.
        policy_loader: loads a policy that is not scripted, ``(spec, task) -> (policy, policy id)`` (e.g.
            ``training.acting.policy.resolve_policy``); a module-level function, sent by reference.
    """

    task: str
    policy: str
    epsilon: tuple[float, float, float, float] | None = None
    modality: str | None = None
    robot: str = "iiwa"
    condition: str = "perturbation"
    camera: bool | None = None
    sensor_noise: bool | None = True
    policy_loader: Callable[[str, TaskSpec], tuple[Policy, str]] | None = None

    def __post_init__(self) -> None:
        if self.policy_loader is None and not is_scripted(self.policy):
            raise ConfigError("policy", self.policy, f"needs a policy_loader (not one of {SCRIPTED_POLICIES})")

    def build(self) -> tuple[InsertionEnv, Policy]:
        """The env and policy (called once in each worker process)."""
        task = get_task(self.task)
        if self.epsilon is not None:
            task = task.replace(epsilon=tuple(self.epsilon))
        if self.policy_loader is None:
            policy = make_scripted_policy(self.policy, task)
        else:
            policy, _ = self.policy_loader(self.policy, task)
        env = InsertionEnv(task, self.modality or getattr(policy, "modality", None), robot=self.robot,
                           condition=self.condition, camera=self.camera, sensor_noise=self.sensor_noise)
        return env, policy

    __call__ = build


def run_episode(env: InsertionEnv, policy: Policy, *, seed: int, index: int = 0,
                out_path: pathlib.Path | None = None, policy_id: str | None = None,
                options: dict[str, Any] | None = None, keep: bool = False,
                extra_meta: dict[str, Any] | None = None) -> EpisodeResult:
    """Run one episode; log it to ``out_path`` (MCAP) if given; return its result (and arrays if ``keep``).

    When the env renders its camera (``info["image"]``), every state's frame is logged on
    ``/wrist_camera/image/compressed`` and kept as ``episode.images["wrist"]``."""
    obs, info = env.reset(seed=seed, options=options)
    meta = env.episode_meta()
    # the reset pose (base frame) beside the reset info: what a learned policy observing the base frame needs
    policy.reset(np.random.default_rng([seed, 1]), {**info, "reset_pose": meta["reset_pose"]})
    meta.update(seed=seed, episode_index=index, policy=policy_id or policy.name, source="sim",
                action_names=schema.ACTION_NAMES_XYZRZ, state_names=schema.STATE_NAMES,
                log_format=schema.LOG_FORMAT_VERSION, **(extra_meta or {}))
    # One road: every write goes to the episode's sinks, the MCAP log and/or the in-memory buffer, whose
    # Episode is built by the same builder the log reader uses.
    sinks: list[EpisodeSink] = []
    log: TimedSink | None = None
    if out_path is not None:
        t = time.process_time()
        writer = EpisodeWriter(out_path, meta_start=meta, chunk_size=LOG_CHUNK_BYTES, start_time_ns=env.t_ns)
        log = TimedSink(writer, time.process_time() - t)
        sinks.append(log)
    buffer = EpisodeBuffer(meta_start=meta, where=out_path or f"episode {index} (seed {seed})") if keep else None
    if buffer is not None:
        sinks.append(buffer)
    sink: EpisodeSink | None = sinks[0] if len(sinks) == 1 else FanOutSink(*sinks) if sinks else None

    def record_state(t_ns: int, info: dict[str, Any]) -> None:
        if sink is None:
            return
        state, image = info["state"], info.get("image")
        sink.write_state(t_ns, state[0:6], env.tcp_pose_abs(), state[6:12], state[12:18])
        if image is not None:
            sink.write_image(t_ns, image, camera=CAMERA_NAME)

    term = trunc = False
    try:
        record_state(env.t_ns, info)
        while True:
            action, source = policy.act(obs, info)
            t_ns = env.t_ns
            obs, reward, term, trunc, info = env.step(action)
            if sink is not None:
                sink.write_step(t_ns, action, schema.ACTION_NAMES_XYZRZ, env.last_cmd, source)
                sink.write_label(env.t_ns, reward, term, trunc)
            record_state(env.t_ns, info)
            if term or trunc:
                break
    except BaseException as exc:
        if sink is not None:
            sink.finish({"aborted": True, "error": repr(exc)})
        raise
    end = {"success": bool(info["success"]), "steps": info["step"], "terminated": term, "truncated": trunc,
           "sim_fault": bool(info["sim_fault"]), "workspace_exit": bool(info.get("workspace_exit")),
           "force_limit": bool(info.get("force_limit")), "duration_s": info["step"] / env.spec_task.control_hz,
           "insertion_time_s": info.get("insertion_time_s")}
    if info.get("sim_fault_reason"):
        end["sim_fault_reason"] = info["sim_fault_reason"]
    if sink is not None:
        sink.finish(end)
    ep = buffer.episode if buffer is not None else None
    return EpisodeResult(index=index, seed=seed, success=end["success"], steps=end["steps"],
                         duration_s=end["duration_s"], terminated=term, truncated=trunc,
                         sim_fault=end["sim_fault"], path=out_path, episode=ep,
                         insertion_time_s=end["insertion_time_s"], log_cpu_s=0.0 if log is None else log.cpu_s)


def _result_dict(r: EpisodeResult) -> dict[str, Any]:
    """An EpisodeResult as plain values (what a worker sends back; no arrays)."""
    return {f.name: getattr(r, f.name) for f in dataclasses.fields(r) if f.name not in ("episode", "path")} | {
        "path": None if r.path is None else str(r.path)}


def _result_from_dict(d: dict[str, Any]) -> EpisodeResult:
    return EpisodeResult(**{**d, "path": None if d["path"] is None else pathlib.Path(d["path"])})


def episode_runner(env: InsertionEnv, policy: Policy, executor: Executor | None,
                   setup: EpisodeSetup | None) -> tuple[Executor, Callable[[], tuple[InsertionEnv, Policy]]]:
    """The executor and what its workers build their state from: in this process, the caller's env and
    policy themselves; in worker processes, ``setup`` (required)."""
    if in_process(executor):
        return InProcess(), lambda: (env, policy)
    if setup is None:
        raise ConfigError("setup", None, "a worker executor needs the EpisodeSetup its workers build from")
    assert executor is not None
    return executor, setup


def _collect_job(state: tuple[InsertionEnv, Policy], job: dict[str, Any]) -> dict[str, Any]:
    """One episode of :func:`collect`: keep its complete log if there is one, else run and log it."""
    env, policy = state
    path, seed_i, idx, pid = pathlib.Path(job["path"]), job["seed"], job["index"], job["policy_id"]
    if path.exists():
        kept = _resume_existing(path, seed=seed_i, policy_id=pid, task=env.spec_task.name,
                                condition=getattr(env, "condition", "perturbation"))
        if kept is not None:
            return _result_dict(kept)
    return _result_dict(run_episode(env, policy, seed=seed_i, index=idx, out_path=path, policy_id=pid))


def episode_log_name(index: int) -> str:
    return f"episode_{index:06d}.mcap"


def _resume_existing(path: pathlib.Path, *, seed: int, policy_id: str, task: str,
                     condition: str = "perturbation") -> EpisodeResult | None:
    """An existing log of the same episode: keep it if complete; set an incomplete one aside (a killed run)
    and return None so it is collected again. A log of a different episode is never overwritten."""
    from shield_data.logs import read_episode

    try:
        ep = read_episode(path, allow_incomplete=True)
    except LogError:
        ep = None
    if ep is not None:
        m = ep.meta
        same = (m.get("seed") == seed and m.get("policy") == policy_id and m.get("task") == task
                and m.get("condition", "perturbation") == condition)
        if not same:
            raise LogExistsError(path)
        if ep.complete and not m.get("aborted"):
            return EpisodeResult(index=int(m.get("episode_index", 0)), seed=seed, success=ep.success,
                                 steps=ep.num_steps, duration_s=float(m.get("duration_s", 0.0)),
                                 terminated=bool(m.get("terminated")), truncated=bool(m.get("truncated")),
                                 sim_fault=bool(m.get("sim_fault")), path=path,
                                 insertion_time_s=m.get("insertion_time_s"))
    aside = path.with_name(path.name + f".incomplete-{int(time.time())}")
    path.rename(aside)
    return None


def collect(env: InsertionEnv, policy: Policy, *, episodes: int, seed: int, out_dir: pathlib.Path,
            policy_id: str | None = None, first_index: int = 0, command: str | None = None,
            progress: ProgressSink | None = None, executor: Executor | None = None,
            setup: EpisodeSetup | None = None) -> list[EpisodeResult]:
    """Run ``episodes`` episodes and write ``out_dir/episode_NNNNNN.mcap`` for each.

    Rerunning the same command after a crash resumes: complete logs of the same episodes are kept, an
    incomplete one is set aside as ``*.mcap.incomplete-<time>`` and collected again (the sim is
    deterministic, so the result equals an uninterrupted run). Logs of other episodes are never
    overwritten (LogExistsError). ``progress`` gets the ``collect`` stage's events, one per episode.

    With a worker ``executor`` (``executors.make_executor``) the episodes run in parallel, each worker
    building its own env and policy from ``setup`` and writing its episodes' logs itself; every episode
    keeps its seed ``episode_seed(seed, index)``, so logs and results equal a single-process run's."""
    if episodes < 1:
        raise ConfigError("episodes", episodes, "must be >= 1")
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pid = policy_id or policy.name
    jobs = [{"index": first_index + i, "seed": episode_seed(seed, first_index + i), "policy_id": pid,
             "path": str(out_dir / episode_log_name(first_index + i))} for i in range(episodes)]
    executor, build = episode_runner(env, policy, executor, setup)
    emit(progress, StageStarted("collect", total=episodes, unit="ep"))
    results: list[EpisodeResult] = [None] * episodes  # type: ignore[list-item]  # filled by index
    for done, (i, r) in enumerate(executor.map(build, _collect_job, jobs, progress=progress), 1):
        results[i] = _result_from_dict(r)
        emit(progress, StageAdvanced("collect", done=done, total=episodes))
    emit(progress, StageFinished("collect"))
    summary = {"episodes": len(results), "successes": sum(r.success for r in results), "seed": seed,
               "policy": policy_id or policy.name, "task": env.spec_task.name,
               "condition": getattr(env, "condition", "perturbation"), "written": time.time(), "command": command,
               "first_index": first_index}
    write_collect_record(out_dir, first_index, summary)
    return results


def write_collect_record(out_dir: pathlib.Path, first_index: int, record: dict[str, Any]) -> pathlib.Path:
    """Write ``record`` as a new ``collect_NNNNNN.json`` (``collect_NNNNNN-K.json`` when a run with the same
    first index already wrote one, as a resumed run does); an existing record is never overwritten.

    The JSON is written to a temporary file and hard-linked into place, so a record is whole or absent."""
    out_dir = pathlib.Path(out_dir)
    tmp = out_dir / f".collect_{first_index:06d}.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(record, indent=1))
    try:
        for k in itertools.count():
            path = out_dir / (f"collect_{first_index:06d}.json" if k == 0 else f"collect_{first_index:06d}-{k}.json")
            try:
                os.link(tmp, path)  # fails if the name exists: exclusive and atomic
            except FileExistsError:
                continue
            return path
    finally:
        tmp.unlink(missing_ok=True)
    raise AssertionError("unreachable")  # itertools.count() never ends
