"""The collector: one road for an episode (log and memory agree), and collect records never overwritten."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shield_data import schema as S
from shield_data.logs import read_episode
from shield_data.sim_collect.collector import collect, run_episode, write_collect_record
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy

FIELDS = ("t_ns", "pose_rel", "pose_abs", "velocity", "wrench", "action", "source", "reward", "terminated",
          "truncated")


@pytest.fixture(scope="module")
def env() -> InsertionEnv:
    return InsertionEnv("nist-usb")


def test_the_kept_episode_is_the_logged_one(tmp_path: Path, env: InsertionEnv) -> None:
    pol = make_scripted_policy("spiral", env.spec_task)
    logged = run_episode(env, pol, seed=3, out_path=tmp_path / "e.mcap", keep=True)
    alone = run_episode(env, pol, seed=3, keep=True)  # memory only: the same episode, bit for bit
    assert logged.episode is not None and alone.episode is not None
    for f in FIELDS:
        a, b = getattr(logged.episode, f), getattr(alone.episode, f)
        assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), f
    assert logged.episode.meta == alone.episode.meta
    disk = read_episode(tmp_path / "e.mcap")
    mem = logged.episode
    assert mem.num_steps == logged.steps == disk.num_steps > 0
    assert {**mem.meta, "log_format_version": S.LOG_FORMAT_VERSION} == disk.meta
    for f in FIELDS:
        if f == "pose_rel":  # the log stores the rotation as a quaternion
            np.testing.assert_allclose(disk.pose_rel, mem.pose_rel, rtol=0, atol=1e-9)
        else:
            np.testing.assert_array_equal(getattr(disk, f), getattr(mem, f), err_msg=f)
    assert run_episode(env, pol, seed=3).episode is None  # nothing kept unless asked


def test_collect_records_are_never_overwritten(tmp_path: Path, env: InsertionEnv) -> None:
    pol = make_scripted_policy("scripted", env.spec_task)
    out = tmp_path / "logs"
    collect(env, pol, episodes=1, seed=0, out_dir=out, command="first")
    first = (out / "collect_000000.json").read_bytes()
    collect(env, pol, episodes=1, seed=0, out_dir=out, command="again")  # a resumed run: the log is kept
    assert (out / "collect_000000.json").read_bytes() == first
    assert json.loads((out / "collect_000000-1.json").read_text())["command"] == "again"
    assert sorted(p.name for p in out.iterdir()) == ["collect_000000-1.json", "collect_000000.json",
                                                     "episode_000000.mcap"]


def test_write_collect_record_is_exclusive(tmp_path: Path) -> None:
    (tmp_path / "collect_000005.json").write_text("not ours")
    (tmp_path / "collect_000005-1.json").write_text("not ours either")
    path = write_collect_record(tmp_path, 5, {"episodes": 2})
    assert path.name == "collect_000005-2.json" and json.loads(path.read_text()) == {"episodes": 2}
    assert (tmp_path / "collect_000005.json").read_text() == "not ours"
    assert (tmp_path / "collect_000005-1.json").read_text() == "not ours either"
    assert not list(tmp_path.glob(".collect_*"))  # no temporary file left behind


def test_a_logged_episode_reports_what_its_log_cost(tmp_path) -> None:
    """``log_cpu_s``: the CPU seconds of the MCAP writer alone (0 unlogged), less than the whole episode's."""
    import time

    env = InsertionEnv("nist-usb")
    pol = make_scripted_policy("scripted", env.spec_task)
    t = time.process_time()
    logged = run_episode(env, pol, seed=4, out_path=tmp_path / "e.mcap")
    whole = time.process_time() - t
    unlogged = run_episode(env, pol, seed=4, keep=True)
    env.close()
    assert unlogged.log_cpu_s == 0.0 and logged.steps == unlogged.steps
    assert 0 < logged.log_cpu_s < whole
