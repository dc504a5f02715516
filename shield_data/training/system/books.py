"""The books of received episodes: each finished online episode into the replay, the run's counters, the
curricula and the rolling success window of the final level; and what an episode known only from its log
(a resume, an actor that died mid-episode) would have reported."""

from __future__ import annotations

import collections
import pathlib
from typing import Any

import numpy as np

from shield_data import schema
from shield_data.episode import Episode
from shield_data.errors import LogError
from shield_data.logs import read_episode
from shield_data.progress import Note
from shield_data.training.data.episodes import add_episodes, from_episode
from shield_data.training.run_dir import RunDir
from shield_data.training.system.parts import Parts
from shield_data.training.system.runlog import RunLog
from shield_data.training.system.state import RunState


def row_from_log(path: pathlib.Path, ep: Episode) -> dict[str, Any]:
    """The report row of an episode known only from its log (resume): what the actor would have sent."""
    src = np.asarray(ep.source) == int(schema.ActionSource.CORRECTION)
    starts = int(np.sum(src[1:] & ~src[:-1]) + (1 if src.size and src[0] else 0))
    meta = ep.meta
    opts = {"epsilon": list(meta.get("epsilon", [0, 0, 0, 0])), "action_scale": meta.get("action_scale", 1.0)}
    return {"index": RunDir.log_index(path), "seed": meta.get("seed"), "path": path.name,
            "success": bool(ep.success and ep.complete), "steps": ep.num_steps,
            "sim_fault": bool(meta.get("sim_fault", False)), "version": meta.get("weights_version", 0),
            "takeovers": starts, "correction_steps": int(src.sum()), "level": meta.get("curriculum_level", 0),
            "options": opts, "actor": meta.get("actor", 0)}


class Books:
    """The received episodes of one run (its counts in the shared ``RunState``)."""

    def __init__(self, parts: Parts, state: RunState, runlog: RunLog, window: int) -> None:
        self.parts, self.state, self.runlog = parts, state, runlog
        self.recent: collections.deque[bool] = collections.deque(maxlen=window)
        """successes of the last ``window`` episodes at the curricula's final levels"""

    @property
    def rate(self) -> float:
        """The rolling success of the window (0 while it is empty)."""
        return sum(self.recent) / len(self.recent) if self.recent else 0.0

    @property
    def full(self) -> bool:
        return len(self.recent) == self.recent.maxlen

    def receive(self, ep: Episode | None, row: dict[str, Any]) -> None:
        """One finished online episode (its Episode and its report row) into the replay and the books."""
        st, cur = self.state, self.parts.curriculum
        if not row["sim_fault"]:  # a faulted episode is never used as data (it stays in its log, flagged)
            assert ep is not None
            self.add(ep)
        st.ingested.append(row["path"])
        st.episodes += 1
        st.successes += int(row["success"])
        st.env_steps += int(row["steps"])
        st.episode_seconds += float(row.get("seconds", 0.0))
        st.log_seconds += float(row.get("log_seconds", 0.0))
        st.takeovers += int(row.get("takeovers", 0))
        a = str(row.get("actor", 0))
        st.takeovers_by_actor[a] = st.takeovers_by_actor.get(a, 0) + int(row.get("takeovers", 0))
        st.correction_steps += int(row.get("correction_steps", 0))
        # only an episode run at the curricula's current levels counts towards their promotion and the window:
        # an asynchronous actor's episode may have started before the last promotion reached it
        ran_at = (row.get("level", cur.level), row.get("options", {}).get("action_scale", cur.action.scale))
        if ran_at != (cur.level, cur.action.scale):
            return
        at_final = cur.final
        for note in cur.update(row["success"]):
            self.runlog.event(Note(f"curriculum: {note}"))
        if at_final:
            self.recent.append(bool(row["success"]))
            st.recent_steps = [*st.recent_steps, int(row["steps"])][-(self.recent.maxlen or 1):]

    def add(self, ep: Episode) -> None:
        """An episode's transitions into the replay (with the camera's frames for image modalities)."""
        from shield_data.sim_collect.observation import CAMERA_NAME

        camera = CAMERA_NAME if self.parts.featurizer.image else None
        add_episodes(self.parts.replay, self.parts.featurizer,
                     [from_episode(ep, camera, goal=self.parts.featurizer.privileged)])

    def read_log(self, path: pathlib.Path) -> Episode | None:
        """An online log as far as it was written; None when a kill left no whole step in it."""
        try:
            return read_episode(path, allow_incomplete=True)
        except LogError as exc:
            self.runlog.event(Note(f"{path.name} holds no whole step ({exc})"))
            return None

    def reload(self, run: RunDir) -> list[tuple[pathlib.Path, Episode | None]]:
        """A resumed run's online logs: those it had received before its checkpoint back into the replay
        only; the others (finished after the checkpoint, or torn by a kill) returned, to be received anew."""
        done = set(self.state.ingested)
        fresh = []
        for p in run.online_log_paths():
            ep = self.read_log(p)
            if p.name not in done:
                fresh.append((p, ep))
            elif ep is not None and ep.num_steps and not ep.meta.get("sim_fault"):
                self.add(ep)
        return fresh

    def source_counts(self) -> dict[str, int]:
        """Replay rows by ``ActionSource`` label."""
        return dict(zip([s.label for s in schema.ActionSource], self.parts.replay.source_counts.tolist()))
