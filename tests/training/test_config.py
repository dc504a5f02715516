"""``TrainConfig``: its groups are top-level options (the command line and ``config.json`` name every option
flat, as before the groups), flat and nested construction agree, a recorded config round-trips, and every
field is validated where it lives."""

from __future__ import annotations

import json

import pytest

from shield_data.cli import parse_args
from shield_data.errors import ConfigError
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
from shield_data.training.data.features import WrenchConditioning

RECORDED_KEYS = [
    "dataset", "out", "algo", "repo_id", "resume", "feature_map", "demos", "obs_frame", "wrench", "residual", "task",
    "modality", "condition", "robot", "vae", "camera", "epsilon", "seed", "sync", "actors", "executor", "ray_address",
    "publish_every", "heartbeat_deadline_s", "corrector", "correction_budget", "offline_steps", "online_episodes",
    "online_minutes", "cpu_minutes", "updates_per_step", "target_success", "window", "validation_episodes",
    "validate_at", "validation_rounds", "revalidate_after", "selection_episodes", "log_online", "sensor_noise",
    "checkpoint_every",
    "torch_threads", "ddpg", "sac", "rlpd", "replay", "curriculum"]
"""``config.json["train"]`` as every run has recorded it (``--resume``, ``report`` and the model card read it)."""


def test_the_groups_options_are_top_level_flags(tmp_path) -> None:
    _, cfg = parse_args(["train", "--dataset", "d", "--out", "o", "--cpu-minutes", "5", "--validation-episodes", "3",
                         "--actors", "2", "--window", "7", "--offline-steps", "9", "--heartbeat-deadline-s", "4",
                         "--ddpg.hidden", "8", "8"])
    assert (cfg.budget.cpu_minutes, cfg.budget.offline_steps) == (5.0, 9)
    assert (cfg.validation.validation_episodes, cfg.validation.window) == (3, 7)
    assert (cfg.system.actors, cfg.system.heartbeat_deadline_s, cfg.ddpg.hidden) == (2, 4.0, (8, 8))
    with pytest.raises(SystemExit):
        parse_args(["train", "--dataset", "d", "--out", "o", "--budget.cpu-minutes", "5"])


def test_flat_and_nested_construction_agree(tmp_path) -> None:
    nested = TrainConfig(dataset=tmp_path, out=tmp_path / "run", seed=3, system=SystemConfig(sync=True, actors=2),
                         budget=BudgetConfig(cpu_minutes=1.5), validation=ValidationConfig(window=4))
    flat = TrainConfig.from_flat({"dataset": tmp_path, "out": tmp_path / "run", "seed": 3, "sync": True, "actors": 2,
                                  "cpu_minutes": 1.5, "window": 4})
    assert flat == nested and flat.learner is flat.ddpg
    with pytest.raises(TypeError, match="budget"):
        TrainConfig.from_flat({"dataset": tmp_path, "out": tmp_path / "r", "budget": BudgetConfig(), "cpu_minutes": 1.0})
    with pytest.raises(TypeError):
        TrainConfig.from_flat({"dataset": tmp_path, "out": tmp_path / "r", "cpu_minute": 1.0})


def test_a_recorded_config_is_flat_and_round_trips(tmp_path) -> None:
    cfg = TrainConfig(dataset=tmp_path, out=tmp_path / "run", epsilon=(0.001, 0.002, 0.0, 0.1), algo="rlpd",
                      wrench=WrenchConditioning(tare=True, history=2),
                      ddpg=DDPGConfig(hidden=(16, 8)), system=SystemConfig(sync=True), budget=BudgetConfig(cpu_minutes=2.0),
                      validation=ValidationConfig(validation_rounds=2, revalidate_after=3))
    recorded = json.loads(json.dumps(cfg.to_json()))
    assert list(recorded) == RECORDED_KEYS
    assert recorded["cpu_minutes"] == 2.0 and recorded["sync"] is True and recorded["ddpg"]["hidden"] == [16, 8]
    assert recorded["out"] == str(tmp_path / "run") and recorded["rlpd"]["num_critics"] == 10
    assert TrainConfig.from_json(recorded) == cfg
    # a run recorded by a version with fewer options (no sac/rlpd/replay, no cpu_minutes) still loads
    old = {k: v for k, v in recorded.items() if k not in ("sac", "rlpd", "replay", "cpu_minutes", "algo")}
    assert TrainConfig.from_json({**old, "gone_option": 1}).budget.cpu_minutes is None


def test_the_validation_groups_derived_numbers() -> None:
    v = ValidationConfig(target_success=0.99, validation_episodes=100, window=100, validate_at=0.9)
    assert (v.need, v.trigger, v.gap) == (99, 0.9, 20)
    assert ValidationConfig(validation_episodes=0, target_success=0.95).trigger == 0.95
    assert ValidationConfig(window=3).gap == 1 and ValidationConfig(revalidate_after=0).gap == 0


@pytest.mark.parametrize("field, value", [("online_minutes", -1.0), ("target_success", 1.5), ("window", 0),
                                          ("checkpoint_every", 0), ("torch_threads", 0), ("actors", 0),
                                          ("heartbeat_deadline_s", 0.0), ("offline_steps", -1),
                                          ("revalidate_after", -1), ("validation_rounds", 0),
                                          ("epsilon", (0.001, 0.001, float("nan"), 0.0)),
                                          ("epsilon", (0.001, 0.001))])
def test_train_config_fields_are_validated(tmp_path, field, value) -> None:
    """Each under its own name (what the command line turns into its flag), whichever group it is in."""
    with pytest.raises(ConfigError, match=f"^{field}="):
        TrainConfig.from_flat({"dataset": tmp_path, "out": tmp_path / "run", field: value})


@pytest.mark.parametrize("kw, flag", [({"dataset": "ds"}, "--dataset"), ({"repo_id": "me/x"}, "--repo-id"),
                                      ({"offline_steps": 10}, "--offline-steps")])
def test_no_demos_refuses_what_contradicts_it(tmp_path, kw, flag) -> None:
    with pytest.raises(ConfigError, match=f"^{flag}="):
        TrainConfig.from_flat({"demos": False, "offline_steps": 0, "out": tmp_path / "run", **kw})
