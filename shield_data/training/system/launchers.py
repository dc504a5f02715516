"""Where the asynchronous trainer's actors run: local subprocesses, or Ray actors on a Ray cluster.

A launcher starts actor ``ID`` of a run directory and hands back a handle with the part of the
``subprocess.Popen`` interface the learner uses (``poll``, ``kill``, ``terminate``, ``wait``, ``returncode``,
``pid``); every call on it returns at once or within a bounded time, so the learner never blocks on an actor.
Liveness stays the heartbeat files under ``live/`` (:func:`gone`, which ``AsyncLoop.check_actors`` asks). Either
way the actor is ``actor_process.run_actor(RUN_DIR, ID)``, and weights, episodes and reports move through files under the run
directory exactly as with subprocesses: nothing but the run directory's path and the actor id is sent to an
actor (no pickle of a network, a config or a dataset).

* ``SubprocessLauncher`` (``--executor local``): ``python -m shield_data.training.system.actor_process RUN_DIR ID``,
  its output in ``actors/actor_ID.log``.
* ``RayLauncher`` (``--executor ray``): one Ray actor (one CPU) per actor id, whose ``run`` method runs
  ``run_actor``. A lost actor (its worker killed, its node lost) is restarted by Ray (``max_restarts``) and the
  learner submits ``run`` again on the restarted actor; once an actor has used its restarts, a fresh one takes
  its place. On a cluster, the run directory must be on a filesystem every node sees at the same path.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import subprocess
import sys
import time
from typing import TYPE_CHECKING, Any, Protocol

from shield_data.executors import import_ray
from shield_data.training.run_dir import RunDir
from shield_data.training.system.transport import Heartbeat

if TYPE_CHECKING:
    from shield_data.training.config import TrainConfig

RAY_MAX_RESTARTS = 1000
"""Ray restarts of one actor before a fresh actor replaces it (the learner's own restarts are not capped)."""
_RAY_WAIT_S = 5.0
"""The longest a handle's ``wait`` waits for a Ray actor (the learner never blocks longer on one)."""


class ActorHandle(Protocol):
    """One started actor: what ``AsyncLoop`` needs of a ``subprocess.Popen``."""

    pid: int | None
    """A process id on this machine whose CPU time counts toward ``--cpu-minutes`` (None: unknown)."""
    returncode: int | None

    def poll(self) -> int | None: ...
    def kill(self) -> None: ...
    def terminate(self) -> None: ...
    def wait(self, timeout: float | None = None) -> int | None: ...


class Launcher(Protocol):
    def start(self, actor_id: int) -> ActorHandle:
        """Start (or restart) actor ``actor_id`` of the run."""
        ...

    def close(self) -> None:
        """Release what the launcher holds (a Ray it started); the actors have been ended."""
        ...


# ------------------------------------------------------------------------------------------ subprocesses
class SubprocessLauncher:
    """Each actor is ``python -m shield_data.training.system.actor_process RUN_DIR ID``, a child of this process."""

    def __init__(self, run_dir: pathlib.Path) -> None:
        self.run_dir = pathlib.Path(run_dir)

    def start(self, actor_id: int) -> subprocess.Popen:
        out = self.run_dir
        log = open(RunDir(out).actor_log(actor_id), "ab")
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        try:
            return subprocess.Popen([sys.executable, "-m", "shield_data.training.system.actor_process", str(out),
                                     str(actor_id)], stdout=log, stderr=subprocess.STDOUT, env=env)
        finally:
            log.close()

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------------------------- Ray
class RayActorBody:
    """The body of a Ray actor (made remote by ``RayLauncher``): actor ``actor_id`` of ``run_dir``.

    Only a path and an int reach it; it reads the spec, weights and control block from the run directory."""

    def __init__(self, run_dir: str, actor_id: int) -> None:
        self.run_dir, self.actor_id = run_dir, int(actor_id)

    def pid(self) -> int:
        """This actor's worker process id (on its node)."""
        return os.getpid()

    def node_id(self) -> str:
        import ray

        return ray.get_runtime_context().get_node_id()

    def run(self) -> int:
        """``run_actor`` until the stop flag or a stale learner heartbeat; its output into ``actors/actor_ID.log``.

        The worker's parent is Ray's, not the learner, so the parent check of a subprocess actor is off."""
        from shield_data.training.system.actor_process import run_actor

        log = RunDir(self.run_dir).actor_log(self.actor_id)
        with open(log, "a", buffering=1) as fh, contextlib.redirect_stdout(fh), contextlib.redirect_stderr(fh):
            print(f"actor {self.actor_id}: Ray worker pid {os.getpid()}")
            return run_actor(pathlib.Path(self.run_dir), self.actor_id, watch_parent=False)


class RayActorHandle:
    """A ``run`` call in flight on a Ray actor, seen through ``Popen``'s interface, without blocking.

    ``pid`` is None: the worker may be on another machine, so its CPU time is not counted here."""

    pid: int | None = None

    def __init__(self, ray: Any, actor: Any) -> None:
        self._ray, self.actor = ray, actor
        self._pid_ref = actor.pid.remote()  # answered before run starts (an actor runs its calls in order)
        self._ref = actor.run.remote()
        self.returncode: int | None = None
        self.error: str | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            ready, _ = self._ray.wait([self._ref], timeout=0)
            if ready:
                try:
                    self.returncode = int(self._ray.get(self._ref, timeout=0))
                except Exception as exc:  # noqa: BLE001 - the actor died (RayActorError) or run raised
                    self.error = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}"
                    self.returncode = -1
        return self.returncode

    def kill(self) -> None:
        """End the worker now; Ray restarts the actor (the learner then calls ``run`` on it again)."""
        self._ray.kill(self.actor, no_restart=False)
        if self.returncode is None:
            self.returncode = -9

    def terminate(self) -> None:
        """End the actor for good (the run is shutting down)."""
        self._ray.kill(self.actor, no_restart=True)
        if self.returncode is None:
            self.returncode = -15

    def wait(self, timeout: float | None = None) -> int | None:
        limit = _RAY_WAIT_S if timeout is None else min(timeout, _RAY_WAIT_S)
        t = time.monotonic()
        while self.poll() is None and time.monotonic() - t < limit:
            time.sleep(0.02)
        return self.returncode

    def worker_pid(self, timeout: float = 30.0) -> int:
        """The worker process id of this run of the actor (blocking, for tests and tools)."""
        return int(self._ray.get(self._pid_ref, timeout=timeout))


class RayLauncher:
    """Actors as Ray actors on the cluster at ``address`` (None: this process's Ray, or a private one here).

    Ray is initialised here only if it is not already (a test, or a caller, may have done it): with
    ``address`` None on a private Ray of ``num_cpus`` CPUs bound to the loopback address, shut down by
    ``close``; with ``auto`` or ``HOST:PORT`` by joining that cluster."""

    def __init__(self, run_dir: pathlib.Path, *, address: str | None = None, num_cpus: int = 1,
                 max_restarts: int = RAY_MAX_RESTARTS) -> None:
        self.run_dir = pathlib.Path(run_dir).resolve()
        self.ray = ray = import_ray()
        self.started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
            if address is None:
                from shield_data.executors import local_ray_options

                kw.update(local_ray_options(max(1, num_cpus)))
            else:
                kw.update(address=address)
            try:
                ray.init(**kw)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                from shield_data.executors import ExecutorError

                raise ExecutorError(f"cannot start or join Ray at {address or 'this machine'}: {exc}") from None
            self.started = True
        self.max_restarts = max_restarts
        self._cls = ray.remote(num_cpus=1, max_restarts=max_restarts, max_task_retries=0)(RayActorBody)
        self.actors: dict[int, Any] = {}
        self._runs: dict[int, int] = {}
        self.handles: dict[int, RayActorHandle] = {}

    def start(self, actor_id: int) -> RayActorHandle:
        """``run`` on actor ``actor_id`` (the one Ray restarted, if it was lost), or on a new actor."""
        actor = self.actors.get(actor_id)
        if actor is None or self._runs[actor_id] > self.max_restarts:
            if actor is not None:
                self.ray.kill(actor, no_restart=True)
            actor = self.actors[actor_id] = self._cls.remote(str(self.run_dir), actor_id)
            self._runs[actor_id] = 0
        self._runs[actor_id] += 1
        handle = self.handles[actor_id] = RayActorHandle(self.ray, actor)
        return handle

    def close(self) -> None:
        for actor in self.actors.values():
            with contextlib.suppress(Exception):
                self.ray.kill(actor, no_restart=True)
        self.actors.clear()
        if self.started:
            self.ray.shutdown()
            self.started = False


def make_launcher(cfg: TrainConfig) -> Launcher:
    """The launcher a ``TrainConfig`` asks for (``executor``: local | ray, ``ray_address``)."""
    assert cfg.out is not None
    if cfg.system.executor == "ray":
        return RayLauncher(cfg.out, address=cfg.system.ray_address, num_cpus=cfg.system.actors)
    return SubprocessLauncher(cfg.out)


# -------------------------------------------------------------------------------------------- liveness
def gone(proc: ActorHandle, started: float, alive: pathlib.Path, deadline_s: float, startup_s: float) -> str:
    """Why a started process must be restarted: it exited, or its heartbeat file ``alive`` is older than
    ``deadline_s`` (it is killed then; before its first beat it has ``startup_s``, for its imports and its
    sim); "" while it lives and beats. ``started``: its ``time.monotonic()`` at the start."""
    if proc.poll() is not None:
        why = f"exited with code {proc.returncode}"
        if getattr(proc, "error", None):  # a Ray actor: what ended it
            why += f" ({proc.error})"
        return why
    age, up = Heartbeat.age(alive), time.monotonic() - started
    # no beat since it was spawned: still starting (imports, sim), given the longer startup_s
    limit = max(deadline_s, startup_s) if age >= up else deadline_s
    if up > limit and age > limit:
        proc.kill()
        proc.wait()
        return f"stalled: no heartbeat for {age:.0f} s"
    return ""


def end_process(proc: ActorHandle | subprocess.Popen) -> None:
    """End a process still running (a ``subprocess.Popen`` or a launcher's handle): SIGTERM, then SIGKILL
    if it has not exited within 5 s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


__all__ = ["RayActorBody", "RayActorHandle", "RayLauncher", "SubprocessLauncher", "end_process", "gone",
           "make_launcher"]
