"""Shared factories: seeded sim episodes, real MCAP logs, a real LeRobot dataset and a tiny training run.

The expensive ones (collect -> convert -> train) are session-scoped and treated as read-only by tests.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Callable

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from shield_data.sim_collect.tasks import TaskSpec, get_task

TASK = "nist-usb"
REPO_ID = "local/usb-demos"
COLLECT_SEED = 0


@dataclasses.dataclass(frozen=True)
class Logs:
    """A directory of collected MCAP episode logs and what the collector reported for each."""

    dir: pathlib.Path
    paths: list[pathlib.Path]
    results: list  # collector.EpisodeResult

    @property
    def steps(self) -> int:
        return sum(r.steps for r in self.results)


@dataclasses.dataclass(frozen=True)
class Dataset:
    """A LeRobot dataset converted from :class:`Logs`."""

    root: pathlib.Path
    repo_id: str
    report: object  # converters.ConvertReport
    logs: Logs


@dataclasses.dataclass(frozen=True)
class Run:
    """A tiny DDPGfD training run on :class:`Dataset`."""

    dir: pathlib.Path
    summary: dict
    dataset: Dataset


@pytest.fixture(scope="session")
def task() -> TaskSpec:
    return get_task(TASK)


@pytest.fixture
def make_env(task: TaskSpec) -> Callable[..., object]:
    """Factory of fresh ``InsertionEnv``s (of the default task unless given another spec), sensor noise off:
    the physics tests compare exact signals (tests/sim_collect/test_noise.py covers the noise)."""
    from shield_data.sim_collect.env import InsertionEnv

    def make(spec: TaskSpec | None = None, modality: str = "pose-ft") -> InsertionEnv:
        return InsertionEnv(spec or task, modality, sensor_noise=False)

    return make


def collect_logs(out: pathlib.Path, policy: str, episodes: int, seed: int = COLLECT_SEED) -> Logs:
    from shield_data.logs import list_episode_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy

    spec = get_task(TASK)
    results = collect(
        InsertionEnv(spec),
        make_scripted_policy(policy, spec),
        episodes=episodes,
        seed=seed,
        out_dir=out,
        policy_id=policy,
    )
    return Logs(dir=out, paths=list_episode_logs(out), results=results)


@pytest.fixture(scope="session")
def scripted_logs(tmp_path_factory: pytest.TempPathFactory) -> Logs:
    """Three scripted demonstrations logged to MCAP (read-only)."""
    return collect_logs(tmp_path_factory.mktemp("collect") / "logs", "scripted", 3)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory: pytest.TempPathFactory, scripted_logs: Logs) -> Dataset:
    """``scripted_logs`` converted to a LeRobot dataset (read-only)."""
    from shield_data.converters import convert_logs

    root = tmp_path_factory.mktemp("convert") / "usb-demos"
    report = convert_logs(scripted_logs.dir, repo_id=REPO_ID, root=root)
    return Dataset(root=root, repo_id=REPO_ID, report=report, logs=scripted_logs)


@pytest.fixture(scope="session")
def train_run(tmp_path_factory: pytest.TempPathFactory, dataset: Dataset) -> Run:
    """DDPGfD on ``dataset`` with a tiny budget: 20 offline updates, 2 online episodes (read-only)."""
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
    from shield_data.training.train import train

    out = tmp_path_factory.mktemp("train") / "run"
    summary = train(
        TrainConfig(dataset=dataset.root, repo_id=dataset.repo_id, out=out, seed=0, corrector="none",
                    budget=BudgetConfig(offline_steps=20, online_episodes=2, online_minutes=8.0),
                    validation=ValidationConfig(window=2, validation_episodes=0),
                    system=SystemConfig(sync=True))
    )
    return Run(dir=out, summary=summary, dataset=dataset)


def start_local_ray():
    """A private Ray of 2 CPUs on the loopback address, as the commands start one (``executors.local_ray_options``:
    workers at the driver's priority); skips the test without the ``ray`` extra. The caller shuts it down."""
    ray = pytest.importorskip("ray")
    from shield_data.executors import local_ray_options

    ray.init(**local_ray_options(2), include_dashboard=False, log_to_driver=False, configure_logging=False)
    return ray
