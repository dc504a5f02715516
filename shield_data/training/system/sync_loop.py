"""``SyncLoop`` (``--sync``): actor and learner alternating in one process. The actor rolls an episode out with
the learner's own network, the learner then makes the episode's updates, and a validation that is due runs
in place. Bit-reproducible for a seed."""

from __future__ import annotations

import contextlib

from shield_data.training.acting.corrector import takeovers_allowed, viewer_teleop
from shield_data.training.system.actor_spec import build_actor
from shield_data.training.system.run import Run
from shield_data.training.system.seeds import online_seed


class SyncLoop:
    """Actor and learner alternating in one process (bit-reproducible for a seed)."""

    def __init__(self, run: Run) -> None:
        self.run = run
        p = run.parts
        self.actor = build_actor(p.actor_spec)
        self.actor.network = p.learner.actor  # the learner's own network acts
        self.actor.policy.actor = p.learner.actor
        self.stack = contextlib.ExitStack()
        if p.actor_spec.corrector == "teleop":
            self.actor.corrector = viewer_teleop(self.actor.env, self.stack)

    def go(self) -> None:
        with self.stack:
            self._go()

    def keepalive(self) -> None:
        """Nothing waits on this process."""

    def _go(self) -> None:
        run, cfg, learner = self.run, self.run.cfg, self.run.parts.learner
        while not run.done():
            i = run.state.next_index
            path = run.dir.online_log(i) if cfg.log_online else None
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                if path.exists():  # a resumed run: never overwrite a log
                    run.state.next_index += 1
                    continue
            ctl = run.control()
            meta = {"learner_steps": learner.steps, "phase": "online", "curriculum_level": ctl["level"],
                    "actor": 0, "weights_version": learner.steps}
            out = self.actor.run(index=i, seed=online_seed(cfg.seed, i), out_path=path, options=ctl["options"],
                                 meta=meta, takeovers_left=takeovers_allowed(ctl, 0, run.state.takeovers))
            run.state.next_index += 1
            r = out.result
            row = out.report_row(level=ctl["level"], options=ctl["options"], version=learner.steps,
                                 learner_steps=learner.steps, actor=0)
            run.books.receive(r.episode, row)
            m = run.learn(int(round(r.steps * cfg.budget.updates_per_step)))
            if (due := run.after_episode(row, m or {})) is not None:
                run.validate_now(due)
