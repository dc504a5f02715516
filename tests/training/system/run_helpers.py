"""Helpers of the training-system tests (test_system.py, test_train_ray.py): tiny run configs and the books
of a run checked against its logs."""

from __future__ import annotations

import json
import pathlib

from shield_data.errors import LogError
from shield_data.logs import read_episode
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.config import TrainConfig
from shield_data.training.system.transport import read_reports


def small(dataset, out: pathlib.Path, **kw) -> dict:
    """A tiny run's TrainConfig arguments: tiny networks, the floating plug, no sensor noise, no corrector, one
    validation round."""
    base = {"dataset": str(dataset.root), "repo_id": dataset.repo_id, "out": str(out), "robot": "floating",
            "sensor_noise": False, "offline_steps": 10, "online_episodes": 3, "window": 2,
            "validation_episodes": 1, "validation_rounds": 1, "corrector": "none", "checkpoint_every": 1, "seed": 0,
            "ddpg": {"hidden": (16, 16), "batch_size": 16}, "curriculum": {"start_fraction": 1.0}}
    base.update(kw)
    return base


def config(kw: dict) -> TrainConfig:
    kw = dict(kw)
    kw["ddpg"] = DDPGConfig(**kw["ddpg"])
    kw["curriculum"] = CurriculumConfig(**kw["curriculum"])
    return TrainConfig.from_flat(kw)


def reports(run_dir: pathlib.Path) -> list[dict]:
    """Every actor's report rows, actor by actor."""
    return [row for p in sorted((run_dir / "actors").glob("actor_*.jsonl")) for row in read_reports(p)]


def readable_logs(run_dir: pathlib.Path):
    for p in sorted((run_dir / "online_logs").glob("episode_*.mcap")):
        try:
            ep = read_episode(p, allow_incomplete=True)
        except LogError:  # killed before a whole step was written: nothing to recover
            continue
        yield p, ep


def assert_books_match_the_logs(run_dir: pathlib.Path, summary: dict) -> None:
    """Every online log was received exactly once (none twice, none lost); one a kill left without a whole
    step still spends its episode index, so the run's count reaches ``online_episodes``."""
    final = json.loads((run_dir / "checkpoint" / "state.json").read_text())
    assert len(final["ingested"]) == len(set(final["ingested"])) == summary["online_episodes"]
    assert set(final["ingested"]) == {p.name for p in (run_dir / "online_logs").glob("episode_*.mcap")}
    assert {p.name for p, ep in readable_logs(run_dir) if ep.num_steps} <= set(final["ingested"])
