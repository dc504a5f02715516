"""Validation of candidate weights on held-out seeds, and choosing what ships.

A validation round (``validator.run_round``) is one function whichever process runs it: the synchronous loop
and the learner's final selection call it in place (``Selection.validate``), the validator process
(``validator.py``) for the asynchronous loop. ``Selection`` keeps the candidates (the best rolling window's
weights, the best-scoring validated ones), decides after each validation whether the weights ship (and the
run stops) or when the next validation may start, and at the end without a validated stop validates the
candidates on one fresh block and ships the best.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

from shield_data.progress import Note
from shield_data.training.acting.actor import EpisodeActor
from shield_data.training.agents.learner import Weights
from shield_data.training.config import TrainConfig
from shield_data.training.system.actor_spec import build_actor
from shield_data.training.system.parts import Parts
from shield_data.training.system.runlog import RunLog
from shield_data.training.system.seeds import calibration_seed
from shield_data.training.system.state import RunState
from shield_data.training.system.validator import run_round


@dataclasses.dataclass
class Candidate:
    """Weights due for validation: the actor after episode ``index``, at rolling success ``rate``, taken when
    the run had received ``episodes`` episodes."""

    weights: Weights
    index: int
    rate: float
    episodes: int


class Selection:
    """Validation and choosing what ships, for one run (its records in the shared ``RunState``)."""

    def __init__(self, cfg: TrainConfig, parts: Parts, state: RunState, runlog: RunLog,
                 clock: Callable[[], float]) -> None:
        self.cfg, self.seed = cfg.validation, cfg.seed
        self.parts, self.state, self.runlog, self.clock = parts, state, runlog, clock
        self.best_state: Weights | None = None
        """the weights that ended the best full rolling window"""
        self.validated_state: Weights | None = None
        """the best-scoring validated weights"""
        self.shipped: dict[str, Any] = {}
        self.pending = False
        """a candidate is with the asynchronous loop's validator process"""
        self._validator: EpisodeActor | None = None  # the in-place validation's actor, built at its first use
        self._block_floor = 0  # the first seed block not reserved by a pending validation

    def offer_window(self, rate: float, index: int, weights: Callable[[], Weights]) -> None:
        """A full window's rolling success after episode ``index``: its weights are kept when it is the best."""
        if rate > self.state.best_rate:
            self.state.best_rate, self.state.best_at = rate, index
            self.best_state = weights()

    def due(self, rate: float) -> bool:
        """Whether the current weights (at a full window's rolling success ``rate``) are due for validation."""
        return rate >= self.cfg.trigger and self.state.episodes >= self.state.next_validation and not self.pending

    def validate(self, weights: Weights, *, early_stop: bool, block: int | None = None,
                 on_episode: Callable[[], None] | None = None, episodes: int | None = None) -> tuple[int, int]:
        """Run ``weights`` without a corrector at the final curriculum level on validation seed block ``block``
        (None: the next unused one); early stop once more failures than the target allows. Returns
        (successes, episodes run). ``on_episode``: called after each episode (a heartbeat); ``episodes``: run
        only the block's first ones (the final selection's ``selection_episodes``)."""
        n = self.cfg.validation_episodes
        if n == 0:
            return 1, 1
        if block is None:
            block = self.next_block()
        v = self._actor_with(weights)
        t = time.process_time()
        k, ran = run_round(v, seed=self.seed, block=block, episodes=n if episodes is None else episodes,
                           need=self.cfg.need, early_stop=early_stop, options=self.final_options(),
                           on_episode=on_episode, block_size=n)
        self.record(block, k, ran, self.parts.learner.steps, time.process_time() - t)
        return k, ran

    def _actor_with(self, weights: Weights) -> EpisodeActor:
        """The in-place validation's actor (built at its first use) holding a copy of ``weights``."""
        if self._validator is None:
            self._validator = build_actor(self.parts.actor_spec.for_validation())
        self._validator.load_weights({k: t.detach().clone() for k, t in weights.items()})
        return self._validator

    def validate_rounds(self, weights: Weights, on_episode: Callable[[], None] | None = None) -> list[tuple[int, int]]:
        """Validate ``weights`` in place on up to ``validation_rounds`` fresh blocks, stopping at a failed
        round; returns each round's (successes, episodes run)."""
        rounds: list[tuple[int, int]] = []
        while len(rounds) < self.cfg.validation_rounds and (not rounds or rounds[-1][0] >= self.cfg.need):
            rounds.append(self.validate(weights, early_stop=True, on_episode=on_episode))
        return rounds

    def judge(self, rounds: list[tuple[int, int]], weights: Weights, index: int, rate: float, *,
              started: int | None = None) -> str | None:
        """What validation ``rounds`` of ``weights`` (the actor after episode ``index``, at rolling success
        ``rate``) decide: the best-scoring validated weights so far, and a pass ships them (returns why the run
        stops); otherwise the next validation may start ``revalidate_after`` episodes after this one started
        (``started``: the episode count then, where the validator process ran it beside the learner; None:
        now, where it stopped the learner)."""
        st, cfg = self.state, self.cfg
        k, n = sum(r[0] for r in rounds), sum(r[1] for r in rounds)
        if k / n > st.best_validated:  # early-stopped: a better actor runs longer before its failures end it
            st.best_validated, st.best_validated_at = k / n, index
            self.validated_state = {name: w.detach().clone() for name, w in weights.items()}
        scores = ", ".join(f"{a}/{b}" for a, b in rounds)
        if len(rounds) == cfg.validation_rounds and rounds[-1][0] >= cfg.need:
            self.ship(weights, f"validated at episode {index}: {scores}", k / n)
            return (f"recent success {rate:.2f} >= {cfg.trigger} and validation {scores} >= {cfg.target_success} "
                    "on held-out seeds")
        st.next_validation = (st.episodes if started is None else started) + cfg.gap
        return None

    def final_options(self) -> dict[str, Any]:
        """The reset options a validation runs at: the final curriculum level, full action scale."""
        task = self.parts.curriculum.task
        final: dict[str, Any] = {"epsilon": tuple(task.target), "action_scale": 1.0}
        if task.socket is not None:
            final["socket_range"], final["socket_speed"] = task.socket
        return final

    def record(self, block: int, k: int, ran: int, learner_steps: int, seconds: float, **extra: Any) -> None:
        """A validation round into the run state, the train log and the progress events."""
        row = {"phase": "validation", "block": block, "successes": k, "episodes": ran,
               "learner_steps": learner_steps, "passed": k >= self.cfg.need, "wall_s": self.clock(),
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

    def ship(self, weights: Weights, selected: str, success: float) -> None:
        self.shipped = {"weights": {k: v.detach().clone() for k, v in weights.items()}, "selected": selected,
                        "success": success}

    def select(self, last: Weights, rate: float, on_episode: Callable[[], None] | None = None,
               fits: Callable[[float], bool] | None = None) -> None:
        """Without a validated stop: validate the ``last`` weights, the best window's and the best-scoring
        validated ones on the same ``selection`` episodes of one fresh block, and ship the one with the most
        successes (the first of a tie in that order); without validation episodes (or episodes) the last, at
        the window's ``rate``. The candidates take turns episode by episode, so ``fits`` (whether this many more
        CPU seconds fit the run's budget; None: always) can end the selection after any round, every candidate
        then having run the same episodes: a budget the reserve underestimated is kept, and the comparison
        stays fair."""
        if self.shipped:
            return
        st = self.state
        if st.episodes == 0 or self.cfg.validation_episodes == 0:
            self.ship(last, "last", rate)
            return
        candidates = [(last, "last (")]
        if self.best_state is not None:
            candidates.append((self.best_state, f"best window (ending at episode {st.best_at}, success "
                                                f"{st.best_rate:.2f}; "))
        if self.validated_state is not None:
            candidates.append((self.validated_state, f"best validated (at episode {st.best_validated_at}; "))
        block, n, options = self.next_block(), self.cfg.selection, self.final_options()
        wins, seconds = [0] * len(candidates), [0.0] * len(candidates)
        ran = 0
        while ran < n and (ran == 0 or fits is None or fits(sum(seconds) / ran)):
            for i, (weights, _) in enumerate(candidates):
                t = time.process_time()
                k, _ = run_round(self._actor_with(weights), seed=self.seed, block=block, episodes=1, first=ran,
                                 need=1, early_stop=False, options=options, on_episode=on_episode,
                                 block_size=self.cfg.validation_episodes)
                wins[i] += k
                seconds[i] += time.process_time() - t
            ran += 1
        if ran < n:
            self.runlog.event(Note(f"cpu budget: the final selection stopped after {ran} of {n} episodes a "
                                   "candidate"))
        for k, s in zip(wins, seconds):
            self.record(block, k, ran, self.parts.learner.steps, s)
        i = max(range(len(candidates)), key=lambda j: (wins[j], -j))
        self.ship(candidates[i][0], f"{candidates[i][1]}validation {wins[i]}/{ran})", wins[i] / ran)

    def step_s(self) -> float:
        """CPU seconds per env step of a validation episode, measured once per run on one episode of its own
        seed (``calibration_seed``) with the current weights: the price before any online episode (an early
        policy's episode may stay out of contact, which steps faster than a validation of a later one)."""
        st = self.state
        if st.validation_step_s is None:
            out = self._actor_with(self.parts.learner.weights()).run(index=0, seed=calibration_seed(self.seed), out_path=None, options=self.final_options(),
                        meta={"phase": "calibration"})
            st.validation_step_s = out.seconds / max(1, out.result.steps)
            self.runlog.event(Note(f"cpu budget: a validation step costs {st.validation_step_s * 1e3:.2f} ms CPU "
                                   f"(one calibration episode of {out.result.steps} steps)"))
        return st.validation_step_s

    def reserve_s(self) -> float:
        """CPU seconds the final selection would take if the run stopped now, which the CPU budget keeps for
        it: ``select``'s candidates, each validated on ``selection`` episodes, at the seconds per episode of
        the run's newest validations that add up to ``selection`` episodes (all of them if fewer: a policy
        that has learned ends its episodes sooner than the early validations, which ran to the time limit, so
        the run's whole history would overprice it; a reserve priced low is safe, as ``select`` ends at the
        budget); before the first one, at the online episodes' CPU seconds per env
        step less their MCAP logs' (a validation runs the same steps unlogged; the corrector's share stays in)
        times the mean length of the success window's episodes (the same noiseless actor at the final levels,
        which is what a validation runs), or the task's ``max_steps`` before the window has any (a validation
        of a policy that still fails runs to the time limit);
        before any online episode, at one calibration episode's seconds per step (``step_s``)."""
        if self.shipped or self.cfg.validation_episodes == 0:
            return 0.0
        st = self.state
        timed = [v for v in st.validations if v.get("episodes") and v.get("seconds") is not None]
        recent: list[dict] = []
        for v in reversed(timed):  # the newest validations that cover one candidate's selection episodes
            recent.append(v)
            if sum(r["episodes"] for r in recent) >= self.cfg.selection:
                break
        if recent:
            per_episode = sum(v["seconds"] for v in recent) / sum(v["episodes"] for v in recent)
        elif st.env_steps > 0 and st.episode_seconds > 0:  # an online step less its log, as a validation runs it
            steps = (sum(st.recent_steps) / len(st.recent_steps) if st.recent_steps
                     else self.parts.task.max_steps)
            per_episode = (st.episode_seconds - st.log_seconds) / st.env_steps * steps
        else:
            per_episode = self.step_s() * self.parts.task.max_steps
        candidates = 1 + (self.best_state is not None) + (self.validated_state is not None)
        return candidates * self.cfg.selection * per_episode
