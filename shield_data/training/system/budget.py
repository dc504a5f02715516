"""The run's limits: the rate limiter that holds both the actors and the learner to ``updates_per_step``
(Acme's SampleToInsertRatio; ``RateLimiter``), the wall-clock budget of the online phase and the CPU budget
of the run (``Budget``)."""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable

from shield_data.progress import StopReason
from shield_data.training.agents.learner import Learner
from shield_data.training.config import TrainConfig
from shield_data.training.system.launchers import ActorHandle
from shield_data.training.system.state import RunState


def cpu_seconds() -> float:
    """CPU seconds of this process and of its waited-for children (the actor processes) so far."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


_CLK_TCK = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


def proc_cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system) of a live process from /proc (0 where unavailable)."""
    try:
        fd = os.open(f"/proc/{pid}/stat", os.O_RDONLY)
        try:
            raw = os.read(fd, 4096)
        finally:
            os.close(fd)
        fields = raw.rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / _CLK_TCK
    except (OSError, IndexError, ValueError):
        return 0.0


def live(procs: list[ActorHandle]) -> list[ActorHandle]:
    """The processes of ``procs`` that run on this machine and have not ended."""
    return [p for p in procs if p.pid is not None and p.poll() is None]


class RateLimiter:
    """The rate limiter that holds both the actors and the learner to ``updates_per_step`` (Acme's
    SampleToInsertRatio), on the counts of one run's ``RunState``."""

    def __init__(self, cfg: TrainConfig, learner: Learner, state: RunState, max_steps: int) -> None:
        self.cfg, self.learner, self.state = cfg.budget, learner, state
        self.room = cfg.system.actors * max_steps
        """env steps the actors may run ahead of the learner: one episode each"""
        self.learning_starts = 0 if cfg.demos else cfg.learner.batch_size
        """replay rows before the learner's first update: a batch of online transitions when the run has no
        demonstrations (``--no-demos``); none otherwise"""

    @property
    def online_updates(self) -> int:
        """The learner's updates since the offline phase: what both sides of the rate limiter count."""
        return self.learner.steps - self.cfg.offline_steps

    def updates_due(self, n: int) -> int:
        """Of ``n`` updates, how many the learner may make now: at most ``updates_per_step`` per env step
        received (past ``learning_starts``). The other side of the rate limiter (Acme's SampleToInsertRatio
        blocks the learner too): an asynchronous learner never trains ahead of its data, e.g. on the
        demonstrations alone while its actors start up."""
        if self.cfg.updates_per_step <= 0:
            return n
        due = (self.state.env_steps - self.learning_starts) * self.cfg.updates_per_step - self.online_updates
        return max(0, min(n, int(due)))

    def allowed_env_steps(self) -> int | None:
        """The env steps the actors may have run, received or not, before they wait for the learner (None: no
        limit)."""
        if self.cfg.updates_per_step <= 0:
            return None
        behind = self.online_updates / self.cfg.updates_per_step
        return int(behind) + self.learning_starts + self.room


class Budget:
    """The wall-clock budget of one run's online phase and the CPU budget of the run (its counts in the shared
    ``RunState``)."""

    def __init__(self, cfg: TrainConfig, state: RunState) -> None:
        self.cfg, self.state = cfg.budget, state
        self.t_online: float | None = None
        self._cpu0 = cpu_seconds()
        self._watched: list[ActorHandle] = []
        self._online0: tuple[float, int] | None = None
        """(CPU seconds, episodes) when this process's online phase started"""
        self.save_s = 0.0
        """CPU seconds the last checkpoint took to save (the final selection saves one and the shipped actor)"""

    # ----------------------------------------------------------------------------------------- clocks
    def start_online(self) -> None:
        self.t_online = time.perf_counter()
        self._online0 = (self.cpu_s(), self.state.episodes)

    def episode_cpu_s(self, now: float | None = None) -> float:
        """CPU seconds the run spends per online episode (its updates and its actors' share included), over
        this process's online phase so far: what the next episode costs before the budget is checked again.
        ``now``: the run's ``cpu_s()`` if the caller has just read it."""
        if self._online0 is None:
            return 0.0
        cpu0, ep0 = self._online0
        n = self.state.episodes - ep0
        return ((self.cpu_s() if now is None else now) - cpu0) / n if n > 0 else 0.0

    @property
    def online_s(self) -> float:
        """Online wall time used, over every process of the run (a resumed run counts its earlier time)."""
        if self.t_online is None:
            return self.state.online_s
        return self.state.online_s + time.perf_counter() - self.t_online

    @property
    def left_s(self) -> float:
        """Online wall seconds left."""
        return max(0.0, self.cfg.online_minutes * 60 - self.online_s)

    def watch(self, proc: ActorHandle) -> None:
        """Count ``proc``'s CPU time toward the run's while it lives (a process of this machine)."""
        self._watched.append(proc)

    def _live_cpu(self) -> float:
        return sum(proc_cpu_seconds(p.pid) for p in live(self._watched))

    def in_flight_s(self) -> float:
        """CPU seconds a stop now still commits: each live watched process's current episode (an actor
        finishes the one it runs before it reads the stop; the validator's is priced alike), at the online
        episodes' mean in their actors, and the end's two saves (a checkpoint and the shipped actor) at what
        the last checkpoint cost. 0 in the synchronous loop before its first checkpoint."""
        st = self.state
        per_episode = st.episode_seconds / st.episodes if st.episodes else 0.0
        return len(live(self._watched)) * per_episode + 2 * self.save_s

    def cpu_s(self) -> float:
        """CPU seconds of the run so far: this process, its finished children and its live watched
        processes, plus what a resumed run had used before."""
        return self.state.cpu_s + cpu_seconds() + self._live_cpu() - self._cpu0

    def fold(self) -> None:
        """Move the wall and CPU time used so far into the state (a checkpoint keeps them)."""
        self.state.online_s = self.online_s
        if self.t_online is not None:
            self.t_online = time.perf_counter()
        now = cpu_seconds() + self._live_cpu()
        self.state.cpu_s += now - self._cpu0
        self._cpu0 = now

    def fits(self, cost_s: float) -> bool:
        """Whether ``cost_s`` more CPU seconds, and what a stop still commits (``in_flight_s``), fit the CPU
        budget (always, without one)."""
        return self.cfg.cpu_minutes is None or self.cpu_s() + self.in_flight_s() + cost_s <= self.cfg.cpu_minutes * 60

    def cannot_hold(self, reserve_s: Callable[[], float], episodes: int) -> str | None:
        """At the online phase's start: why the CPU budget cannot hold ``reserve_s()``, the final selection's
        validation of ``episodes`` a candidate (the run then stops at once, and the selection runs the episodes
        the budget still holds, one at least)."""
        if self.cfg.cpu_minutes is None or self.cfg.online_episodes == 0:
            return None
        budget, used, kept = self.cfg.cpu_minutes * 60, self.cpu_s(), reserve_s()
        if used + kept <= budget:
            return None
        return (f"cpu budget: {budget:.0f} CPU-s cannot hold the final selection's validation ({used:.0f} used, "
                f"{kept:.0f} for {episodes} episodes a candidate): it will run fewer; "
                "raise --cpu-minutes or lower --selection-episodes")

    def exceeded(self, reserve_s: Callable[[], float]) -> tuple[StopReason, str] | None:
        """Why the online phase must stop now, if it must: the episodes, the wall time, or the CPU time with
        ``reserve_s()`` (the final selection's validation), one more online episode (the budget is checked
        between episodes) and what a stop still commits (``in_flight_s``) kept back."""
        if self.state.episodes >= self.cfg.online_episodes:
            return StopReason.EPISODES, "online_episodes reached"
        if self.online_s > self.cfg.online_minutes * 60:
            return StopReason.TIME, "online_minutes reached"
        if self.cfg.cpu_minutes is not None and (
                (now := self.cpu_s()) + self.episode_cpu_s(now) + self.in_flight_s() + reserve_s()
                > self.cfg.cpu_minutes * 60):
            return StopReason.TIME, "cpu_minutes reached"
        return None
