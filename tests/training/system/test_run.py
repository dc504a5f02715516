"""The run both loops share (``system.run``), its parts on their own: the rate limiter and the budgets
(``budget``), the books (``books``), what a validation decides (``validation``); and a run without
demonstrations, whose replay holds only its own steps."""

from __future__ import annotations

import json

import pytest

from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.config import TrainConfig
from shield_data.training.run_dir import TRAIN_LOG
from shield_data.training.train import train


class _Quiet:
    """A run log that keeps nothing."""

    def event(self, event) -> None:
        pass

    def metrics(self, row, *, flush: bool = False) -> None:
        pass


def _no_demos(tmp_path, **kw) -> TrainConfig:
    from shield_data.training.agents.ddpg import DDPGConfig

    base = {"demos": False, "offline_steps": 0, "out": tmp_path / "run", "sync": True, "robot": "floating",
            "sensor_noise": False, "validation_episodes": 0, "validation_rounds": 1, "corrector": "none",
            "online_episodes": 2, "seed": 3,
            "ddpg": DDPGConfig(hidden=(16, 16), batch_size=256), "curriculum": CurriculumConfig(start_fraction=1.0)}
    return TrainConfig.from_flat({**base, **kw})


def _demo_free_run(cfg: TrainConfig):
    """The ``Run`` of ``cfg`` with an empty demonstration source, not started."""
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.data.demos import DemoSource
    from shield_data.training.data.features import Featurizer
    from shield_data.training.system.parts import build_parts
    from shield_data.training.system.run import Run

    parts = build_parts(cfg, DemoSource.empty(), Featurizer(cfg.modality), get_task(cfg.task))
    return Run(cfg, parts, _Quiet(), {})


def test_no_demos_learns_online_from_an_empty_replay(tmp_path) -> None:
    """``--no-demos``: no dataset; the replay holds only the agent's own steps, and the learner's first update
    waits for a batch of them (a 256 batch is more than one episode of at most 200 steps)."""
    s = train(_no_demos(tmp_path))
    rows = [json.loads(line) for line in (tmp_path / "run" / TRAIN_LOG).read_text().splitlines()]
    online = [r for r in rows if r["phase"] == "online"]
    assert [r["phase"] for r in rows if r["phase"] == "offline"] == []
    assert online[0]["learner_steps"] == 0 and online[0]["replay"] == online[0]["steps"] < 256
    assert online[1]["learner_steps"] == (online[1]["steps"] if online[1]["replay"] >= 256 else 0)
    assert online[-1]["replay_sources"]["demo"] == 0 and s["replay_size"] == s["env_steps"] == online[-1]["replay"]
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())
    assert recorded["train"]["demos"] is False and recorded["demos"]["transitions"] == 0


def test_no_demos_lets_the_actors_run_until_the_first_update(tmp_path) -> None:
    """The rate limiter counts the rows the learner waits for: a lone actor may fill a whole batch before
    the learner's first update, instead of waiting for it (a deadlock)."""
    cfg = _no_demos(tmp_path, sync=False)
    run = _demo_free_run(cfg)
    task = run.parts.task
    assert run.limiter.learning_starts == 256 and run.learn(10) is None and run.parts.learner.steps == 0
    assert run.control()["allowed_env_steps"] == 256 + task.max_steps


@pytest.mark.parametrize("kw, started, at", [({}, None, 150), ({}, 120, 140), ({}, 100, 120),
                                             ({"revalidate_after": 7}, None, 137), ({"revalidate_after": 7}, 120, 127)])
def test_a_failed_validation_sets_when_the_next_one_may_start(tmp_path, kw, started, at) -> None:
    """After a failed validation the next may start ``revalidate_after`` (default ``window // 5``) episodes
    after it started: now where validating stopped the learner, at ``started`` where the validator process
    ran it while the run went on; a pass ships the weights and stops the run either way."""
    import torch

    cfg = _no_demos(tmp_path, validation_episodes=200, target_success=0.995, window=100, **kw)
    run = _demo_free_run(cfg)
    run.state.episodes = 130
    weights = {"w": torch.ones(2)}
    run.judge([(198, 200)], weights, 129, 0.93, started=started)
    assert run.stop is None and run.state.next_validation == at
    assert run.state.best_validated == 198 / 200 and run.selection.shipped == {}
    run.judge([(199, 200)], weights, 140, 0.95, started=started)
    assert run.stop is not None and run.stop.value == "target" and run.selection.shipped["success"] == 199 / 200


def test_only_episodes_at_the_current_levels_count_for_the_curricula_and_the_window(tmp_path) -> None:
    """An asynchronous actor's episode that started before a promotion reached it (its report's level or
    action scale is the old one) goes into the books but not into the promotion windows or the stopping
    window."""
    cfg = _no_demos(tmp_path, curriculum=CurriculumConfig(start_fraction=0.25, levels=2, window=2,
                                                          action_scale_start=0.5))
    run = _demo_free_run(cfg)
    cur = run.parts.curriculum

    def receive(i: int, level: int, scale: float) -> None:  # a faulted episode: no Episode enters the replay
        run.books.receive(None, {"path": f"e{i}", "success": True, "steps": 5, "sim_fault": True, "level": level,
                                 "options": {"epsilon": [0, 0, 0, 0], "action_scale": scale}})

    receive(0, 0, 0.5)
    receive(1, 0, 0.5)  # two successes at level 0: both curricula promote (to level 1 and scale 1.0)
    assert (cur.level, cur.action.scale, cur.final) == (1, 1.0, True)
    receive(2, 0, 0.5)  # started before the promotion reached the actor
    receive(3, 1, 0.5)
    assert run.state.episodes == 4 and run.state.env_steps == 20 and list(run.books.recent) == []
    receive(4, 1, 1.0)
    assert list(run.books.recent) == [True] and run.state.recent_steps == [5]


def test_the_cpu_budget_keeps_the_final_selections_validation_inside_it(tmp_path, monkeypatch) -> None:
    """The online phase stops when the CPU used plus what ``select`` would spend validating its candidates
    (at the run's measured seconds per validation episode) reaches ``cpu_minutes``."""
    import torch

    from shield_data.training.system.budget import Budget

    cfg = _no_demos(tmp_path, validation_episodes=200, cpu_minutes=1.0)
    run = _demo_free_run(cfg)
    monkeypatch.setattr(Budget, "cpu_s", lambda self: 50.0)
    # before any episode: a validation step's CPU seconds, measured once on a calibration episode, times a
    # timed-out episode's steps
    max_steps = run.parts.task.max_steps
    reserve = run.selection.reserve_s()
    step = run.state.validation_step_s
    assert step is not None and 0 < step < 1 and reserve == pytest.approx(200 * step * max_steps)
    run.state.validation_step_s = 0.05 / 1000  # measured once: a later call prices by the stored value
    assert run.selection.reserve_s() == pytest.approx(200 * 0.05 / 1000 * max_steps)
    # after online episodes, before any validation: their CPU seconds per step less their logs' (an unlogged
    # validation step), times a timed-out episode's steps
    run.state.env_steps, run.state.episode_seconds, run.state.log_seconds = 1000, 0.05, 0.02
    assert run.selection.reserve_s() == pytest.approx(200 * 0.03 / 1000 * max_steps)
    run.state.recent_steps = [60, 80, 100]  # the success window's episodes: a validation's likely length
    assert run.selection.reserve_s() == pytest.approx(200 * 0.03 / 1000 * 80)
    run.state.recent_steps = []
    run.state.validations = [{"successes": 40, "episodes": 50, "seconds": 0.5},
                             {"successes": 10, "episodes": 50, "seconds": 1.5}]  # 0.02 s an episode
    assert run.selection.reserve_s() == pytest.approx(200 * 0.02)  # the last weights only
    # priced by the newest validations that cover the selection's 200 episodes, not the run's whole history
    run.state.validations = [{"successes": 0, "episodes": 200, "seconds": 20.0},
                             {"successes": 150, "episodes": 150, "seconds": 1.5},
                             {"successes": 60, "episodes": 60, "seconds": 0.9}]
    assert run.selection.reserve_s() == pytest.approx(200 * 2.4 / 210)
    run.state.validations = [{"successes": 40, "episodes": 50, "seconds": 0.5},
                             {"successes": 10, "episodes": 50, "seconds": 1.5}]
    assert not run.done()  # 50 + 4 <= 60
    run.selection.best_state = run.selection.validated_state = {"w": torch.ones(2)}
    assert run.selection.reserve_s() == pytest.approx(3 * 200 * 0.02)
    assert run.done() and run.stop.value == "time" and run.stop_reason == "cpu_minutes reached"  # 50 + 12 > 60


def test_the_cpu_budget_keeps_back_the_episodes_in_flight_and_the_final_saves(tmp_path) -> None:
    """A stop still commits each live actor's current episode (at the online episodes' mean CPU seconds) and
    the end's two saves (at what the last checkpoint cost, measured by the checkpoint itself)."""
    import subprocess
    import sys

    cfg = _no_demos(tmp_path, validation_episodes=200, cpu_minutes=1.0)
    run = _demo_free_run(cfg)
    budget = run.budget
    assert budget.in_flight_s() == 0.0
    run.checkpoint()
    assert budget.save_s > 0
    run.state.episodes, run.state.episode_seconds = 10, 5.0  # 0.5 CPU-s an episode in its actor
    procs = [subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"]) for _ in range(2)]
    try:
        for p in procs:
            budget.watch(p)
        assert budget.in_flight_s() == pytest.approx(2 * 0.5 + 2 * budget.save_s)
        procs[0].kill()
        procs[0].wait()
        assert budget.in_flight_s() == pytest.approx(0.5 + 2 * budget.save_s)  # a finished process commits nothing
    finally:
        for p in procs:
            p.kill()
            p.wait()


def test_a_budget_that_cannot_hold_the_final_validation_says_so_at_the_start(tmp_path) -> None:
    """``--cpu-minutes`` smaller than the final selection's validation: one note at the online phase's start
    (``train`` emits it), naming both options; a budget that holds it says nothing."""
    for minutes, said in ((0.01, True), (60.0, False)):
        cfg = _no_demos(tmp_path / str(minutes), validation_episodes=400, cpu_minutes=minutes)
        run = _demo_free_run(cfg)
        why = run.budget.cannot_hold(run.selection.reserve_s, cfg.validation.selection)
        budget_notes = [why] if why is not None else []
        assert len(budget_notes) == int(said), budget_notes
        if said:
            assert "--cpu-minutes" in budget_notes[0] and "--selection-episodes" in budget_notes[0]
            assert "400 episodes a candidate" in budget_notes[0]


def test_the_final_selection_runs_selection_episodes_a_candidate_on_a_fresh_blocks_first_seeds(tmp_path, monkeypatch) -> None:
    """``selection_episodes``: each candidate of the final selection runs that many episodes, all on the first
    seeds of one fresh block of ``validation_episodes`` (disjoint from every other block), and the CPU budget
    keeps back only those."""
    import types

    from shield_data.training.system import validation, validator
    from shield_data.training.system.seeds import validation_seed

    seen = []

    class _Actor:
        def run(self, *, index, seed, out_path, options, meta):
            seen.append(seed)
            return types.SimpleNamespace(result=types.SimpleNamespace(success=seed % 3 != 0))

    def fake_round(actor, **kw):  # the real round on an actor that records its seeds
        return validator.run_round(_Actor(), **kw)

    monkeypatch.setattr(validation, "run_round", fake_round)
    full = _no_demos(tmp_path / "full", validation_episodes=200)
    cfg = _no_demos(tmp_path / "sel", validation_episodes=200, selection_episodes=7)
    runs = [_demo_free_run(c) for c in (full, cfg)]
    for run in runs:
        run.state.episodes, run.state.env_steps, run.state.episode_seconds = 5, 500, 1.0
        run.state.validations = [{"block": 0, "successes": 1, "episodes": 50, "seconds": 1.0}]
        run.selection.best_state = run.selection.validated_state = run.parts.learner.weights()
    assert runs[1].selection.reserve_s() == pytest.approx(runs[0].selection.reserve_s() * 7 / 200)
    sel = runs[1].selection
    sel.select(runs[1].parts.learner.weights(), 0.5)
    rows = runs[1].state.validations[1:]
    assert [(r["block"], r["episodes"]) for r in rows] == [(1, 7)] * 3
    assert seen == [validation_seed(cfg.seed, 1, 200, j) for j in range(7) for _ in range(3)]  # turn by turn
    assert sel.shipped["selected"].endswith(f"validation {rows[0]['successes']}/7)")

    # a budget that runs out ends the selection after a whole round: every candidate on the same episodes
    seen.clear()
    asked: list[float] = []

    def fits(cost_s: float) -> bool:
        asked.append(cost_s)
        return len(asked) < 3

    cut = _demo_free_run(_no_demos(tmp_path / "cut", validation_episodes=200, selection_episodes=7))
    cut.state.episodes, cut.state.validations = 5, [{"block": 0, "successes": 1, "episodes": 50, "seconds": 1.0}]
    cut.selection.best_state = cut.selection.validated_state = cut.parts.learner.weights()
    cut.selection.select(cut.parts.learner.weights(), 0.5, fits=fits)
    assert len(asked) == 3 and all(a >= 0 for a in asked)  # asked after rounds 1, 2 and 3; the third said no
    assert seen == [validation_seed(cfg.seed, 1, 200, j) for j in range(3) for _ in range(3)]
    assert [r["episodes"] for r in cut.state.validations[1:]] == [3] * 3
    assert cut.selection.shipped["selected"].endswith("/3)")


def test_the_budget_fits_what_its_cpu_minutes_leave(tmp_path) -> None:
    """``Budget.fits``: more CPU seconds fit while the run's CPU time, what a stop commits and them stay within
    ``--cpu-minutes``; without a budget, anything fits."""
    run = _demo_free_run(_no_demos(tmp_path / "b", cpu_minutes=1.0))
    used = run.budget.cpu_s() + run.budget.in_flight_s()
    assert run.budget.fits(max(0.0, 60.0 - used - 1.0)) and not run.budget.fits(60.0 - used + 1.0)
    free = _demo_free_run(_no_demos(tmp_path / "free", cpu_minutes=None))
    assert free.budget.fits(1e12)


def test_selection_episodes_is_bounded_by_the_validation_episodes() -> None:
    from shield_data.errors import ConfigError
    from shield_data.training.config import ValidationConfig

    assert ValidationConfig(validation_episodes=400).selection == 400
    assert ValidationConfig(validation_episodes=400, selection_episodes=100).selection == 100
    for bad in (0, 401):
        with pytest.raises(ConfigError, match="selection_episodes"):
            ValidationConfig(validation_episodes=400, selection_episodes=bad)
