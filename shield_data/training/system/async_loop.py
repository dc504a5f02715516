"""``AsyncLoop`` (the default): the learner updates continuously in this process, as far as the env steps
received allow (``updates_per_step`` each; the actors, in turn, wait while it is behind), and publishes
weights every ``publish_every`` updates; ``--actors N`` actor processes (``actor_process``) roll out the
latest weights, log each episode to MCAP and report it; the learner reads the logs into the replay.

A validation goes to the validator process (``validator``, started at the first one) with a snapshot of the
weights, and the learner goes on updating until its verdict. Heartbeats and deadlines keep a dead or stalled
actor or validator from hanging the learner (it is restarted and rejoins); a dead learner stops them;
Ctrl-C stops everything and leaves a resumable run.
"""

from __future__ import annotations

import dataclasses
import time
import uuid
from typing import Any

from shield_data.logs import read_episode
from shield_data.progress import Note
from shield_data.training.system.launchers import ActorHandle, Launcher, end_process, gone, make_launcher
from shield_data.training.system.run import Run
from shield_data.training.system.transport import Heartbeat, ReportTail, WeightStore, read_reports
from shield_data.training.system.validation import Candidate
from shield_data.training.system.validator import ValidatorProcess


@dataclasses.dataclass
class _ActorProc:
    actor_id: int
    proc: ActorHandle  # a launcher's handle: a Popen, or a Ray actor's run
    tail: ReportTail
    started: float


@dataclasses.dataclass
class _Pending:
    """A validation with the validator process: its request and the candidate it checks."""

    request: dict[str, Any]
    candidate: Candidate
    learner_steps: int


class AsyncLoop:
    """The learner here, ``system.actors`` actor processes; see the module doc."""

    POLL_UPDATES = 20
    """Learner updates between looks at the actors' reports."""
    IDLE_MIN_S, IDLE_MAX_S = 0.002, 0.016
    """The learner's first and longest sleep while it waits for env steps (the wait doubles in between): a
    2 ms poll cost the learner up to a third of a core while it waited."""
    STARTUP_S = 60.0
    """Seconds a spawned actor may take to its first heartbeat (on a busy machine its imports alone can take
    longer than a short ``heartbeat_deadline_s``, which would restart it for ever)."""

    def __init__(self, run: Run) -> None:
        self.run = run
        self.store = WeightStore(run.dir.weights)
        self.launcher: Launcher | None = None  # SubprocessLauncher, or RayLauncher (--executor ray); made by go()
        self.actors: dict[int, _ActorProc] = {}
        self.heartbeat = Heartbeat(run.dir.learner_alive, period_s=0.5)
        self._last_pub = -1
        self._control: dict[str, Any] = {}
        self._last_check = 0.0
        self._start = 0
        # the validator process: started at the first validation, restarted like an actor
        self.validator = ValidatorProcess(run.dir, run.cfg.system.heartbeat_deadline_s, self.STARTUP_S)
        self._pending: _Pending | None = None

    def keepalive(self) -> None:
        """Tell the actors the learner is alive (during work that is not the update loop)."""
        self.heartbeat.beat()

    # ----------------------------------------------------------------------------------- validation
    def validate(self, c: Candidate) -> None:
        """A due validation goes to the validator process (the learner goes on updating, and
        ``poll_validator`` takes the verdict); with no validation episodes to run the window alone decides,
        in place."""
        run = self.run
        if run.cfg.validation.validation_episodes == 0:
            run.validate_now(c, self.keepalive)
            return
        sel, vc = run.selection, run.cfg.validation
        request = {"request": uuid.uuid4().hex, "blocks": sel.reserve_blocks(vc.validation_rounds),
                   "episodes": vc.validation_episodes, "need": vc.need, "seed": run.cfg.seed,
                   "options": sel.final_options(), "stop": False}
        steps = run.parts.learner.steps
        self._pending = _Pending(request, c, steps)
        sel.pending = True
        if self.validator.send(c.weights, version=c.index, learner_steps=steps, request=request):
            assert self.validator.proc is not None
            run.budget.watch(self.validator.proc)

    def poll_validator(self) -> None:
        """Take the pending validation's verdict if it has come (``check_actors`` restarts a validator that
        died or stalled meanwhile)."""
        p = self._pending
        if p is None or (row := self.validator.verdict(p.request["request"])) is None:
            return
        run, c = self.run, p.candidate
        for r in row["rounds"]:
            run.selection.record(r["block"], r["successes"], r["episodes"], p.learner_steps, r["seconds"],
                                 validator=True)
        self._pending, run.selection.pending = None, False
        run.judge([(r["successes"], r["episodes"]) for r in row["rounds"]], c.weights, c.index, c.rate,
                  started=c.episodes)

    def stop_validator(self) -> None:
        if not self.validator.stop():
            return
        if self._pending is not None:
            self.run.runlog.event(Note(f"the validation of the actor after episode {self._pending.candidate.index} "
                                       "was still running at the stop; not counted"))
            self._pending, self.run.selection.pending = None, False

    # -------------------------------------------------------------------------------------- actors
    def publish(self, stop: bool = False) -> None:
        learner = self.run.parts.learner
        self.run.state.version += 1
        self._control = self.run.control(stop=stop)
        self.store.publish(learner.actor.state_dict(), version=self.run.state.version,
                           learner_steps=learner.steps, control=self._control)
        self._last_pub = learner.steps

    def _changed(self, control: dict[str, Any]) -> bool:
        """Whether what an episode starts from (reset options, level, corrections left) changed since the
        last publication; the rate limiter's counts change every update and wait for ``publish_every``."""
        return any(control.get(k) != self._control.get(k) for k in ("options", "level", "corrections_left"))

    def spawn(self, actor_id: int) -> None:
        assert self.launcher is not None
        proc = self.launcher.start(actor_id)
        self.run.budget.watch(proc)  # a Ray actor's pid is None (maybe another node): its CPU time is not counted
        old = self.actors.get(actor_id)
        tail = old.tail if old is not None else ReportTail(self.run.dir.actor_report(actor_id))
        self.actors[actor_id] = _ActorProc(actor_id, proc, tail, time.monotonic())

    def check_actors(self) -> None:
        """Restart an actor that died or whose heartbeat is older than the deadline (killing it first), and
        the validator while a validation is pending."""
        now = time.monotonic()
        if now - self._last_check < 0.5:
            return
        self._last_check = now
        run, deadline = self.run, self.run.cfg.system.heartbeat_deadline_s
        for a in list(self.actors.values()):
            why = gone(a.proc, a.started, run.dir.actor_alive(a.actor_id), deadline, self.STARTUP_S)
            if why:
                run.runlog.event(Note(f"actor {a.actor_id} {why}; restarting it"))
                run.state.actor_restarts += 1
                self.drain(a)
                self.take_torn(a.actor_id)
                self.spawn(a.actor_id)
        if self._pending is not None and (why := self.validator.gone()):  # it takes the request up again
            run.runlog.event(Note(f"validator {why}; restarting it"))
            run.budget.watch(self.validator.start())

    def take_torn(self, actor_id: int) -> None:
        """The log a dead actor left mid-episode (unreported) into the books as what it recorded, so no
        logged interaction is lost and the episode count reaches ``online_episodes``."""
        run, n = self.run, self.run.cfg.system.actors
        done = set(run.state.ingested)
        for p in run.dir.online_log_paths():
            index = run.dir.log_index(p)
            if p.name in done or index < self._start or (index - self._start) % n != actor_id:
                continue
            if (c := run.receive_log(p, run.books.read_log(p))) is not None:
                self.validate(c)

    def drain(self, a: _ActorProc) -> int:
        """Receive the episodes an actor has reported since the last look."""
        run = self.run
        n = 0
        for row in a.tail.read():
            if row["path"] in run.state.ingested:  # a resumed run's report files hold the episodes it has
                continue
            ep = read_episode(run.dir.online_logs / row["path"])
            stopped = run.done()
            run.books.receive(ep, row)
            if not stopped:  # past the stop an episode only goes into the books, as in shutdown
                if (c := run.after_episode(row, run.parts.learner.last_metrics)) is not None:
                    self.validate(c)
            n += 1
        return n

    # ------------------------------------------------------------------------------------------ run
    def go(self) -> None:
        run, cfg = self.run, self.run.cfg
        learner = run.parts.learner
        run.dir.actors.mkdir(parents=True, exist_ok=True)
        run.dir.online_logs.mkdir(parents=True, exist_ok=True)
        self._start = run.state.next_index
        dataclasses.replace(run.parts.actor_spec, start_index=self._start).write(run.dir.actor_spec)
        self.publish()
        self.launcher = make_launcher(cfg)
        for i in range(cfg.system.actors):
            self.spawn(i)
        idle = self.IDLE_MIN_S
        try:
            while not run.done():
                self.heartbeat.beat()
                for a in self.actors.values():
                    self.drain(a)
                    if run.done():
                        break
                if run.done():
                    break
                self.check_actors()
                self.poll_validator()
                if run.done():
                    break
                n = run.limiter.updates_due(self.POLL_UPDATES)
                if n == 0:  # every env step received is trained on: wait for the actors' next episode
                    if self._last_pub != learner.steps:  # having told them how far they may run now
                        self.publish()
                    time.sleep(idle)
                    idle = min(self.IDLE_MAX_S, 2 * idle)  # a longer wait polls less (its CPU counts)
                elif run.learn(n) is None:  # --no-demos: waiting for a batch of transitions
                    time.sleep(0.01)
                else:
                    idle = self.IDLE_MIN_S
                # a changed control block (corrections left, curriculum) goes out at once, not k updates later
                if learner.steps - self._last_pub >= cfg.system.publish_every or self._changed(run.control()):
                    self.publish()
        finally:
            self.shutdown()

    def shutdown(self) -> None:
        """Publish the stop flag, give the actors a moment to finish, then end them and the validator; take
        what the actors sent."""
        try:
            self.store.publish_control({"stop": True})
        except OSError:
            pass
        self.stop_validator()
        t = time.monotonic()
        for a in self.actors.values():
            while a.proc.poll() is None and time.monotonic() - t < 10:
                time.sleep(0.02)
            end_process(a.proc)
        if self.launcher is not None:
            self.launcher.close()
        # the episodes they finished meanwhile are logged and reported: into the books (not past the stop)
        run = self.run
        stopping = run.stop
        for a in self.actors.values():
            for row in a.tail.read():
                if row["path"] in run.state.ingested:
                    continue
                try:
                    ep = read_episode(run.dir.online_logs / row["path"])
                except Exception:  # noqa: BLE001 - a log torn by the kill stays for resume
                    continue
                run.books.receive(ep, row)
        run.stop = stopping
        reported = [int(r["index"]) + 1 for p in run.dir.actor_reports() for r in read_reports(p)]
        run.state.next_index = max([run.state.next_index, *reported])
