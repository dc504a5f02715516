"""The SHIELD learning system composed from its parts (paper Sec. III-IV, Fig. 1), in the Acme shape.

Parts, each swappable and tested on its own: a learner (``ddpg.DDPGLearner``, or ``sac.SACLearner`` on
LeRobot's SAC: ``--algo``, ``algos``), a replay (``replay``: uniform and never evicting by default; RLPD's
symmetric sampler wraps it), a demonstration source (``demos``), the curricula (``curriculum``), a
corrector (``actor.make_corrector``) and the actor (``actor.EpisodeActor``). ``build_parts`` composes them
from one ``TrainConfig``; two loops drive them:

* ``SyncLoop`` (``--sync``): one process; the actor rolls an episode out with the learner's own network,
  the learner then updates. Bit-reproducible for a seed.
* ``AsyncLoop`` (the default): the learner updates continuously in this process, as far as the env
  steps received allow (``updates_per_step`` each; the actors, in turn, wait while it is behind), and
  publishes weights every ``publish_every`` updates; ``--actors N`` actor processes (``actor_process``) roll out the latest
  weights, log each episode to MCAP and report it; the learner reads the logs into the replay. A
  validation goes to the validator process (``validator``, started at the first one) with a snapshot of
  the weights, and the learner goes on updating until its verdict. Heartbeats and deadlines keep a dead or
  stalled actor or validator from hanging the learner (it is restarted and rejoins); a dead learner stops
  them; Ctrl-C stops everything and leaves a resumable run.

Both share ``Run``: the bookkeeping of every received episode (replay, curricula, rolling window,
corrections, checkpoints, the validation that decides what is shipped). ``Run.checkpoint`` saves the full
learner state and the run state, so ``shield-data train --resume RUN_DIR`` continues after a kill -9,
rebuilding the replay from the dataset plus every online log.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import os
import pathlib
import subprocess
import sys
import time
import uuid
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError

from shield_data import schema
from shield_data.errors import ConfigError, LogError, one_line
from shield_data.files import atomic_path, write_atomic
from shield_data.logs import read_episode
from shield_data.progress import Note, StopReason, TrainProgress
from shield_data.sim_collect.collector import episode_log_name, episode_seed
from shield_data.training.acting.actor import EpisodeActor, correction_shares, open_teleop, takeovers_allowed
from shield_data.training.acting.curriculum import Curriculum
from shield_data.training.agents.ddpg import DDPGLearner
from shield_data.training.agents.registry import learner_config, make_learner
from shield_data.training.agents.sac import SACLearner
from shield_data.training.data.demos import DemoSource
from shield_data.training.data.episodes import add_episodes, from_episode
from shield_data.training.data.features import Featurizer
from shield_data.training.data.replay import PrioritizedReplay, Replay, SymmetricReplay, UniformReplay
from shield_data.training.system.actor_process import (
    LEARNER_ALIVE,
    SPEC,
    WEIGHTS,
    actor_alive,
    actor_report,
    build_actor,
)
from shield_data.training.system.transport import Heartbeat, ReportTail, WeightStore, read_reports
from shield_data.training.system.validator import ALIVE as VALIDATOR_ALIVE
from shield_data.training.system.validator import LOG as VALIDATOR_LOG
from shield_data.training.system.validator import REPORT as VALIDATOR_REPORT
from shield_data.training.system.validator import REQUEST as VALIDATION_REQUEST
from shield_data.training.system.validator import VALIDATION_SEED_OFFSET, run_round, validation_actor

CHECKPOINT_DIR = "checkpoint"
STATE_FILE = "state.json"
BEST_WINDOW_FILE = "best_actor.safetensors"
"""In the checkpoint: the actor weights that ended the best rolling window."""
BEST_VALIDATED_FILE = "best_validated_actor.safetensors"
"""In the checkpoint: the best-scoring weights of the validations during training."""
TRAIN_SEED_OFFSET = 1_000_003
"""Online episode i of a run seeded s is seeded ``episode_seed(s + TRAIN_SEED_OFFSET, i)``."""


# ------------------------------------------------------------------------------------------- composition
@dataclasses.dataclass
class Parts:
    """The composed system: what ``build_parts`` makes from a ``TrainConfig``."""

    learner: DDPGLearner | SACLearner
    replay: Replay
    demos: DemoSource
    curriculum: Curriculum
    featurizer: Featurizer
    task: Any
    actor_spec: dict[str, Any]


def make_replay(cfg: Any, obs_dim: int, action_dim: int) -> Replay:
    """The replay a config asks for: uniform (never evicting) by default, TD-prioritised with
    ``--replay.prioritized``, symmetric (RLPD) where the learner config has a ``demo_fraction``; its targets
    use the chosen learner's ``gamma`` and ``n_step``."""
    lc = learner_config(cfg)
    kw = {"gamma": lc.gamma, "n_step": lc.n_step}
    if cfg.replay.prioritized:
        return PrioritizedReplay(obs_dim, action_dim, alpha=cfg.replay.alpha, beta=cfg.replay.beta, **kw)
    if getattr(lc, "demo_fraction", None) is not None:
        return SymmetricReplay(UniformReplay(obs_dim, action_dim, **kw), lc.demo_fraction)
    return UniformReplay(obs_dim, action_dim, **kw)


def build_parts(cfg: Any, demos: DemoSource, featurizer: Featurizer, task: Any) -> Parts:
    """Compose the parts of ``cfg`` (a ``loop.TrainConfig``) around an opened demonstration source."""
    learner = make_learner(cfg, demos.action_dim, featurizer.indices, featurizer.scale)
    lc, algo = learner_config(cfg), getattr(cfg, "algo", "ddpgfd")
    replay = make_replay(cfg, featurizer.dim, demos.action_dim)
    add_episodes(replay, featurizer, demos.episodes(reset_poses=featurizer.frame == "base"))
    curriculum = Curriculum.for_task(task, cfg.curriculum)
    spec = {"task": cfg.task, "epsilon": None if cfg.epsilon is None else list(cfg.epsilon),
            "modality": cfg.modality, "robot": cfg.robot, "condition": cfg.condition,
            "sensor_noise": cfg.sensor_noise, "vae": None if cfg.vae is None else str(cfg.out / "vae"),
            "obs_indices": featurizer.indices, "obs_scale": featurizer.scale, "action_dim": demos.action_dim,
            "obs_frame": featurizer.frame, "obs_origin": featurizer.origin,
            "algo": algo, "hidden": list(lc.hidden), "latent_dim": getattr(lc, "latent_dim", None),
            "corrector": cfg.corrector, "seed": cfg.seed, "policy_id": f"{algo}:{cfg.out.name}",
            "noise": getattr(lc, "exploration_noise", 0.0), "actors": cfg.actors,
            "deadline_s": cfg.heartbeat_deadline_s, "heartbeat_s": 0.5, "start_index": 0}
    return Parts(learner, replay, demos, curriculum, featurizer, task, spec)


# -------------------------------------------------------------------------------------------- run state
@dataclasses.dataclass
class RunState:
    """What a checkpoint keeps besides the learner (JSON)."""

    episodes: int = 0
    successes: int = 0
    env_steps: int = 0
    takeovers: int = 0
    takeovers_by_actor: dict[str, int] = dataclasses.field(default_factory=dict)
    correction_steps: int = 0
    online_s: float = 0.0
    version: int = 0
    next_index: int = 0
    recent: list[bool] = dataclasses.field(default_factory=list)
    ingested: list[str] = dataclasses.field(default_factory=list)
    best_rate: float = -1.0
    best_at: int | None = None
    best_validated: float = -1.0
    best_validated_at: int | None = None
    validations: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    next_validation: int = 0
    curriculum: dict[str, Any] = dataclasses.field(default_factory=dict)
    actor_restarts: int = 0
    cpu_s: float = 0.0
    episode_seconds: float = 0.0
    """the online episodes' own seconds in their actors (rows' ``seconds``), over ``env_steps``"""


class Run:
    """The shared bookkeeping of both loops; see the module doc."""

    def __init__(self, cfg: Any, parts: Parts, runlog: Any, extra: dict[str, Any]) -> None:
        self.cfg, self.parts, self.runlog, self.extra = cfg, parts, runlog, extra
        self.state = RunState()
        self.recent: collections.deque[bool] = collections.deque(maxlen=cfg.window)
        self.t0 = time.perf_counter()
        self.t_online: float | None = None
        self.best_state: dict[str, torch.Tensor] | None = None
        self.validated_state: dict[str, torch.Tensor] | None = None  # the best-scoring validated weights
        self.stop: StopReason | None = None
        self.stop_reason = ""
        self.shipped: dict[str, Any] = {}
        self._validator: EpisodeActor | None = None
        self.validation_pending = False  # a candidate is with the asynchronous loop's validator process
        self._block_floor = 0  # the first seed block not reserved by a pending validation
        self.loop: Any = None
        self._cpu0 = cpu_seconds()

    # ---------------------------------------------------------------------------------------- offline
    def offline(self) -> None:
        learner, cfg = self.parts.learner, self.cfg
        self.runlog.event(Note(f"offline: {len(self.parts.replay)} transitions from {self.parts.replay.episodes} "
                               f"dataset episodes; {cfg.offline_steps} updates"))
        done = 0
        while done < cfg.offline_steps:
            n = min(500, cfg.offline_steps - done)
            m = learner.run(self.parts.replay, n)
            done += n
            self.runlog.metrics({"phase": "offline", "learner_steps": learner.steps, **m, "wall_s": self.elapsed})
            self.tick("offline", 0)
        learner.save(cfg.out, self.extra)

    # ---------------------------------------------------------------------------------------- helpers
    @property
    def learning_starts(self) -> int:
        """Replay rows before the learner's first update: a batch of online transitions when the run has no
        demonstrations (``--no-demos``); none otherwise."""
        return 0 if getattr(self.cfg, "demos", True) else learner_config(self.cfg).batch_size

    @property
    def online_updates(self) -> int:
        """The learner's updates since the offline phase: what both sides of the rate limiter count."""
        return self.parts.learner.steps - self.cfg.offline_steps

    def updates_due(self, n: int) -> int:
        """Of ``n`` updates, how many the learner may make now: at most ``updates_per_step`` per env step
        received (past ``learning_starts``). The other side of the rate limiter (Acme's SampleToInsertRatio
        blocks the learner too): an asynchronous learner never trains ahead of its data, e.g. on the
        demonstrations alone while its actors start up."""
        if self.cfg.updates_per_step <= 0:
            return n
        due = (self.state.env_steps - self.learning_starts) * self.cfg.updates_per_step - self.online_updates
        return max(0, min(n, int(due)))

    def learn(self, n: int) -> dict[str, float] | None:
        """``n`` learner updates, or None while the replay holds fewer than ``learning_starts`` rows."""
        if len(self.parts.replay) < max(1, self.learning_starts):
            return None
        return self.parts.learner.run(self.parts.replay, n)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    @property
    def online_s(self) -> float:
        """Online wall time used, over every process of the run (a resumed run counts its earlier time)."""
        if self.t_online is None:
            return self.state.online_s
        return self.state.online_s + time.perf_counter() - self.t_online

    @property
    def budget_left(self) -> float:
        return max(0.0, self.cfg.online_minutes * 60 - self.online_s)

    @property
    def rate(self) -> float:
        return sum(self.recent) / len(self.recent) if self.recent else 0.0

    def tick(self, phase: str, episode: int) -> None:
        won, n = self.parts.curriculum.level_window()
        self.runlog.event(TrainProgress(seed=self.cfg.seed, phase=phase, episode=episode,
                                        learner_steps=self.parts.learner.steps, recent_success=self.rate,
                                        curriculum_level=self.parts.curriculum.level, elapsed_s=self.elapsed,
                                        budget_left_s=self.budget_left if phase == "online" else None,
                                        replay=len(self.parts.replay), final_episodes=len(self.recent),
                                        level_success=won / n if n else 0.0, level_episodes=n))

    def control(self, stop: bool = False) -> dict[str, Any]:
        """The control block published with the weights."""
        left = counted = None
        if self.cfg.corrector != "none":  # each actor's share of the budget, less its takeovers counted here
            n = 1 if self.cfg.sync else self.cfg.actors
            counted = [self.state.takeovers_by_actor.get(str(i), 0) for i in range(n)]
            left = [max(0, s - c) for s, c in zip(correction_shares(self.cfg.correction_budget, n), counted)]
        allowed = None  # the rate limiter: actors wait while the learner is behind updates_per_step
        if self.cfg.updates_per_step > 0:
            behind = self.online_updates / self.cfg.updates_per_step
            allowed = int(behind) + self.learning_starts + self.cfg.actors * self.parts.task.max_steps
        return {"options": self.parts.curriculum.options(), "level": self.parts.curriculum.level,
                "corrections_left": left, "takeovers_counted": counted, "stop": stop, "env_steps": self.state.env_steps,
                "allowed_env_steps": allowed, "max_episodes": self.cfg.online_episodes}

    def source_counts(self) -> dict[str, int]:
        return dict(zip([s.label for s in schema.ActionSource], self.parts.replay.source_counts.tolist()))

    def start_online(self) -> None:
        self.t_online = time.perf_counter()

    def done(self) -> bool:
        """Whether the online phase should stop (and why, in ``self.stop``)."""
        if self.stop is not None:
            return True
        if self.state.episodes >= self.cfg.online_episodes:
            self.stop, self.stop_reason = StopReason.EPISODES, "online_episodes reached"
        elif self.online_s > self.cfg.online_minutes * 60:
            self.stop, self.stop_reason = StopReason.TIME, "online_minutes reached"
        elif (self.cfg.cpu_minutes is not None
              and self.cpu_s() + self.selection_reserve_s() > self.cfg.cpu_minutes * 60):
            self.stop, self.stop_reason = StopReason.TIME, "cpu_minutes reached"
        return self.stop is not None

    def selection_reserve_s(self) -> float:
        """CPU seconds the final selection would take if the run stopped now, which the CPU budget keeps for
        it: ``select``'s candidates, each validated on ``validation_episodes``, at the seconds per episode this
        run's validations have taken so far; before the first one, at the online episodes' seconds per env
        step times the task's ``max_steps`` (a validation of a policy that still fails runs to the time limit),
        and 0 before any online episode."""
        if self.shipped or self.cfg.validation_episodes == 0:
            return 0.0
        timed = [v for v in self.state.validations if v.get("episodes") and v.get("seconds") is not None]
        if timed:
            per_episode = sum(v["seconds"] for v in timed) / sum(v["episodes"] for v in timed)
        elif self.state.env_steps > 0:
            per_episode = self.state.episode_seconds / self.state.env_steps * self.parts.task.max_steps
        else:
            return 0.0
        candidates = 1 + (self.best_state is not None) + (self.validated_state is not None)
        return candidates * self.cfg.validation_episodes * per_episode

    def cpu_s(self) -> float:
        """CPU seconds of the run so far: this process, its finished children and its live actors, plus
        what a resumed run had used before."""
        return self.state.cpu_s + cpu_seconds() + sum(proc_cpu_seconds(pid) for pid in self.live_pids()) - self._cpu0

    def live_pids(self) -> list[int]:
        return [] if self.loop is None else self.loop.live_pids()

    # ---------------------------------------------------------------------------------------- episodes
    def receive(self, ep: Any, row: dict[str, Any]) -> None:
        """One finished online episode (its Episode and its report row) into the replay and the books."""
        st, cur = self.state, self.parts.curriculum
        if not row["sim_fault"]:  # a faulted episode is never used as data (it stays in its log, flagged)
            add_episodes(self.parts.replay, self.parts.featurizer, [from_episode(ep, self._camera)])
        st.ingested.append(row["path"])
        st.episodes += 1
        st.successes += int(row["success"])
        st.env_steps += int(row["steps"])
        st.episode_seconds += float(row.get("seconds", 0.0))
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

    @property
    def _camera(self) -> str | None:
        from shield_data.sim_collect.observation import CAMERA_NAME

        return CAMERA_NAME if self.parts.featurizer.image else None

    def after_episode(self, row: dict[str, Any], metrics: dict[str, float]) -> None:
        """Metrics, progress, best-window snapshot, checkpoint cadence and the validated stop."""
        st, learner, cfg = self.state, self.parts.learner, self.cfg
        opts = self.parts.curriculum.options()
        self.runlog.metrics({"phase": "online", "episode": row["index"], "success": row["success"],
                             "steps": row["steps"], "curriculum_level": row.get("level", 0),
                             "epsilon": list(row.get("options", opts)["epsilon"]),
                             "action_scale": row.get("options", opts).get("action_scale", 1.0),
                             "learner_steps": learner.steps, "recent_success": self.rate,
                             "replay": len(self.parts.replay), "replay_sources": self.source_counts(),
                             "env_steps": st.env_steps, "corrections": st.takeovers,
                             "correction_steps": st.correction_steps, "actor_version": row.get("version", 0),
                             "actor": row.get("actor", 0), "window_n": len(self.recent), "cpu_s": self.cpu_s(), **metrics,
                             "wall_s": self.elapsed}, flush=True)
        self.tick("online", st.episodes)
        full = len(self.recent) == cfg.window
        if full and self.rate > st.best_rate:
            st.best_rate, st.best_at = self.rate, row["index"]
            self.best_state = {k: v.detach().clone() for k, v in learner.actor.state_dict().items()}
        if st.episodes % cfg.checkpoint_every == 0:
            self.checkpoint()
        # The rolling window mixes the weights of many updates; once it is close to the target, the current
        # weights are checked on their own held-out validation seeds, and only a pass ships them.
        if full and self.rate >= self.trigger and st.episodes >= st.next_validation and not self.validation_pending:
            weights = learner.actor.state_dict()
            if self.loop is not None and self.loop.validates_aside:  # the learner goes on meanwhile
                self.loop.request_validation(weights, row["index"])
            else:
                self.judge(self.validate_rounds(weights), weights, row["index"], self.rate)

    def validate_rounds(self, weights: dict[str, torch.Tensor]) -> list[tuple[int, int]]:
        """Validate ``weights`` in place on up to ``validation_rounds`` fresh blocks, stopping at a failed
        round; returns each round's (successes, episodes run)."""
        need = self.need
        rounds: list[tuple[int, int]] = []
        while len(rounds) < self.cfg.validation_rounds and (not rounds or rounds[-1][0] >= need):
            rounds.append(self.validate(weights, early_stop=True))
        return rounds

    @property
    def trigger(self) -> float:
        """The rolling success (full window) at which the current weights are validated."""
        return self.cfg.validate_at if self.cfg.validation_episodes > 0 else self.cfg.target_success

    @property
    def need(self) -> int:
        """Successes a validation round needs to pass."""
        return math_ceil(self.cfg.target_success * self.cfg.validation_episodes)

    def judge(self, rounds: list[tuple[int, int]], weights: dict[str, torch.Tensor], index: int,
              rate: float, *, started: int | None = None) -> None:
        """What validation ``rounds`` of ``weights`` (the actor after episode ``index``, at rolling success
        ``rate``) decide: the best-scoring validated weights so far, and a pass ships them and stops the run;
        otherwise the next validation may start ``revalidate_after`` episodes after this one started
        (``started``: the episode count then, where the validator process ran it beside the learner; None: now,
        where it stopped the learner)."""
        st, cfg = self.state, self.cfg
        k, n = sum(r[0] for r in rounds), sum(r[1] for r in rounds)
        if k / n > st.best_validated:  # early-stopped: a better actor runs longer before its failures end it
            st.best_validated, st.best_validated_at = k / n, index
            self.validated_state = {name: w.detach().clone() for name, w in weights.items()}
        scores = ", ".join(f"{a}/{b}" for a, b in rounds)
        if len(rounds) == cfg.validation_rounds and rounds[-1][0] >= self.need:
            self.ship(weights, f"validated at episode {index}: {scores}", k / n)
            self.stop = StopReason.TARGET
            self.stop_reason = (f"recent success {rate:.2f} >= {self.trigger} and validation "
                                f"{scores} >= {cfg.target_success} on held-out seeds")
        else:
            gap = cfg.revalidate_after if cfg.revalidate_after is not None else max(1, cfg.window // 5)
            st.next_validation = (st.episodes if started is None else started) + gap

    # -------------------------------------------------------------------------------------- validation
    def validate(self, weights: dict[str, torch.Tensor], *, early_stop: bool,
                 block: int | None = None) -> tuple[int, int]:
        """Run ``weights`` without a corrector at the final curriculum level on validation seed block ``block``
        (None: the next unused one); early stop once more failures than the target allows. Returns
        (successes, episodes run)."""
        cfg = self.cfg
        n = cfg.validation_episodes
        if n == 0:
            return 1, 1
        if block is None:
            block = self.next_block()
        if self._validator is None:
            self._validator = validation_actor(self.parts.actor_spec)
        v = self._validator
        v.load_weights({k: t.detach().clone() for k, t in weights.items()})
        # actors must not take a long validation for a dead learner
        beat = None if self.loop is None else self.loop.keepalive
        t = time.perf_counter()
        k, ran = run_round(v, seed=cfg.seed, block=block, episodes=n, need=self.need, early_stop=early_stop,
                           options=self.final_options(), on_episode=beat)
        self.record_validation(block, k, ran, self.parts.learner.steps, time.perf_counter() - t)
        return k, ran

    def final_options(self) -> dict[str, Any]:
        """The reset options a validation runs at: the final curriculum level, full action scale."""
        final: dict[str, Any] = {"epsilon": tuple(self.parts.curriculum.task.target), "action_scale": 1.0}
        if self.parts.curriculum.task.socket is not None:
            final["socket_range"], final["socket_speed"] = self.parts.curriculum.task.socket
        return final

    def record_validation(self, block: int, k: int, ran: int, learner_steps: int, seconds: float,
                          **extra: Any) -> None:
        """A validation round into the run state, the train log and the progress events."""
        row = {"phase": "validation", "block": block, "successes": k, "episodes": ran,
               "learner_steps": learner_steps, "passed": k >= self.need, "wall_s": self.elapsed,
               "seconds": seconds, **extra}
        self.state.validations.append(row)
        self.runlog.metrics(row, flush=True)
        self.runlog.event(Note(f"validation: {k}/{ran} on held-out seeds ({'passed' if row['passed'] else 'failed'})"))

    def reserve_blocks(self, n: int) -> list[int]:
        """``n`` fresh seed blocks for a validation that runs elsewhere (the validator process)."""
        b = self.next_block()
        self._block_floor = b + n
        return list(range(b, b + n))

    def next_block(self) -> int:
        """The first validation seed block no validation has used (rows from before blocks all used block 0)."""
        return max(1 + max((v.get("block", 0) for v in self.state.validations), default=-1), self._block_floor)

    def ship(self, weights: dict[str, torch.Tensor], selected: str, success: float) -> None:
        self.shipped = {"weights": {k: v.detach().clone() for k, v in weights.items()}, "selected": selected,
                        "success": success}

    def select(self) -> None:
        """Without a validated stop: validate in full the last weights, the best window's and the best-scoring
        validated ones, and ship the best (the first of a tie in that order)."""
        if self.shipped:
            return
        learner = self.parts.learner
        last = {k: v.detach().clone() for k, v in learner.actor.state_dict().items()}
        if self.state.episodes == 0 or self.cfg.validation_episodes == 0:
            self.ship(last, "last", self.rate)
            return
        st = self.state
        candidates = [(last, "last (")]
        if self.best_state is not None:
            candidates.append((self.best_state, f"best window (ending at episode {st.best_at}, success "
                                                f"{st.best_rate:.2f}; "))
        if self.validated_state is not None:
            candidates.append((self.validated_state, f"best validated (at episode {st.best_validated_at}; "))
        best: tuple[int, dict[str, torch.Tensor], str, float] | None = None
        block = self.next_block()  # one fresh block for all the candidates: a fair comparison
        for weights, what in candidates:
            k, n = self.validate(weights, early_stop=False, block=block)
            if best is None or k > best[0]:
                best = (k, weights, f"{what}validation {k}/{n})", k / n)
        assert best is not None
        self.ship(*best[1:])

    # -------------------------------------------------------------------------------------- checkpoints
    def checkpoint(self) -> None:
        """Learner state + run state (+ the current actor, so the run dir is always evaluable)."""
        ck = self.cfg.out / CHECKPOINT_DIR
        ck.mkdir(parents=True, exist_ok=True)
        learner = self.parts.learner
        st = self.state
        st.curriculum = self.parts.curriculum.state_dict()
        st.recent = list(self.recent)
        st.online_s = self.online_s
        if self.t_online is not None:
            self.t_online = time.perf_counter()
        now = cpu_seconds() + sum(proc_cpu_seconds(pid) for pid in self.live_pids())
        st.cpu_s += now - self._cpu0
        self._cpu0 = now
        name = f"learner_{learner.steps:09d}.safetensors"
        learner.save_state(ck / name)
        from safetensors.torch import save_file

        for state, file in ((self.best_state, BEST_WINDOW_FILE), (self.validated_state, BEST_VALIDATED_FILE)):
            if state is not None:
                with atomic_path(ck / file) as tmp:
                    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp))
        write_atomic(ck / STATE_FILE, json.dumps({"learner": name, **dataclasses.asdict(st)}))
        for old in ck.glob("learner_*.safetensors"):
            if old.name != name:
                old.unlink(missing_ok=True)
        learner.save(self.cfg.out, self.extra)

    def restore(self) -> None:
        """Load the last checkpoint and put every online log into the replay: logs ingested before it only
        into the replay, later ones (finished after the checkpoint, or torn by a kill) as newly received
        episodes, so no logged interaction is lost."""
        ck = self.cfg.out / CHECKPOINT_DIR
        try:
            data = json.loads((ck / STATE_FILE).read_text())
            name = data.pop("learner")
            self.state = RunState(**data)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError("--resume", str(self.cfg.out), f"{ck / STATE_FILE}: not a checkpoint state this "
                                                             f"version reads ({type(exc).__name__}: {exc})") from None
        try:
            self.parts.learner.restore_state(ck / name)
        except (OSError, SafetensorError, KeyError, ValueError, RuntimeError) as exc:
            raise ConfigError("--resume", str(self.cfg.out), f"{ck / name}: not a learner state this run can "
                                                             f"restore ({type(exc).__name__}: {one_line(exc, 300)})") from None
        self.parts.curriculum.load_state_dict(self.state.curriculum)
        self.recent.extend(self.state.recent)
        from safetensors.torch import load_file

        if (ck / BEST_WINDOW_FILE).is_file():
            self.best_state = load_file(str(ck / BEST_WINDOW_FILE))
        if (ck / BEST_VALIDATED_FILE).is_file():
            self.validated_state = load_file(str(ck / BEST_VALIDATED_FILE))
        done = set(self.state.ingested)
        fresh = []
        for p in sorted((self.cfg.out / "online_logs").glob("episode_*.mcap")):
            ep = self.read_log(p)
            if p.name not in done:
                fresh.append((p, ep))
            elif ep is not None and ep.num_steps and not ep.meta.get("sim_fault"):
                add_episodes(self.parts.replay, self.parts.featurizer, [from_episode(ep, self._camera)])
        self.runlog.event(Note(f"resumed at episode {self.state.episodes}, learner step {self.parts.learner.steps}; "
                               f"{len(done)} logged episodes back in the replay, {len(fresh)} received anew"))
        for p, ep in fresh:
            self.receive_log(p, ep)

    def read_log(self, path: pathlib.Path) -> Any:
        """An online log as far as it was written; None when a kill left no whole step in it."""
        try:
            return read_episode(path, allow_incomplete=True)
        except LogError as exc:
            self.runlog.event(Note(f"{path.name} holds no whole step ({exc})"))
            return None

    def receive_log(self, path: pathlib.Path, ep: Any) -> None:
        """An episode known only from its log (a resume, or an actor that died mid-episode) into the books as
        what it recorded; one without a whole step still spends its episode index."""
        st = self.state
        st.next_index = max(st.next_index, int(path.stem.split("_")[-1]) + 1)
        if ep is None or not ep.num_steps:
            st.ingested.append(path.name)
            st.episodes += 1
            return
        row = row_from_log(path, ep)
        self.receive(ep, row)
        if not self.done():
            self.after_episode(row, self.parts.learner.last_metrics)

    def summary(self) -> dict[str, Any]:
        st, learner = self.state, self.parts.learner
        return {"offline_steps": self.cfg.offline_steps, "online_episodes": st.episodes,
                "online_successes": st.successes, "env_steps": st.env_steps, "learner_steps": learner.steps,
                "replay_size": len(self.parts.replay), "replay_source_counts": self.source_counts(),
                "corrections": st.takeovers, "correction_steps": st.correction_steps,
                "stop_reason": self.stop_reason, "stop": (self.stop or StopReason.EPISODES).value,
                "seed": self.cfg.seed, "final_window_success": self.rate,
                "selected_actor": self.shipped.get("selected", "last"),
                "selected_success": self.shipped.get("success", self.rate),
                "validations": st.validations, "mode": "sync" if self.cfg.sync else "async",
                "actors": 0 if self.cfg.sync else self.cfg.actors, "actor_restarts": st.actor_restarts,
                "wall_s": self.elapsed, "online_s": self.online_s, "cpu_s": self.cpu_s()}

    def finish(self) -> dict[str, Any]:
        """Select, save the shipped actor and the summary; returns the summary."""
        self.select()
        learner = self.parts.learner
        self.checkpoint()  # the learner's own state, before the shipped weights replace its actor
        live = {k: v.detach().clone() for k, v in learner.actor.state_dict().items()}
        learner.actor.load_state_dict(self.shipped["weights"])
        summary = self.summary()
        self.extra["summary"] = summary
        learner.save(self.cfg.out, self.extra)
        learner.actor.load_state_dict(live)
        return summary


def row_from_log(path: pathlib.Path, ep: Any) -> dict[str, Any]:
    """The report row of an episode known only from its log (resume): what the actor would have sent."""
    src = np.asarray(ep.source) == int(schema.ActionSource.CORRECTION)
    starts = int(np.sum(src[1:] & ~src[:-1]) + (1 if src.size and src[0] else 0))
    meta = ep.meta
    opts = {"epsilon": list(meta.get("epsilon", [0, 0, 0, 0])), "action_scale": meta.get("action_scale", 1.0)}
    return {"index": int(path.stem.split("_")[-1]), "seed": meta.get("seed"), "path": path.name,
            "success": bool(ep.success and ep.complete), "steps": ep.num_steps,
            "sim_fault": bool(meta.get("sim_fault", False)), "version": meta.get("weights_version", 0),
            "takeovers": starts, "correction_steps": int(src.sum()), "level": meta.get("curriculum_level", 0),
            "options": opts, "actor": meta.get("actor", 0)}


def cpu_seconds() -> float:
    """CPU seconds of this process and of its waited-for children (the actor processes) so far."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def proc_cpu_seconds(pid: int) -> float:
    """CPU seconds (user + system) of a live process from /proc (0 where unavailable)."""
    try:
        fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


def end_process(proc: Any) -> None:
    """End a process still running (a ``subprocess.Popen`` or a launcher's handle): SIGTERM, then SIGKILL
    if it has not exited within 5 s."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def math_ceil(x: float) -> int:
    """ceil with a tolerance, so 0.99 * 100 is 99."""
    import math

    return int(math.ceil(x - 1e-9))


# ------------------------------------------------------------------------------------------- the loops
class SyncLoop:
    """Actor and learner alternating in one process (bit-reproducible for a seed)."""

    validates_aside = False
    """Validations run in place, between episodes."""

    def __init__(self, run: Run) -> None:
        self.run = run
        run.loop = self
        p = run.parts
        spec = p.actor_spec
        self.actor = build_actor(spec)
        self.actor.network = p.learner.actor  # the learner's own network acts
        self.actor.policy.actor = p.learner.actor
        self.stack = contextlib.ExitStack()
        if spec.get("corrector") == "teleop":
            open_teleop(self.actor, self.stack)

    def go(self) -> None:
        with self.stack:
            self._go()

    def _go(self) -> None:
        run, cfg, learner = self.run, self.run.cfg, self.run.parts.learner
        logs = cfg.out / "online_logs"
        while not run.done():
            i = run.state.next_index
            path = logs / episode_log_name(i) if cfg.log_online else None
            if path is not None:
                path.parent.mkdir(parents=True, exist_ok=True)
                if path.exists():  # a resumed run: never overwrite a log
                    run.state.next_index += 1
                    continue
            ctl = run.control()
            meta = {"learner_steps": learner.steps, "phase": "online", "curriculum_level": ctl["level"],
                    "actor": 0, "weights_version": learner.steps}
            out = self.actor.run(index=i, seed=episode_seed(cfg.seed + TRAIN_SEED_OFFSET, i), out_path=path,
                                 options=ctl["options"], meta=meta, takeovers_left=takeovers_allowed(ctl, 0, run.state.takeovers))
            run.state.next_index += 1
            r = out.result
            row = out.report_row(level=ctl["level"], options=ctl["options"], version=learner.steps,
                                 learner_steps=learner.steps, actor=0)
            run.receive(r.episode, row)
            m = run.learn(int(round(r.steps * cfg.updates_per_step)))
            run.after_episode(row, m or {})

    def live_pids(self) -> list[int]:
        return []

    def keepalive(self) -> None:
        """Nothing waits on this process."""


@dataclasses.dataclass
class _ActorProc:
    actor_id: int
    proc: subprocess.Popen | Any  # a launcher's handle (launchers.ActorHandle: a Popen, or a Ray actor's run)
    tail: ReportTail
    started: float


class AsyncLoop:
    """The learner here, ``cfg.actors`` actor processes; see the module doc."""

    POLL_UPDATES = 20
    """Learner updates between looks at the actors' reports."""
    STARTUP_S = 60.0
    """Seconds a spawned actor may take to its first heartbeat (on a busy machine its imports alone can take
    longer than a short ``heartbeat_deadline_s``, which would restart it for ever)."""

    def __init__(self, run: Run) -> None:
        self.run = run
        run.loop = self
        self.store = WeightStore(run.cfg.out / WEIGHTS)
        self.launcher: Any = None  # launchers.SubprocessLauncher, or RayLauncher (--executor ray); made by go()
        self.actors: dict[int, _ActorProc] = {}
        self.heartbeat = Heartbeat(run.cfg.out / LEARNER_ALIVE, period_s=0.5)
        self._last_pub = -1
        self._control: dict[str, Any] = {}
        self._last_check = 0.0
        # the validator process (validator.py): started at the first validation, restarted like an actor
        self.requests = WeightStore(run.cfg.out / VALIDATION_REQUEST)
        self.validator: subprocess.Popen | None = None
        self._validator_started = 0.0
        self._verdicts = ReportTail(run.cfg.out / VALIDATOR_REPORT)
        self._pending: dict[str, Any] | None = None

    @property
    def validates_aside(self) -> bool:
        """Validations go to the validator process (none to run: the window alone decides, in place)."""
        return self.run.cfg.validation_episodes > 0

    def live_pids(self) -> list[int]:
        # a Ray actor's pid is None (its worker may be on another node): its CPU time is not counted
        pids = [a.proc.pid for a in self.actors.values() if a.proc.pid is not None and a.proc.poll() is None]
        if self.validator is not None and self.validator.poll() is None:
            pids.append(self.validator.pid)
        return pids

    # ----------------------------------------------------------------------------------- validation
    def request_validation(self, weights: dict[str, torch.Tensor], index: int) -> None:
        """Hand a snapshot of ``weights`` (the actor after episode ``index``) to the validator process; the
        learner goes on updating, and ``poll_validator`` takes the verdict."""
        run, cfg = self.run, self.run.cfg
        snapshot = {k: v.detach().clone() for k, v in weights.items()}
        request = {"request": uuid.uuid4().hex, "blocks": run.reserve_blocks(cfg.validation_rounds),
                   "episodes": cfg.validation_episodes, "need": run.need, "seed": cfg.seed,
                   "options": run.final_options(), "stop": False}
        steps = run.parts.learner.steps
        self._pending = {"request": request, "weights": snapshot, "index": index, "rate": run.rate,
                         "learner_steps": steps, "episodes": run.state.episodes}
        run.validation_pending = True
        self.requests.publish(snapshot, version=index, learner_steps=steps, control=request)
        if self.validator is None:
            self.start_validator()

    def start_validator(self) -> None:
        out = self.run.cfg.out
        with open(out / VALIDATOR_LOG, "ab") as log:
            self.validator = subprocess.Popen([sys.executable, "-m", "shield_data.training.system.validator", str(out)],
                                              stdout=log, stderr=subprocess.STDOUT,
                                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self._validator_started = time.monotonic()

    def poll_validator(self) -> None:
        """Take the pending validation's verdict if it has come (``check_actors`` restarts a validator that
        died or stalled meanwhile)."""
        p = self._pending
        if p is None:
            return
        for row in self._verdicts.read():
            if row.get("request") != p["request"]["request"]:  # a verdict a restarted validator repeated
                continue
            run = self.run
            for r in row["rounds"]:
                run.record_validation(r["block"], r["successes"], r["episodes"], p["learner_steps"], r["seconds"],
                                      validator=True)
            rounds = [(r["successes"], r["episodes"]) for r in row["rounds"]]
            self._pending, run.validation_pending = None, False
            run.judge(rounds, p["weights"], p["index"], p["rate"], started=p["episodes"])
            return

    def stop_validator(self) -> None:
        if self.validator is None:
            return
        end_process(self.validator)
        if self._pending is not None:
            self.run.runlog.event(Note(f"the validation of the actor after episode {self._pending['index']} "
                                       "was still running at the stop; not counted"))
            self._pending, self.run.validation_pending = None, False

    def keepalive(self) -> None:
        """Tell the actors the learner is alive (during work that is not the update loop)."""
        self.heartbeat.beat()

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
        out = self.run.cfg.out
        proc = self.launcher.start(actor_id)  # launchers.SubprocessLauncher or RayLauncher
        old = self.actors.get(actor_id)
        tail = old.tail if old is not None else ReportTail(actor_report(out, actor_id))
        self.actors[actor_id] = _ActorProc(actor_id, proc, tail, time.monotonic())

    def check_actors(self) -> None:
        """Restart an actor that died or whose heartbeat is older than the deadline (killing it first)."""
        now = time.monotonic()
        if now - self._last_check < 0.5:
            return
        self._last_check = now
        for a in list(self.actors.values()):
            why = self._gone(a.proc, a.started, actor_alive(self.run.cfg.out, a.actor_id))
            if why:
                self.run.runlog.event(Note(f"actor {a.actor_id} {why}; restarting it"))
                self.run.state.actor_restarts += 1
                self.drain(a)
                self.take_torn(a.actor_id)
                self.spawn(a.actor_id)
        if self._pending is not None and self.validator is not None:  # it takes the request up again
            why = self._gone(self.validator, self._validator_started, self.run.cfg.out / VALIDATOR_ALIVE)
            if why:
                self.run.runlog.event(Note(f"validator {why}; restarting it"))
                self.start_validator()

    def _gone(self, proc: Any, started: float, alive: pathlib.Path) -> str:
        """Why a process must be restarted: it exited, or its heartbeat is older than the deadline (it is
        killed then); "" while it lives and beats."""
        if proc.poll() is not None:
            why = f"exited with code {proc.returncode}"
            if getattr(proc, "error", None):  # a Ray actor: what ended it
                why += f" ({proc.error})"
            return why
        deadline = self.run.cfg.heartbeat_deadline_s
        age, up = Heartbeat.age(alive), time.monotonic() - started
        # no beat since it was spawned: still starting (imports, sim), given the longer STARTUP_S
        limit = max(deadline, self.STARTUP_S) if age >= up else deadline
        if up > limit and age > limit:
            proc.kill()
            proc.wait()
            return f"stalled: no heartbeat for {age:.0f} s"
        return ""

    def take_torn(self, actor_id: int) -> None:
        """The log a dead actor left mid-episode (unreported) into the books as what it recorded, so no
        logged interaction is lost and the episode count reaches ``online_episodes``."""
        run, n = self.run, self.run.cfg.actors
        done = set(run.state.ingested)
        for p in sorted((run.cfg.out / "online_logs").glob("episode_*.mcap")):
            index = int(p.stem.split("_")[-1])
            if p.name in done or index < self._start or (index - self._start) % n != actor_id:
                continue
            run.receive_log(p, run.read_log(p))

    def drain(self, a: _ActorProc) -> int:
        """Receive the episodes an actor has reported since the last look."""
        run = self.run
        n = 0
        for row in a.tail.read():
            if row["path"] in run.state.ingested:  # a resumed run's report files hold the episodes it has
                continue
            path = run.cfg.out / "online_logs" / row["path"]
            ep = read_episode(path)
            stopped = run.done()
            run.receive(ep, row)
            if not stopped:  # past the stop an episode only goes into the books, as in shutdown
                run.after_episode(row, run.parts.learner.last_metrics)
            n += 1
        return n

    def go(self) -> None:
        run, cfg = self.run, self.run.cfg
        learner = run.parts.learner
        (cfg.out / "actors").mkdir(parents=True, exist_ok=True)
        (cfg.out / "online_logs").mkdir(parents=True, exist_ok=True)
        spec = {**run.parts.actor_spec, "start_index": run.state.next_index}
        self._start = run.state.next_index
        (cfg.out / SPEC).parent.mkdir(parents=True, exist_ok=True)
        write_atomic(cfg.out / SPEC, json.dumps(spec))
        self.publish()
        from shield_data.training.system.launchers import make_launcher

        self.launcher = make_launcher(cfg)
        for i in range(cfg.actors):
            self.spawn(i)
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
                n = run.updates_due(self.POLL_UPDATES)
                if n == 0:  # every env step received is trained on: wait for the actors' next episode
                    if self._last_pub != learner.steps:  # having told them how far they may run now
                        self.publish()
                    time.sleep(0.002)
                elif run.learn(n) is None:  # --no-demos: waiting for a batch of transitions
                    time.sleep(0.01)
                # a changed control block (corrections left, curriculum) goes out at once, not k updates later
                if learner.steps - self._last_pub >= cfg.publish_every or self._changed(run.control()):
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
                path = run.cfg.out / "online_logs" / row["path"]
                try:
                    ep = read_episode(path)
                except Exception:  # noqa: BLE001 - a log torn by the kill stays for resume
                    continue
                run.receive(ep, row)
        run.stop = stopping
        run.state.next_index = max([run.state.next_index, *[int(r["index"]) + 1 for r in self._all_reports()]])

    def _all_reports(self) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        for p in sorted((self.run.cfg.out / "actors").glob("actor_*.jsonl")):
            rows.extend(read_reports(p))
        return rows


def check_resumable(run_dir: pathlib.Path) -> None:
    """Refuse ``--resume`` of a directory that holds no checkpoint of a run."""
    if not (run_dir / CHECKPOINT_DIR / STATE_FILE).is_file() or not (run_dir / "config.json").is_file():
        raise ConfigError("--resume", str(run_dir), "holds no checkpoint of a training run (checkpoint/state.json "
                                                    "and config.json)")


def seeds_disjoint(seed: int, n: int) -> bool:
    """Whether the first ``n`` training and validation episode seeds of a run share no value."""
    a = {episode_seed(seed + TRAIN_SEED_OFFSET, i) for i in range(n)}
    b = {episode_seed(seed + VALIDATION_SEED_OFFSET, i) for i in range(n)}
    return not (a & b)


__all__ = ["VALIDATION_SEED_OFFSET", "AsyncLoop", "Parts", "Run", "SyncLoop", "build_parts", "check_resumable",
           "make_replay"]
