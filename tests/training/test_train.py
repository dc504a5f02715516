"""The training loop's typed progress events, its run logs (closed however a run ends) and its summary."""

from __future__ import annotations

import json

import pytest

from shield_data.errors import ConfigError
from shield_data.progress import Note, StopReason, TrainFinished, TrainProgress, from_dict
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
from shield_data.training.run_dir import PROGRESS_LOG, TRAIN_LOG
from shield_data.training.train import train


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
    cfg = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", log_online=False,
                      seed=4, curriculum=CurriculumConfig(start_fraction=1.0),
                      system=SystemConfig(sync=True),
                      validation=ValidationConfig(validation_episodes=0, window=1, target_success=0.0),
                      budget=BudgetConfig(offline_steps=2, online_episodes=5))
    s = train(cfg, progress=got.append)
    assert got == _events(cfg.out)
    assert s["stop"] == StopReason.TARGET.value and s["online_episodes"] == 1 and s["seed"] == 4
    assert got[-1].stop_reason is StopReason.TARGET and got[-1].seed == 4


def test_offline_only_stop_reason(dataset, tmp_path) -> None:
    s = train(TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run",
                          system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                          budget=BudgetConfig(offline_steps=1, online_episodes=0)))
    assert s["stop"] == StopReason.OFFLINE_ONLY.value and s["online_episodes"] == 0


class _Boom(Exception):
    pass


def test_a_crash_leaves_the_logs_closed_and_flushed(dataset, tmp_path) -> None:
    def sink(event) -> None:
        if isinstance(event, TrainProgress):  # the first: right after the offline metrics line
            raise _Boom

    out = tmp_path / "run"
    with pytest.raises(_Boom) as exc:
        train(TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=out, log_online=False,
                          system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                          budget=BudgetConfig(offline_steps=3, online_episodes=3)), progress=sink)
    # Read while the traceback (and so the crashed frames) is still alive: nothing may wait in a buffer.
    assert exc.value is not None
    log = [json.loads(line) for line in (out / TRAIN_LOG).read_text().splitlines()]
    assert [r["phase"] for r in log] == ["offline"]
    events = _events(out)
    assert isinstance(events[-1], TrainProgress) and events[-1].phase == "offline"


def test_validation_decides_what_ships(dataset, tmp_path) -> None:
    """A validation pass ships the current weights and stops the run; a failed one waits window // 5 episodes
    before the next; at the end without a pass the best window's and the last weights are both validated."""
    base = dict(sync=True, dataset=dataset.root, repo_id=dataset.repo_id, offline_steps=2, window=5,
                validation_episodes=2, validation_rounds=1, validate_at=0.0,
                curriculum=CurriculumConfig(start_fraction=1.0), seed=1, robot="floating", sensor_noise=False)
    s = train(TrainConfig.from_flat(dict(out=tmp_path / "pass", online_episodes=20, target_success=0.0, **base)))
    assert s["stop"] == StopReason.TARGET.value and s["online_episodes"] == 5  # the first full window
    assert s["selected_actor"].startswith("validated at episode 4") and len(s["validations"]) == 1
    log = [json.loads(line) for line in (tmp_path / "pass" / TRAIN_LOG).read_text().splitlines()]
    assert [r["phase"] for r in log].count("validation") == 1 and log[-1]["phase"] == "validation"
    s = train(TrainConfig.from_flat(dict(out=tmp_path / "strict", online_episodes=7, target_success=1.0, **base)))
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
    s = train(TrainConfig.from_flat(dict(out=tmp_path / "pass", online_episodes=20, target_success=0.0, **base)))
    assert s["stop"] == StopReason.TARGET.value and s["online_episodes"] == 5
    assert [v["block"] for v in s["validations"]] == [0, 1] and all(v["passed"] for v in s["validations"])
    assert s["selected_actor"].count("/") == 2 and ", " in s["selected_actor"]  # both rounds' scores
    state = json.loads((tmp_path / "pass" / "checkpoint" / "state.json").read_text())
    assert [v["block"] for v in state["validations"]] == [0, 1]  # what a resumed run takes the next block from
    with pytest.raises(ConfigError, match="validation_rounds"):
        TrainConfig.from_flat(dict(out=tmp_path / "bad", validation_rounds=0, **{k: v for k, v in base.items()
                                                                   if k != "validation_rounds"}))


def test_a_base_frame_run_records_its_frame_for_eval(dataset, tmp_path) -> None:
    """``--obs-frame base``: the dataset's episodes come with their reset poses, and the run keeps the frame
    and its origin (the trained location's nominal pose) so that eval observes as training did."""
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy

    cfg = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", log_online=False,
                      obs_frame="base", robot="floating", sensor_noise=False, system=SystemConfig(sync=True),
                      validation=ValidationConfig(validation_episodes=0),
                      budget=BudgetConfig(offline_steps=2, online_episodes=1))
    train(cfg)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())
    spec = get_task("nist-usb")
    assert recorded["obs_frame"] == "base" and recorded["obs_origin"] == [*spec.wrist_pos(), spec.socket_yaw]
    policy, _ = resolve_policy(str(tmp_path / "run"), spec)
    assert (policy.featurizer.frame, policy.featurizer.origin) == ("base", recorded["obs_origin"])


def test_a_conditioned_wrench_run_on_the_realistic_cell_records_it_for_eval_and_resume(dataset, tmp_path) -> None:
    """``--wrench.tare --wrench.ema 0.5 --wrench.history 3`` on the CLI's cell (iiwa, sensor noise): the
    networks see 30 inputs, the run keeps the conditioning, eval's actor conditions alike, and a resumed run
    reads it back."""
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.data.features import WrenchConditioning

    wrench = WrenchConditioning(tare=True, ema=0.5, history=3)
    cfg = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", wrench=wrench,
                      system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                      budget=BudgetConfig(offline_steps=2, online_episodes=1))
    assert cfg.robot == "iiwa" and cfg.sensor_noise
    train(cfg)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())
    assert recorded["obs_wrench"] == {"tare": True, "ema": 0.5, "history": 3} and len(recorded["obs_indices"]) == 30
    policy, _ = resolve_policy(str(tmp_path / "run"), get_task("nist-usb"))
    assert policy.featurizer.wrench == wrench and policy.featurizer.dim == 30
    assert TrainConfig.from_json({**recorded["train"], "out": str(tmp_path / "run")}).wrench == wrench


def test_a_residual_run_records_its_base_for_eval_and_resume(dataset, tmp_path) -> None:
    """``--residual.base spiral:...``: the networks see the spiral's 8 columns too, the run records its base,
    eval's actor acts on top of the same spiral, and a resumed run reads it back."""
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.data.residual import COLUMNS, ResidualConfig

    residual = ResidualConfig("spiral:pitch=0.0007", scale=0.25)
    cfg = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", residual=residual,
                      system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                      budget=BudgetConfig(offline_steps=2, online_episodes=1))
    train(cfg)
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())
    assert recorded["obs_residual"] == {"base": "spiral:pitch=0.0007", "scale": 0.25, "task": "nist-usb"}
    assert recorded["obs_names"][-len(COLUMNS):] == COLUMNS and len(recorded["obs_indices"]) == 18 + len(COLUMNS)
    policy, _ = resolve_policy(str(tmp_path / "run"), get_task("nist-usb"))
    assert policy.featurizer.residual is not None and policy.featurizer.residual.cfg == residual
    assert TrainConfig.from_json({**recorded["train"], "out": str(tmp_path / "run")}).residual == residual
    plain = json.loads((tmp_path / "run" / "config.json").read_text())["train"]
    plain.pop("residual")  # a run from before residuals: off
    assert not TrainConfig.from_json({**plain, "out": str(tmp_path / "run")}).residual.on
