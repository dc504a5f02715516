"""The CPU budget is a promise: a run on the realistic cell (the iiwa under impedance, sensor noise, yaw
error: the CLI's defaults) ends within 5 % of ``cpu_minutes``, its final selection's validation included,
although its policy still fails and every validation episode runs to the time limit."""

from __future__ import annotations

import json

import pytest

from shield_data.progress import Note, from_dict
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
from shield_data.training.run_dir import PROGRESS_LOG
from shield_data.training.train import train

BUDGET_S = 20.0


@pytest.mark.parametrize(("sync", "start_fraction"), [(True, None), (False, 1.0)],
                         ids=["sync-final-selection-only", "async-validations-mid-run"])
def test_a_run_ends_within_five_percent_of_its_cpu_budget(dataset, tmp_path, sync, start_fraction) -> None:
    """The sync run never reaches the last curriculum level, so only the final selection validates; the
    asynchronous one starts there with ``validate_at`` 0, so its actor processes run and it validates on
    every full window, right up to the budget."""
    curriculum = CurriculumConfig() if start_fraction is None else CurriculumConfig(start_fraction=start_fraction)
    cfg = TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=tmp_path / "run", seed=0,
                      ddpg=DDPGConfig(hidden=(16, 16), batch_size=16), curriculum=curriculum,
                      system=SystemConfig(sync=sync),
                      budget=BudgetConfig(offline_steps=50, online_episodes=10_000, cpu_minutes=BUDGET_S / 60),
                      validation=ValidationConfig(validation_episodes=2, validate_at=0.0, window=2))
    assert cfg.robot == "iiwa" and cfg.sensor_noise  # the realistic cell, as a new user gets it
    s = train(cfg)
    assert s["stop_reason"] == "cpu_minutes reached", s["stop_reason"]
    assert s["online_episodes"] >= 2 and s["validations"]
    assert 0.5 * BUDGET_S <= s["cpu_s"] <= 1.05 * BUDGET_S, s["cpu_s"]
    notes = [e.text for e in map(from_dict, map(json.loads, (cfg.out / PROGRESS_LOG).read_text().splitlines()))
             if isinstance(e, Note)]
    said = [n for n in notes if n.startswith("cpu budget: online phase stopped at ")]  # the reserve, said
    assert len(said) == 1 and f"of {BUDGET_S:.0f} CPU-s, keeping " in said[0], notes
