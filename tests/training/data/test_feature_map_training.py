"""Training from another tool's LeRobot dataset through a feature map: offline only, and a run that eval and
report accept; an unmappable dataset is refused in one line before any training."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from shield_data.cli import main

SPEED = 0.05
FEATURES = {"observation.state": {"dtype": "float32", "shape": (7,), "names": None},
            "observation.force": {"dtype": "float32", "shape": (6,), "names": None},
            "observation.velocity": {"dtype": "float32", "shape": (6,), "names": None},
            "action": {"dtype": "float32", "shape": (3,), "names": None},
            "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
            "next.done": {"dtype": "bool", "shape": (1,), "names": None}}
MAP = """
task = "{task}"
[keys]
action = "action"
reward = "{reward}"
done = "next.done"
[state]
position = "observation.state[1:4]"
rotation = "observation.state[4:7]"
wrench = "observation.force"
velocity = "observation.velocity"
[action_map]
vx = {{ column = 0, scale = 0.05 }}
vy = {{ column = 1, scale = 0.05 }}
vz = {{ column = 2, scale = 0.05 }}
"""


@pytest.fixture(scope="module")
def theirs(tmp_path_factory) -> pathlib.Path:
    """Three episodes written by LeRobot itself, with another tool's names and shapes."""
    root = tmp_path_factory.mktemp("theirs") / "hil"
    rng = np.random.default_rng(0)
    ds = LeRobotDataset.create("theirs/hil", fps=20, features=FEATURES, root=root, use_videos=False)
    try:
        for steps in (8, 6, 7):
            last = np.arange(steps) == steps - 1
            for k in range(steps):
                ds.add_frame({"observation.state": rng.normal(0, 0.001, 7).astype(np.float32),
                              "observation.force": rng.normal(0, 1, 6).astype(np.float32),
                              "observation.velocity": rng.normal(0, 0.01, 6).astype(np.float32),
                              "action": rng.uniform(-SPEED, SPEED, 3).astype(np.float32),
                              "next.reward": np.array([float(last[k])], np.float32),
                              "next.done": np.array([bool(last[k])]), "task": "insert"})
            ds.save_episode()
    finally:
        ds.finalize()
    return root


def test_offline_only_run_from_a_foreign_dataset_is_evaluable_and_reportable(theirs, tmp_path, capsys) -> None:
    fmap = tmp_path / "map.toml"
    fmap.write_text(MAP.format(task="none", reward="next.reward"))
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(theirs), "--repo-id", "theirs/hil", "--feature-map", str(fmap),
                 "--online-episodes", "0", "--offline-steps", "30", "--ddpg.hidden", "16", "16",
                 "--ddpg.batch-size", "8", "--modality", "pose-ft", "--out", str(run)]) == 0
    cfg = json.loads((run / "config.json").read_text())
    s = cfg["summary"]
    assert s["stop"] == "offline_only" and s["learner_steps"] == 30 and s["online_episodes"] == 0
    assert s["replay_source_counts"]["demo"] == 8 + 6 + 7  # every episode ends done: every step is kept
    assert cfg["task"] is None and cfg["demos"]["episodes"] == 3
    assert main(["report", str(run)]) == 0
    assert (run / "report" / "report_wall.png").stat().st_size > 0
    out = tmp_path / "eval.json"
    assert main(["eval", "--policy", str(run), "--task", "nist-usb", "--robot", "floating", "--episodes", "2",
                 "--no-sensor-noise", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["episodes"] == 2


def test_a_map_naming_a_task_trains_online_there(theirs, tmp_path) -> None:
    fmap = tmp_path / "map.toml"
    fmap.write_text(MAP.format(task="nist-usb", reward="next.reward"))
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(theirs), "--repo-id", "theirs/hil", "--feature-map", str(fmap),
                 "--online-episodes", "1", "--offline-steps", "5", "--ddpg.hidden", "16", "16", "--sync",
                 "--ddpg.batch-size", "8", "--robot", "floating", "--validation-episodes", "0",
                 "--modality", "pose-ft", "--out", str(run)]) == 0
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["task"] == "nist-usb" and cfg["summary"]["online_episodes"] == 1
    assert len(list((run / "online_logs").glob("*.mcap"))) == 1


def test_unmappable_dataset_is_one_line_and_nothing_is_written(theirs, tmp_path, capsys) -> None:
    fmap = tmp_path / "map.toml"
    fmap.write_text(MAP.format(task="none", reward="next.rew"))
    run = tmp_path / "run"
    assert main(["train", "--dataset", str(theirs), "--repo-id", "theirs/hil", "--feature-map", str(fmap),
                 "--online-episodes", "0", "--out", str(run)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "next.rew" in err[0] and "missing reward" in err[0] and "observation.force" in err[0]
    assert not run.exists()


def test_offline_only_map_refuses_an_online_phase(theirs, tmp_path, capsys) -> None:
    fmap = tmp_path / "map.toml"
    fmap.write_text(MAP.format(task="none", reward="next.reward"))
    assert main(["train", "--dataset", str(theirs), "--repo-id", "theirs/hil", "--feature-map", str(fmap),
                 "--out", str(tmp_path / "run")]) == 2
    assert "offline only" in capsys.readouterr().err
