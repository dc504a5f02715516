"""Where independent jobs (episodes, logs) run: in this process, in local worker processes, or as Ray tasks.

A job is a plain dict (paths, seeds, indices); its result is a plain dict of values and numpy arrays. A worker
builds its own state once (the env and policy) from ``setup``, a picklable description made of plain values
(a frozen dataclass of names and paths, or a module-level function), and runs ``work(state, job)`` for each
job it is given. Nothing live crosses a process boundary: functions travel by reference (module and name),
jobs and results as plain values, so a worker's result is the same whichever process ran it.

Usage::

    ex = make_executor("local", workers=4)          # or "ray", ray_address="auto"
    for i, result in ex.map(setup, work, jobs):     # as each job finishes, any order
        ...
    for i, result in ex.map(setup, work, jobs, ordered=True):   # in job order (a bounded window ahead)
        ...
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import multiprocessing
import os
from collections.abc import Callable, Generator, Iterator, Sequence
from typing import Any, Literal, Protocol

from shield_data.errors import ConfigError, ShieldDataError
from shield_data.progress import Note, ProgressSink, emit

ExecutorKind = Literal["local", "ray"]
EXECUTORS: tuple[str, ...] = ("local", "ray")
RAY_EXTRA = "pip install 'shield-data[ray]'"
"""How a user gets the optional Ray dependency (named in the error when it is missing)."""
def local_ray_options(num_cpus: int) -> dict[str, Any]:
    """``ray.init`` options of the private Ray a command starts on this machine: loopback only, ``num_cpus``
    CPUs, and worker processes at the driver's priority. Ray renices its workers to 15 by default, which
    starves them beside any other work (measured here: a busy task got 1.1 of 2 CPU-seconds next to two
    nice-19 jobs, 1.9 at niceness 0); the local pool's workers run at the driver's priority too."""
    return {"num_cpus": num_cpus, "_node_ip_address": "127.0.0.1", "_system_config": {"worker_niceness": 0}}


DEFAULT_RETRIES = 2
"""Ray: how many times a job whose worker failed (a crash, a lost node) is submitted again."""


class ExecutorError(ShieldDataError):
    """The executor cannot start, or jobs still failed after their retries (the message names them)."""


def default_workers() -> int:
    """The cores this process may use (its CPU affinity), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def check_executor_fields(executor: str, workers: int | None, ray_address: str | None, *,
                          prefix: str = "--") -> None:
    """Validate a config's ``executor`` / ``workers`` / ``ray_address`` fields (ConfigError naming the field)."""
    if executor not in EXECUTORS:
        raise ConfigError(f"{prefix}executor", executor, f"must be one of {', '.join(EXECUTORS)}")
    if workers is not None and workers < 1:
        raise ConfigError(f"{prefix}workers", workers, "must be >= 1")
    if ray_address is not None and executor != "ray":
        raise ConfigError(f"{prefix}ray-address", ray_address, "needs --executor ray")


# --------------------------------------------------------------------------------------- the worker side
_STATE: dict[str, Any] = {}
"""This worker process's state: the setup it was built from and what ``setup()`` returned (one at a time)."""


def _state_for(setup: Callable[[], Any]) -> Any:
    """``setup()``, built once per worker process and kept while the jobs share the same setup."""
    if "setup" not in _STATE or _STATE["setup"] != setup:
        _STATE.clear()
        _STATE["value"] = setup()
        _STATE["setup"] = setup
    return _STATE["value"]


def run_job(setup: Callable[[], Any], work: Callable[[Any, dict], dict], job: dict) -> dict:
    """What a worker runs for one job: ``work(state, job)`` with this process's state for ``setup``."""
    return work(_state_for(setup), job)


# ------------------------------------------------------------------------------------------- executors
class Executor(Protocol):
    """Runs ``work(state, job)`` for every job, ``state`` built by ``setup()`` once per worker."""

    workers: int

    def map(self, setup: Callable[[], Any], work: Callable[[Any, dict], dict], jobs: Sequence[dict], *,
            ordered: bool = False, progress: ProgressSink | None = None) -> Iterator[tuple[int, dict]]:
        """Yield ``(position of the job in jobs, its result)`` as jobs finish (in job order if ``ordered``)."""
        ...


@dataclasses.dataclass(frozen=True)
class _Failed:
    """A job's error, carried as its result so that an ordered map raises it in job order."""

    error: BaseException


def _ordered(results: Iterator[tuple[int, Any]]) -> Iterator[tuple[int, Any]]:
    """Re-order ``(i, result)`` pairs by ``i`` (0, 1, 2, ...), holding early ones back."""
    held: dict[int, Any] = {}
    nxt = 0
    for i, r in results:
        held[i] = r
        while nxt in held:
            yield nxt, held.pop(nxt)
            nxt += 1


def _settle(results: Generator[tuple[int, Any], None, None], ordered: bool) -> Iterator[tuple[int, dict]]:
    """Yield the jobs' results, raising the first failure met: with ``ordered``, the failure of the earliest
    failing job, after the results of every job before it (whichever job happened to fail first in time),
    so that a run over the same bad inputs always names the same one."""
    try:
        for i, r in (_ordered(results) if ordered else results):
            if isinstance(r, _Failed):
                raise r.error
            yield i, r
    finally:
        results.close()  # the pool's generator stops submitting and cancels what is still pending


@dataclasses.dataclass
class InProcess:
    """Jobs run one after another in this process (today's single-process runs)."""

    workers: int = 1

    def map(self, setup: Callable[[], Any], work: Callable[[Any, dict], dict], jobs: Sequence[dict], *,
            ordered: bool = False, progress: ProgressSink | None = None) -> Iterator[tuple[int, dict]]:
        if not jobs:
            return
        state = setup()
        for i, job in enumerate(jobs):
            yield i, work(state, job)


PARENT_POLL_S = 0.5
"""How often a local worker checks that the process that started it is still there."""


def watch_parent(parent: int, on_gone: Callable[[], None]) -> None:
    """Call ``on_gone`` (from a daemon thread) once this process's parent is no longer ``parent``: a child of
    a process killed with ``kill -9`` or SIGTERM is otherwise left running, or waiting for work, for ever."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        on_gone()

    threading.Thread(target=watch, name="watch-parent", daemon=True).start()


def _watch_parent(parent: int) -> None:
    """A local worker's initializer: leave when the parent is gone (a job in flight dies with it; its
    episode log stays readable up to its last whole step)."""
    watch_parent(parent, lambda: os._exit(1))


def _window(workers: int) -> int:
    """Jobs submitted ahead of the results consumed: enough to keep every worker busy, few enough that
    results waiting for an earlier one (``ordered``) stay bounded in memory."""
    return 4 * workers


@dataclasses.dataclass
class LocalPool:
    """Jobs run in ``workers`` local worker processes (``spawn``: torch and MuJoCo are not fork-safe).

    Each worker builds its state once; an error in a job is raised here (shield-data's errors pickle with
    their fields) after the pool has been shut down: in an ordered map, the earliest failing job's error."""

    workers: int

    def map(self, setup: Callable[[], Any], work: Callable[[Any, dict], dict], jobs: Sequence[dict], *,
            ordered: bool = False, progress: ProgressSink | None = None) -> Iterator[tuple[int, dict]]:
        if not jobs:
            return
        n = min(self.workers, len(jobs))
        if n == 1:  # one job: starting a worker would only add its start-up time
            yield from InProcess().map(setup, work, jobs)
            return
        ctx = multiprocessing.get_context("spawn")
        pool = concurrent.futures.ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_watch_parent,
                                                      initargs=(os.getpid(),))
        try:
            yield from _settle(self._run(pool, setup, work, jobs, _window(n)), ordered)
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    @staticmethod
    def _run(pool: concurrent.futures.Executor, setup: Callable[[], Any], work: Callable[[Any, dict], dict],
             jobs: Sequence[dict], window: int) -> Generator[tuple[int, Any], None, None]:
        pending: dict[concurrent.futures.Future, int] = {}
        nxt = 0
        while nxt < len(jobs) or pending:
            while nxt < len(jobs) and len(pending) < window:
                pending[pool.submit(run_job, setup, work, jobs[nxt])] = nxt
                nxt += 1
            done, _ = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
            for fut in sorted(done, key=pending.__getitem__):
                i = pending.pop(fut)
                exc = fut.exception()
                yield i, (_Failed(exc) if exc is not None else fut.result())


def import_ray() -> Any:
    """``ray``, or an ``ExecutorError`` whose one line names the optional extra to install."""
    try:
        import ray
    except ImportError:
        raise ExecutorError(f"--executor ray needs the optional Ray dependency: {RAY_EXTRA}") from None
    return ray


@dataclasses.dataclass
class RayPool:
    """Jobs run as Ray tasks (one CPU each) on the cluster at ``address``, or on a Ray started here.

    ``address`` None starts a Ray on this machine with ``workers`` CPUs (or uses the one this process already
    joined); ``"auto"`` joins the cluster this machine belongs to (``ray start``); ``HOST:PORT`` the cluster
    whose head is there. A job whose task fails for a system reason (its worker crashed, its node was lost)
    is submitted again, at most ``max_retries`` times, each retry reported as a progress ``Note``; jobs that
    still fail are named in one ``ExecutorError`` once the others have finished. An error of shield-data's
    own (a bad input: it would fail again) is raised as it is, at once (in an ordered map, once the
    jobs before it are done).

    Workers must import ``shield_data`` (install it on every node) and write to paths the driver reads: on a
    cluster, give output paths on a shared filesystem."""

    workers: int
    address: str | None = None
    max_retries: int = DEFAULT_RETRIES

    def map(self, setup: Callable[[], Any], work: Callable[[Any, dict], dict], jobs: Sequence[dict], *,
            ordered: bool = False, progress: ProgressSink | None = None) -> Iterator[tuple[int, dict]]:
        if not jobs:
            return
        ray = import_ray()
        started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                                  "configure_logging": False}
            if self.address is None:
                kw.update(local_ray_options(self.workers))
            else:
                kw.update(address=self.address)
            try:
                ray.init(**kw)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise ExecutorError(f"cannot start or join Ray at {self.address or 'this machine'}: {exc}") from None
            started = True
        try:
            yield from _settle(self._run(ray, setup, work, jobs, progress), ordered)
        finally:
            if started:
                ray.shutdown()

    def _run(self, ray: Any, setup: Callable[[], Any], work: Callable[[Any, dict], dict], jobs: Sequence[dict],
             progress: ProgressSink | None) -> Generator[tuple[int, Any], None, None]:
        task = ray.remote(num_cpus=1, max_retries=0)(run_job)
        setup_ref, work_ref = ray.put(setup), ray.put(work)
        window = _window(max(1, int(ray.cluster_resources().get("CPU", self.workers))))
        pending: dict[Any, int] = {}
        tries = [0] * len(jobs)
        failed: dict[int, str] = {}
        nxt = 0
        try:
            while nxt < len(jobs) or pending:
                while nxt < len(jobs) and len(pending) < window:
                    pending[task.remote(setup_ref, work_ref, jobs[nxt])] = nxt
                    nxt += 1
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    i = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, ShieldDataError):  # a bad input: it would fail again
                            yield i, _Failed(cause.with_traceback(None))
                            continue
                        why = f"{type(cause).__name__ if cause is not None else 'task error'}: {cause or exc}"
                    except ray.exceptions.RayError as exc:  # the worker died, the node was lost, ...
                        why = f"{type(exc).__name__}: {str(exc).strip().splitlines()[0] if str(exc).strip() else ''}"
                    else:
                        yield i, result
                        continue
                    tries[i] += 1
                    if tries[i] <= self.max_retries:
                        emit(progress, Note(f"job {i} failed ({why}); retry {tries[i]}/{self.max_retries}"))
                        pending[task.remote(setup_ref, work_ref, jobs[i])] = i
                    else:
                        emit(progress, Note(f"job {i} failed after {tries[i]} attempts ({why})"))
                        failed[i] = why
        finally:
            for ref in pending:  # a failure raised (or the caller stopped): the rest is not needed
                ray.cancel(ref)
        if failed:
            listed = "; ".join(f"job {i}: {why}" for i, why in sorted(failed.items())[:5])
            raise ExecutorError(f"{len(failed)} of {len(jobs)} jobs failed after {self.max_retries + 1} attempts "
                                f"each ({listed})")


def make_executor(kind: str = "local", *, workers: int | None = None, ray_address: str | None = None,
                  max_retries: int = DEFAULT_RETRIES) -> Executor:
    """The executor a config names: ``local`` with 1 worker runs in this process, with more in worker
    processes; ``ray`` on Ray (``ray_address``: None, ``auto`` or ``HOST:PORT``). ``workers`` None: the cores."""
    check_executor_fields(kind, workers, ray_address, prefix="")
    n = workers if workers is not None else default_workers()
    if kind == "ray":
        import_ray()  # the one-line error naming the extra, before any work starts
        return RayPool(workers=n, address=ray_address, max_retries=max_retries)
    return InProcess() if n == 1 else LocalPool(workers=n)


def in_process(executor: Executor | None) -> bool:
    """Whether ``executor`` runs jobs in this process (None: yes, the default)."""
    return executor is None or isinstance(executor, InProcess)
