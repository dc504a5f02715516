"""The training loop's typed progress events, its run logs (closed however a run ends) and its summary."""

from __future__ import annotations

import json

import pytest

from shield_data.errors import ConfigError
from shield_data.progress import Note, StopReason, TrainFinished, TrainProgress, from_dict
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.train import PROGRESS_LOG, TRAIN_LOG, TrainConfig, train


def _events(run) -> list:
    return [from_dict(json.loads(line)) for line in (run / PROGRESS_LOG).read_text().splitlines()]


def test_progress_log_of_a_run(train_run) -> None:
    events, s = _events(train_run.dir), train_run.summary
    assert isinstance(events[0], Note) and events[0].text.startswith("offline: ")
    ticks = [e for e in events if isinstance(e, TrainProgress)]
    assert [(t.phase, t.episode) for t in ticks] == [("offline", 0), ("online", 1), ("online", 2)]
    assert all(t.seed == 0 for t in ticks) and ticks[-1].learner_steps == s["learner_steps"]
    assert ticks[0].budget_left_s is None and all(0 <= t.budget_left_s <= 8 * 60 for t in ticks[1:])
    assert ticks[-1].replay == s["replay_size"] and ticks[1].elapsed_s <= ticks[2].elapsed_s
    # below the last level the final window stays empty, while the current level's window counts each episode
    assert all(t.curriculum_level == 0 for t in ticks[1:])
    assert [(t.level_episodes, t.final_episodes, t.recent_success) for t in ticks[1:]] == [(1, 0, 0.0), (2, 0, 0.0)]
    assert events[-1] == TrainFinished(seed=0, stop_reason=StopReason.EPISODES, online_episodes=2,
                                       selected_success=s["selected_success"])
    assert s["stop"] == StopReason.EPISODES.value and s["stop_reason"] == "online_episodes reached"
    assert s["seed"] == 0


def test_sink_gets_the_logged_events_and_the_target_stop(dataset, tmp_path) -> None:
    got: list = []
    cfg = TrainConfig(sync=True, validation_episodes=0, dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", offline_steps=2,
                      online_episodes=5, window=1, target_success=0.0, log_online=False, seed=4,
                      curriculum=CurriculumConfig(start_fraction=1.0))
    s = train(cfg, progress=got.append)
    assert got == _events(cfg.out)
    assert s["stop"] == StopReason.TARGET.value and s["online_episodes"] == 1 and s["seed"] == 4
    assert got[-1].stop_reason is StopReason.TARGET and got[-1].seed == 4


def test_offline_only_stop_reason(dataset, tmp_path) -> None:
    s = train(TrainConfig(sync=True, validation_episodes=0, dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", offline_steps=1,
                          online_episodes=0))
    assert s["stop"] == StopReason.OFFLINE_ONLY.value and s["online_episodes"] == 0


class _Boom(Exception):
    pass


def test_a_crash_leaves_the_logs_closed_and_flushed(dataset, tmp_path) -> None:
    def sink(event) -> None:
        if isinstance(event, TrainProgress):  # the first: right after the offline metrics line
            raise _Boom

    out = tmp_path / "run"
    with pytest.raises(_Boom) as exc:
        train(TrainConfig(sync=True, validation_episodes=0, dataset=dataset.root, repo_id=dataset.repo_id, out=out, offline_steps=3,
                          online_episodes=3, log_online=False), progress=sink)
    # Read while the traceback (and so the crashed frames) is still alive: nothing may wait in a buffer.
    assert exc.value is not None
    log = [json.loads(line) for line in (out / TRAIN_LOG).read_text().splitlines()]
    assert [r["phase"] for r in log] == ["offline"]
    events = _events(out)
    assert isinstance(events[-1], TrainProgress) and events[-1].phase == "offline"


@pytest.mark.parametrize("field, value", [("online_minutes", -1.0), ("target_success", 1.5), ("window", 0),
                                          ("checkpoint_every", 0), ("torch_threads", 0),
                                          ("epsilon", (0.001, 0.001, float("nan"), 0.0)),
                                          ("epsilon", (0.001, 0.001))])
def test_train_config_fields_are_validated(tmp_path, field, value) -> None:
    from shield_data.errors import ConfigError

    with pytest.raises(ConfigError, match=f"^{field}="):
        TrainConfig(dataset=tmp_path, out=tmp_path / "run", **{field: value})


def test_validation_decides_what_ships(dataset, tmp_path) -> None:
    """A validation pass ships the current weights and stops the run; a failed one waits window // 5 episodes
    before the next; at the end without a pass the best window's and the last weights are both validated."""
    base = dict(sync=True, dataset=dataset.root, repo_id=dataset.repo_id, offline_steps=2, window=5,
                validation_episodes=2, validate_at=0.0, curriculum=CurriculumConfig(start_fraction=1.0), seed=1,
                robot="floating", sensor_noise=False)
    s = train(TrainConfig(out=tmp_path / "pass", online_episodes=20, target_success=0.0, **base))
    assert s["stop"] == StopReason.TARGET.value and s["online_episodes"] == 5  # the first full window
    assert s["selected_actor"].startswith("validated at episode 4") and len(s["validations"]) == 1
    log = [json.loads(line) for line in (tmp_path / "pass" / TRAIN_LOG).read_text().splitlines()]
    assert [r["phase"] for r in log].count("validation") == 1 and log[-1]["phase"] == "validation"
    s = train(TrainConfig(out=tmp_path / "strict", online_episodes=7, target_success=1.0, **base))
    vals = s["validations"]
    for v in vals:
        assert v["passed"] == (v["successes"] == 2)
    if s["stop"] == StopReason.TARGET.value:
        assert vals[-1]["passed"] and s["selected_actor"].startswith("validated")
    else:  # one validation at each of episodes 5, 6, 7, each ended by its first failure (2 of 2 needed);
        # then the last, the best window's and the best-scoring validated weights, each over all episodes
        assert s["online_episodes"] == 7 and len(vals) == 3 + 3 and not any(v["passed"] for v in vals[:3])
        assert [v["episodes"] for v in vals] == [v["successes"] + 1 for v in vals[:3]] + [2, 2, 2]
        # each try on a fresh block of validation seeds; the final candidates all on one more
        assert [v["block"] for v in vals] == [0, 1, 2, 3, 3, 3]
        assert s["selected_actor"].startswith(("last (validation", "best window", "best validated"))
        scores = [v["successes"] / v["episodes"] for v in vals[:3]]
        state = json.loads((tmp_path / "strict" / "checkpoint" / "state.json").read_text())
        assert state["best_validated"] == max(scores) and state["best_validated_at"] == 4 + scores.index(max(scores))
        assert (tmp_path / "strict" / "checkpoint" / "best_validated_actor.safetensors").is_file()
        full = [v["successes"] for v in vals[3:]]  # the shipped one scored highest, the first of a tie
        names = ["last (validation", "best window", "best validated"]
        assert s["selected_actor"].startswith(names[full.index(max(full))])


def test_validation_rounds_confirm_a_pass_on_fresh_blocks(dataset, tmp_path) -> None:
    """``validation_rounds=2``: the weights ship only after passing two fresh seed blocks in a row."""
    base = dict(sync=True, dataset=dataset.root, repo_id=dataset.repo_id, offline_steps=2, window=5,
                validation_episodes=2, validate_at=0.0, curriculum=CurriculumConfig(start_fraction=1.0), seed=1,
                robot="floating", sensor_noise=False, validation_rounds=2)
    s = train(TrainConfig(out=tmp_path / "pass", online_episodes=20, target_success=0.0, **base))
    assert s["stop"] == StopReason.TARGET.value and s["online_episodes"] == 5
    assert [v["block"] for v in s["validations"]] == [0, 1] and all(v["passed"] for v in s["validations"])
    assert s["selected_actor"].count("/") == 2 and ", " in s["selected_actor"]  # both rounds' scores
    state = json.loads((tmp_path / "pass" / "checkpoint" / "state.json").read_text())
    assert [v["block"] for v in state["validations"]] == [0, 1]  # what a resumed run takes the next block from
    with pytest.raises(ConfigError, match="validation_rounds"):
        TrainConfig(out=tmp_path / "bad", validation_rounds=0, **{k: v for k, v in base.items()
                                                                   if k != "validation_rounds"})


def _no_demos(tmp_path, **kw) -> TrainConfig:
    from shield_data.training.agents.ddpg import DDPGConfig

    base = {"demos": False, "offline_steps": 0, "out": tmp_path / "run", "sync": True, "robot": "floating",
            "sensor_noise": False, "validation_episodes": 0, "online_episodes": 2, "seed": 3,
            "ddpg": DDPGConfig(hidden=(16, 16), batch_size=256), "curriculum": CurriculumConfig(start_fraction=1.0)}
    return TrainConfig(**{**base, **kw})


def _demo_free_run(cfg: TrainConfig):
    """The ``Run`` of ``cfg`` with an empty demonstration source, not started."""
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.data.demos import DemoSource
    from shield_data.training.data.features import Featurizer
    from shield_data.training.system.run import Run, build_parts

    return Run(cfg, build_parts(cfg, DemoSource.empty(), Featurizer(cfg.modality), get_task(cfg.task)), None, {})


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
    assert run.learning_starts == 256 and run.learn(10) is None and run.parts.learner.steps == 0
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
    assert run.state.best_validated == 198 / 200 and run.shipped == {}
    run.judge([(199, 200)], weights, 140, 0.95, started=started)
    assert run.stop is not None and run.stop.value == "target" and run.shipped["success"] == 199 / 200


def test_only_episodes_at_the_current_levels_count_for_the_curricula_and_the_window(tmp_path) -> None:
    """An asynchronous actor's episode that started before a promotion reached it (its report's level or
    action scale is the old one) goes into the books but not into the promotion windows or the stopping
    window."""
    cfg = _no_demos(tmp_path, curriculum=CurriculumConfig(start_fraction=0.25, levels=2, window=2,
                                                          action_scale_start=0.5))
    run = _demo_free_run(cfg)
    cur = run.parts.curriculum
    run.runlog = type("Log", (), {"event": lambda self, e: None})()

    def receive(i: int, level: int, scale: float) -> None:  # a faulted episode: no Episode enters the replay
        run.receive(None, {"path": f"e{i}", "success": True, "steps": 5, "sim_fault": True, "level": level,
                           "options": {"epsilon": [0, 0, 0, 0], "action_scale": scale}})

    receive(0, 0, 0.5)
    receive(1, 0, 0.5)  # two successes at level 0: both curricula promote (to level 1 and scale 1.0)
    assert (cur.level, cur.action.scale, cur.final) == (1, 1.0, True)
    receive(2, 0, 0.5)  # started before the promotion reached the actor
    receive(3, 1, 0.5)
    assert run.state.episodes == 4 and run.state.env_steps == 20 and list(run.recent) == []
    receive(4, 1, 1.0)
    assert list(run.recent) == [True]


def test_the_cpu_budget_keeps_the_final_selections_validation_inside_it(tmp_path, monkeypatch) -> None:
    """The online phase stops when the CPU used plus what ``select`` would spend validating its candidates
    (at the run's measured seconds per validation episode) reaches ``cpu_minutes``."""
    import torch

    from shield_data.training.system.run import Run

    cfg = _no_demos(tmp_path, validation_episodes=200, cpu_minutes=1.0)
    run = _demo_free_run(cfg)
    monkeypatch.setattr(Run, "cpu_s", lambda self: 50.0)
    assert run.selection_reserve_s() == 0.0 and not run.done()  # nothing measured yet: nothing kept back
    # before any validation: the online episodes' seconds per env step, times a timed-out episode's steps
    run.state.env_steps, run.state.episode_seconds = 1000, 0.05
    max_steps = run.parts.task.max_steps
    assert run.selection_reserve_s() == pytest.approx(200 * 0.05 / 1000 * max_steps)
    run.state.validations = [{"successes": 40, "episodes": 50, "seconds": 0.5},
                             {"successes": 10, "episodes": 50, "seconds": 1.5}]  # 0.02 s an episode
    assert run.selection_reserve_s() == pytest.approx(200 * 0.02)  # the last weights only
    assert not run.done()  # 50 + 4 <= 60
    run.best_state = run.validated_state = {"w": torch.ones(2)}
    assert run.selection_reserve_s() == pytest.approx(3 * 200 * 0.02)
    assert run.done() and run.stop.value == "time" and run.stop_reason == "cpu_minutes reached"  # 50 + 12 > 60


def test_revalidate_after_must_not_be_negative(tmp_path) -> None:
    from shield_data.errors import ConfigError

    with pytest.raises(ConfigError, match="^revalidate_after=-1: must be >= 0"):
        _no_demos(tmp_path, revalidate_after=-1)


@pytest.mark.parametrize("kw, flag", [({"dataset": "ds"}, "--dataset"), ({"repo_id": "me/x"}, "--repo-id"),
                                      ({"offline_steps": 10}, "--offline-steps")])
def test_no_demos_refuses_what_contradicts_it(tmp_path, kw, flag) -> None:
    from shield_data.errors import ConfigError

    with pytest.raises(ConfigError, match=f"^{flag}="):
        _no_demos(tmp_path, **kw)


def test_a_base_frame_run_records_its_frame_for_eval(dataset, tmp_path) -> None:
    """``--obs-frame base``: the dataset's episodes come with their reset poses, and the run keeps the frame
    and its origin (the trained location's nominal pose) so that eval observes as training did."""
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy

    cfg = TrainConfig(sync=True, validation_episodes=0, dataset=dataset.root, repo_id=dataset.repo_id,
                      out=tmp_path / "run", offline_steps=2, online_episodes=1, log_online=False,
                      obs_frame="base", robot="floating", sensor_noise=False)
    train(cfg)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())
    spec = get_task("nist-usb")
    assert recorded["obs_frame"] == "base" and recorded["obs_origin"] == [*spec.wrist_pos(), spec.socket_yaw]
    policy, _ = resolve_policy(str(tmp_path / "run"), spec)
    assert (policy.featurizer.frame, policy.featurizer.origin) == ("base", recorded["obs_origin"])
