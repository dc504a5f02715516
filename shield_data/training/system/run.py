"""``Run``: what both loops share, the bookkeeping of one training run.

A ``Run`` is composed of its parts (``parts``) and of one owner per concern, all on one ``RunState``:
``limiter`` (the rate limiter), ``budget`` (the wall and CPU budgets), ``books`` (every received episode: replay,
counters, curricula, the rolling window), ``selection`` (validation and what ships) and ``checkpoints``
(save and resume). The ``Run`` itself is the offline phase, the order of what happens after each online
episode, the control block the actors are published, and the end (select, save, summarise). It never
knows which loop drives it: ``after_episode`` returns a validation that is due, and the loop decides where
it runs (in place, or in the validator process).
"""

from __future__ import annotations

import pathlib
import time
from collections.abc import Callable
from typing import Any

from shield_data.episode import Episode
from shield_data.progress import Note, StopReason, TrainProgress
from shield_data.training.acting.corrector import correction_shares
from shield_data.training.agents.learner import Weights
from shield_data.training.config import TrainConfig
from shield_data.training.run_dir import RunDir
from shield_data.training.system.books import Books, row_from_log
from shield_data.training.system.budget import Budget, RateLimiter
from shield_data.training.system.checkpoints import Checkpoints
from shield_data.training.system.parts import Parts
from shield_data.training.system.runlog import RunLog
from shield_data.training.system.state import RunState
from shield_data.training.system.validation import Candidate, Selection

OFFLINE_CHUNK = 500
"""Offline updates between two metrics rows."""


class Run:
    """The shared bookkeeping of both loops; see the module doc."""

    def __init__(self, cfg: TrainConfig, parts: Parts, runlog: RunLog, extra: dict[str, Any]) -> None:
        assert cfg.out is not None
        self.cfg, self.parts, self.runlog, self.extra = cfg, parts, runlog, extra
        self.dir = RunDir(cfg.out)
        self.state = RunState()
        self.t0 = time.perf_counter()
        self.budget = Budget(cfg, self.state)
        self.limiter = RateLimiter(cfg, parts.learner, self.state, parts.task.max_steps)
        self.books = Books(parts, self.state, runlog, cfg.validation.window)
        self.selection = Selection(cfg, parts, self.state, runlog, lambda: self.elapsed)
        self.checkpoints = Checkpoints(self.dir, parts, self.state, self.books, self.selection, self.budget)
        self.stop: StopReason | None = None
        self.stop_reason = ""

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def offline(self) -> None:
        """The offline phase: ``offline_steps`` updates on the demonstrations, a metrics row per chunk."""
        learner, n_steps = self.parts.learner, self.cfg.budget.offline_steps
        self.runlog.event(Note(f"offline: {len(self.parts.replay)} transitions from {self.parts.replay.episodes} "
                               f"dataset episodes; {n_steps} updates"))
        done = 0
        while done < n_steps:
            n = min(OFFLINE_CHUNK, n_steps - done)
            m = learner.run(self.parts.replay, n)
            done += n
            self.runlog.metrics({"phase": "offline", "learner_steps": learner.steps, **m, "wall_s": self.elapsed})
            self.tick("offline", 0)
        learner.save(self.dir.root, self.extra)

    def learn(self, n: int) -> dict[str, float] | None:
        """``n`` learner updates, or None while the replay holds fewer than ``learning_starts`` rows."""
        if len(self.parts.replay) < max(1, self.limiter.learning_starts):
            return None
        return self.parts.learner.run(self.parts.replay, n)

    def tick(self, phase: str, episode: int) -> None:
        """A ``TrainProgress`` event of where the run is."""
        won, n = self.parts.curriculum.level_window()
        books = self.books
        self.runlog.event(TrainProgress(seed=self.cfg.seed, phase=phase, episode=episode,
                                        learner_steps=self.parts.learner.steps, recent_success=books.rate,
                                        curriculum_level=self.parts.curriculum.level, elapsed_s=self.elapsed,
                                        budget_left_s=self.budget.left_s if phase == "online" else None,
                                        replay=len(self.parts.replay), final_episodes=len(books.recent),
                                        level_success=won / n if n else 0.0, level_episodes=n))

    def control(self, stop: bool = False) -> dict[str, Any]:
        """The control block published with the weights: the curricula's reset options, each actor's
        corrections left, the rate limiter's allowance, the stop flag."""
        cfg, st = self.cfg, self.state
        left = counted = None
        if cfg.corrector != "none":  # each actor's share of the budget, less its takeovers counted here
            n = 1 if cfg.system.sync else cfg.system.actors
            counted = [st.takeovers_by_actor.get(str(i), 0) for i in range(n)]
            left = [max(0, s - c) for s, c in zip(correction_shares(cfg.correction_budget, n), counted)]
        return {"options": self.parts.curriculum.options(), "level": self.parts.curriculum.level,
                "corrections_left": left, "takeovers_counted": counted, "stop": stop, "env_steps": st.env_steps,
                "allowed_env_steps": self.limiter.allowed_env_steps(), "max_episodes": cfg.budget.online_episodes}

    def done(self) -> bool:
        """Whether the online phase should stop (and why, in ``self.stop``)."""
        if self.stop is None and (why := self.budget.exceeded(self.selection.reserve_s)) is not None:
            self.stop, self.stop_reason = why
            budget = self.cfg.budget.cpu_minutes
            if why[1] == "cpu_minutes reached" and budget:  # say what the validation's reserve cost
                used, kept, flight = self.budget.cpu_s(), self.selection.reserve_s(), self.budget.in_flight_s()
                self.runlog.event(Note(f"cpu budget: online phase stopped at {used:.0f} of {budget * 60:.0f} "
                                       f"CPU-s, keeping {kept:.0f} for the final selection's validation and "
                                       f"{flight:.1f} for the episodes in flight and the final saves"))
        return self.stop is not None

    def after_episode(self, row: dict[str, Any], metrics: dict[str, float]) -> Candidate | None:
        """After a received episode: its metrics row, progress, the best window's weights, the checkpoint
        cadence; returns the current weights when they are due for validation (the loop runs it)."""
        st, learner, books = self.state, self.parts.learner, self.books
        opts = self.parts.curriculum.options()
        self.runlog.metrics({"phase": "online", "episode": row["index"], "success": row["success"],
                             "steps": row["steps"], "curriculum_level": row.get("level", 0),
                             "epsilon": list(row.get("options", opts)["epsilon"]),
                             "action_scale": row.get("options", opts).get("action_scale", 1.0),
                             "learner_steps": learner.steps, "recent_success": books.rate,
                             "replay": len(self.parts.replay), "replay_sources": books.source_counts(),
                             "env_steps": st.env_steps, "corrections": st.takeovers,
                             "correction_steps": st.correction_steps, "actor_version": row.get("version", 0),
                             "actor": row.get("actor", 0), "window_n": len(books.recent),
                             "cpu_s": self.budget.cpu_s(), **metrics, "wall_s": self.elapsed}, flush=True)
        self.tick("online", st.episodes)
        if books.full:
            self.selection.offer_window(books.rate, row["index"], learner.weights)
        if st.episodes % self.cfg.checkpoint_every == 0:
            self.checkpoint()
        # The rolling window mixes the weights of many updates; once it is close to the target, the current
        # weights are checked on their own held-out validation seeds, and only a pass ships them.
        if books.full and self.selection.due(books.rate):
            return Candidate(learner.weights(), row["index"], books.rate, st.episodes)
        return None

    def receive_log(self, path: pathlib.Path, ep: Episode | None) -> Candidate | None:
        """An episode known only from its log (a resume, or an actor that died mid-episode) into the books as
        what it recorded; one without a whole step still spends its episode index."""
        st = self.state
        st.next_index = max(st.next_index, RunDir.log_index(path) + 1)
        if ep is None or not ep.num_steps:
            st.ingested.append(path.name)
            st.episodes += 1
            return None
        row = row_from_log(path, ep)
        self.books.receive(ep, row)
        if not self.done():
            return self.after_episode(row, self.parts.learner.last_metrics)
        return None

    def validate_now(self, c: Candidate, on_episode: Callable[[], None] | None = None) -> None:
        """Validate a candidate in place (the learner waits), and judge it."""
        self.judge(self.selection.validate_rounds(c.weights, on_episode), c.weights, c.index, c.rate)

    def judge(self, rounds: list[tuple[int, int]], weights: Weights, index: int, rate: float, *,
              started: int | None = None) -> None:
        """``Selection.judge``; a pass stops the run at its target."""
        why = self.selection.judge(rounds, weights, index, rate, started=started)
        if why is not None:
            self.stop, self.stop_reason = StopReason.TARGET, why

    def checkpoint(self) -> None:
        self.checkpoints.save(self.extra)

    def restore(self) -> None:
        """Load the last checkpoint and put every online log into the replay: logs ingested before it only
        into the replay, later ones (finished after the checkpoint, or torn by a kill) as newly received
        episodes, so no logged interaction is lost (a validation they make due runs in place)."""
        self.checkpoints.load()
        fresh = self.books.reload(self.dir)
        self.runlog.event(Note(f"resumed at episode {self.state.episodes}, learner step {self.parts.learner.steps}; "
                               f"{len(set(self.state.ingested))} logged episodes back in the replay, {len(fresh)} received anew"))
        for p, ep in fresh:
            if (c := self.receive_log(p, ep)) is not None:
                self.validate_now(c)

    def summary(self) -> dict[str, Any]:
        st, learner, cfg, books = self.state, self.parts.learner, self.cfg, self.books
        shipped = self.selection.shipped
        return {"offline_steps": cfg.budget.offline_steps, "online_episodes": st.episodes,
                "online_successes": st.successes, "env_steps": st.env_steps, "learner_steps": learner.steps,
                "replay_size": len(self.parts.replay), "replay_source_counts": books.source_counts(),
                "corrections": st.takeovers, "correction_steps": st.correction_steps,
                "stop_reason": self.stop_reason, "stop": (self.stop or StopReason.EPISODES).value,
                "seed": cfg.seed, "final_window_success": books.rate,
                "selected_actor": shipped.get("selected", "last"),
                "selected_success": shipped.get("success", books.rate),
                "validations": st.validations, "mode": "sync" if cfg.system.sync else "async",
                "actors": 0 if cfg.system.sync else cfg.system.actors, "actor_restarts": st.actor_restarts,
                "wall_s": self.elapsed, "online_s": self.budget.online_s, "cpu_s": self.budget.cpu_s()}

    def finish(self, on_episode: Callable[[], None] | None = None) -> dict[str, Any]:
        """Select, save the shipped actor and the summary; returns the summary."""
        learner = self.parts.learner
        self.selection.select(learner.weights(), self.books.rate, on_episode, self.budget.fits)
        self.checkpoint()  # the learner's own state, before the shipped weights replace its actor
        live = learner.weights()
        learner.load_weights(self.selection.shipped["weights"])
        summary = self.summary()
        self.extra["summary"] = summary
        learner.save(self.dir.root, self.extra)
        learner.load_weights(live)
        return summary
