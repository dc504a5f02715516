"""Bulk replay loading of real LeRobot datasets: transitions, episode ends, validity, action sources, errors."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest
import torch

from shield_data import schema
from shield_data.datasets import load_replay
from shield_data.datasets.format import write_dataset
from shield_data.errors import DatasetError
from shield_data.logs import read_episode
from shield_data.schema import ActionSource
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy

CORRECTED = slice(5, 10)


class Hold:
    """Does nothing until the time limit: a truncated episode."""

    name = "hold"

    def reset(self, rng, info) -> None:
        pass

    def act(self, obs, info):
        return np.zeros(4, np.float32), ActionSource.AGENT


@pytest.fixture(scope="module")
def mixed(tmp_path_factory, task):
    """A dataset of a spiral success with a corrected span, then a truncated episode (time limit)."""
    env, short = InsertionEnv(task), InsertionEnv(task.replace(episode_s=1.0))
    spiral = run_episode(env, make_scripted_policy("spiral", env.spec_task), seed=1, keep=True).episode
    assert spiral.success
    spiral.source[CORRECTED] = ActionSource.CORRECTION
    held = run_episode(short, Hold(), seed=2, keep=True).episode
    assert held.truncated[-1] and not held.terminated.any()
    root = tmp_path_factory.mktemp("mixed") / "mixed"
    write_dataset(
        [(spiral, {}), (held, {})],
        repo_id="local/mixed",
        root=root,
        fps=20,
        action_names=schema.ACTION_NAMES_XYZRZ,
    )
    return root, [spiral, held]


def episode_rows(rt, i: int) -> np.ndarray:
    return np.flatnonzero(rt.episode_index.numpy() == i)


def test_transitions_of_a_converted_dataset(dataset) -> None:
    rt = load_replay(dataset.repo_id, dataset.root)
    logged = [read_episode(p) for p in dataset.logs.paths]
    assert len(rt) == dataset.report.frames == sum(ep.num_steps for ep in logged)
    assert rt.state_names == schema.STATE_NAMES and rt.action_names == schema.ACTION_NAMES_XYZRZ
    assert rt.obs.dtype == rt.next_obs.dtype == rt.action.dtype == rt.reward.dtype == torch.float32
    assert rt.terminated.dtype == rt.truncated.dtype == rt.valid.dtype == torch.bool
    assert rt.source.dtype == torch.int64
    for i, ep in enumerate(logged):
        rows = episode_rows(rt, i)
        state = ep.state()
        np.testing.assert_array_equal(rt.obs[rows].numpy(), state[:-1])
        # next_obs is the next row inside the episode, and the logged final state after the last step.
        np.testing.assert_array_equal(rt.next_obs[rows[:-1]].numpy(), rt.obs[rows[1:]].numpy())
        np.testing.assert_array_equal(rt.next_obs[rows].numpy(), state[1:])
        np.testing.assert_array_equal(rt.action[rows].numpy(), ep.action)
        np.testing.assert_array_equal(rt.reward[rows].numpy(), ep.reward)
        assert ep.success
        expect_term = np.zeros(len(rows), bool)
        expect_term[-1] = True  # terminated only at the success step
        np.testing.assert_array_equal(rt.terminated[rows].numpy(), expect_term)
        np.testing.assert_array_equal(rt.terminated[rows].numpy(), rt.reward[rows].numpy() > 0)
        assert not rt.truncated[rows].any()
    assert rt.valid.all()
    assert set(rt.source.tolist()) == {int(ActionSource.DEMO)}


def test_sources_truncation_and_final_state(mixed) -> None:
    root, (spiral, held) = mixed
    rt = load_replay("local/mixed", root)
    a, b = episode_rows(rt, 0), episode_rows(rt, 1)
    assert len(a) == spiral.num_steps and len(b) == held.num_steps == 20
    expect = np.full(spiral.num_steps, int(ActionSource.DEMO))  # the spiral demonstrates
    expect[CORRECTED] = int(ActionSource.CORRECTION)
    np.testing.assert_array_equal(rt.source[a].numpy(), expect)
    np.testing.assert_array_equal(rt.source[b].numpy(), 0)
    assert rt.terminated[a[-1]] and not rt.terminated[a[:-1]].any()
    assert not rt.terminated[b].any()
    np.testing.assert_array_equal(rt.truncated[b].numpy(), np.arange(20) == 19)
    # The truncated step bootstraps from the logged final state, so it stays valid.
    np.testing.assert_array_equal(rt.next_obs[b[-1]].numpy(), held.state()[-1])
    assert rt.valid.all()


def test_truncated_step_without_final_state_is_invalid(mixed, tmp_path) -> None:
    root, _ = mixed
    copy = tmp_path / "nofinal"
    shutil.copytree(root, copy)
    side = copy / schema.SHIELD_EPISODES_FILE
    rows = [json.loads(line) for line in side.read_text().splitlines()]
    side.write_text(
        "".join(json.dumps({k: v for k, v in r.items() if k != "final_state"}) + "\n" for r in rows)
    )
    rt = load_replay("local/nofinal", copy)
    b = episode_rows(rt, 1)
    expect = np.ones(len(rt), bool)
    expect[b[-1]] = False  # a truncated step with no next state to bootstrap from
    np.testing.assert_array_equal(rt.valid.numpy(), expect)
    np.testing.assert_array_equal(rt.next_obs[b[-1]].numpy(), rt.obs[b[-1]].numpy())
    a = episode_rows(rt, 0)
    assert rt.valid[a].all() and rt.terminated[a[-1]]  # a terminal step needs no next state


def test_missing_dataset_dir_is_named(tmp_path) -> None:
    missing = tmp_path / "no-such-dataset"
    with pytest.raises(DatasetError, match="no such dataset directory") as err:
        load_replay("local/no-such-dataset", missing)
    assert str(missing) in str(err.value) and err.value.where == missing


def test_directory_that_is_not_a_dataset(tmp_path) -> None:
    (tmp_path / "logs").mkdir()
    with pytest.raises(DatasetError, match="not a LeRobot dataset") as err:
        load_replay("local/logs", tmp_path / "logs")
    assert str(tmp_path / "logs") in str(err.value)


@pytest.fixture(scope="module")
def multi_file(tmp_path_factory, dataset):
    """Three copies of ``dataset`` aggregated by lerobot into one data file per chunk (chunks 000-002), with
    the sidecar tiled to match."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from shield_data.datasets.format import read_sidecar, write_sidecar

    root = tmp_path_factory.mktemp("multi") / "multi"
    aggregate_datasets([dataset.repo_id] * 3, "local/multi", roots=[dataset.root] * 3, aggr_root=root,
                       data_files_size_in_mb=0, chunk_size=1)
    side, per = read_sidecar(dataset.root), dataset.report.episodes
    write_sidecar(root, [{**r, "episode_index": r["episode_index"] + c * per} for c in range(3) for r in side])
    assert len(list((root / "data").glob("*/*.parquet"))) == 3
    return root


@pytest.mark.parametrize("which", ["dataset", "mixed", "multi_file"])
def test_direct_read_equals_lerobot_dataset(which, request) -> None:
    """Loading a local root reads the parquet files with pyarrow; the tensors (and the Arrow columns) are
    exactly those of the table of an open LeRobotDataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from shield_data.datasets.format import data_columns, data_table, load_metadata, table_of

    root = {"dataset": lambda r: r.root, "mixed": lambda r: r[0], "multi_file": lambda r: r}[which](
        request.getfixturevalue(which))
    direct = load_replay("local/x", root)
    ds = LeRobotDataset("local/x", root=root, video_backend="pyav")
    through_lerobot = load_replay("local/x", root, dataset=ds)
    for f in dataclasses.fields(direct):
        a, b = getattr(direct, f.name), getattr(through_lerobot, f.name)
        if isinstance(a, torch.Tensor):
            assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), f.name
        else:
            assert a == b, f.name
    meta = load_metadata("local/x", root)
    table, theirs = data_table(meta, data_columns(meta)), table_of(ds)
    assert table.schema.remove_metadata() == theirs.schema.remove_metadata()
    assert table.equals(theirs)


def _final_states_line_by_line(root):
    """final_states as it was before its pyarrow fast path: json.loads line by line."""
    from shield_data.datasets.format import read_sidecar, sidecar_by_episode

    path = root / schema.SHIELD_EPISODES_FILE
    out = {}
    for k, row in sidecar_by_episode(read_sidecar(root), path).items():
        if "final_state" in row:
            try:
                out[k] = np.asarray(row["final_state"], np.float32).reshape(-1)
            except (TypeError, ValueError):
                raise DatasetError(path, f"episode {k}: final_state is not a list of numbers") from None
    return out


SIDECARS = {
    "plain": b'{"episode_index": 0, "final_state": [0.1, -2e-7, 3], "meta": {"a": [1, "x"]}}\n'
             b'{"episode_index": 1, "final_state": [1.5, 2.5, 0.30000000000000004]}\n',
    "blank and CRLF lines": b'{"episode_index": 0, "final_state": [1]}\r\n\n  \n{"episode_index": 1, "final_state": [2]}\n',
    "a row without final_state": b'{"episode_index": 0, "final_state": [1]}\n{"episode_index": 1}\n',
    "repeated episode": b'{"episode_index": 0, "final_state": [1]}\n{"episode_index": 0, "final_state": [2]}\n',
    "NaN": b'{"episode_index": 0, "final_state": [NaN, 1]}\n',
    "nested list": b'{"episode_index": 0, "final_state": [[1, 2], [3, 4]]}\n',
    "scalar": b'{"episode_index": 0, "final_state": 5}\n',
    "null value": b'{"episode_index": 0, "final_state": [null, 1]}\n',
    "two objects on a line": b'{"episode_index": 0, "final_state": [1]} {"episode_index": 1, "final_state": [2]}\n',
    "non-UTF-8 key": b'{"episode_index": 0, "t\xffsk": 1, "final_state": [1]}\n',
    "string index": b'{"episode_index": "0", "final_state": [1]}\n',
    "words": b'{"episode_index": 0, "final_state": ["a"]}\n',
    "empty": b"",
}


@pytest.mark.parametrize("name", sorted(SIDECARS))
def test_final_states_equal_line_by_line_reading(name, tmp_path) -> None:
    """final_states reads the sidecar with pyarrow where it can: the same states (bit for bit), or the same
    error naming the file and line, as json.loads line by line."""
    from shield_data.datasets.format import final_states

    (tmp_path / "meta").mkdir()
    (tmp_path / schema.SHIELD_EPISODES_FILE).write_bytes(SIDECARS[name])
    try:
        want = _final_states_line_by_line(tmp_path)
    except DatasetError as exc:
        with pytest.raises(DatasetError) as err:
            final_states(tmp_path)
        assert str(err.value) == str(exc)
        return
    got = final_states(tmp_path)
    # Standard JSON takes the fast path. NaN is not JSON: pyarrow's reader took it up to 26 and refuses it
    # from 27, where the line-by-line reading gives the same states (asserted below either way).
    if name in ("plain", "blank and CRLF lines", "repeated episode"):
        from shield_data.datasets.format import _final_states_arrow

        assert _final_states_arrow(tmp_path / schema.SHIELD_EPISODES_FILE) is not None
    assert got.keys() == want.keys()
    for k in want:
        assert got[k].dtype == want[k].dtype == np.float32
        np.testing.assert_array_equal(got[k].view(np.int32), want[k].view(np.int32))
