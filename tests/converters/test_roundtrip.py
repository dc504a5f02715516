"""MCAP logs -> LeRobot dataset -> back, on real files: features, values, metadata, refusals, third-party loaders."""

from __future__ import annotations

import json
import pathlib
import shutil

import numpy as np
import pytest

from shield_data import schema
from shield_data.converters import convert_logs, dataset_features
from shield_data.converters.pipeline import file_sha256
from shield_data.datasets.reader import dataset_episode
from shield_data.errors import DatasetError, LogError
from shield_data.logs import read_episode
from shield_data.schema import ActionSource


@pytest.fixture(scope="module")
def ds(dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(dataset.repo_id, root=dataset.root)


@pytest.fixture(scope="module")
def logged(dataset):
    return [read_episode(p) for p in dataset.logs.paths]


def columns(ds) -> dict[str, np.ndarray]:
    """Every column of the dataset's Arrow table as numpy (list features as 2-D arrays)."""
    out = {}
    for key in ds.hf_dataset.column_names:
        out[key] = np.asarray(ds.hf_dataset.with_format("numpy")[key])
    return out


def test_features(ds) -> None:
    f = ds.meta.features
    assert f[schema.OBS_STATE]["names"] == schema.STATE_NAMES
    assert f[schema.OBS_STATE]["dtype"] == "float32" and tuple(f[schema.OBS_STATE]["shape"]) == (18,)
    assert f[schema.ACTION]["names"] == schema.ACTION_NAMES_XYZRZ
    for key in (schema.REWARD, schema.DONE, schema.TRUNCATED, schema.IS_INTERVENTION, schema.ACTION_SOURCE):
        assert key in f and key in ds.hf_dataset.column_names
    assert {k: f[k]["dtype"] for k in dataset_features(schema.ACTION_NAMES_XYZRZ)} == {
        k: v["dtype"] for k, v in dataset_features(schema.ACTION_NAMES_XYZRZ).items()
    }
    assert ds.meta.fps == 20


def test_frames_and_episodes(ds, dataset, logged) -> None:
    total = sum(ep.num_steps for ep in logged)
    assert total == dataset.logs.steps == dataset.report.frames
    assert len(ds) == ds.meta.total_frames == total
    assert ds.meta.total_episodes == dataset.report.episodes == len(logged) == 3
    assert dataset.report.successes == sum(r.success for r in dataset.logs.results)
    assert dataset.report.skipped == [] and dataset.report.included_incomplete == []


def test_values_equal_the_logs(ds, logged) -> None:
    col = columns(ds)
    for i, ep in enumerate(logged):
        rows = col["episode_index"] == i
        assert rows.sum() == ep.num_steps
        np.testing.assert_array_equal(col["frame_index"][rows], np.arange(ep.num_steps))
        state = col[schema.OBS_STATE][rows]
        assert state.dtype == np.float32
        np.testing.assert_array_equal(state, ep.state()[:-1])
        np.testing.assert_array_equal(col[schema.ACTION][rows], ep.action)
        np.testing.assert_array_equal(col[schema.REWARD][rows].reshape(-1), ep.reward)
        np.testing.assert_array_equal(col[schema.DONE][rows].reshape(-1), ep.terminated | ep.truncated)
        np.testing.assert_array_equal(col[schema.TRUNCATED][rows].reshape(-1), ep.truncated)
        np.testing.assert_array_equal(col[schema.ACTION_SOURCE][rows].reshape(-1), ep.source)
        np.testing.assert_array_equal(
            col[schema.IS_INTERVENTION][rows].reshape(-1), ep.source != ActionSource.AGENT
        )
        assert set(ep.source.tolist()) == {ActionSource.DEMO}


def test_getitem_frame(ds, logged) -> None:
    frame = ds[0]
    np.testing.assert_array_equal(frame[schema.OBS_STATE].numpy(), logged[0].state()[0])
    np.testing.assert_array_equal(frame[schema.ACTION].numpy(), logged[0].action[0])


def test_task_string_stored(ds, logged) -> None:
    description = logged[0].meta["task_description"]
    assert list(ds.meta.tasks.index) == [description]
    assert ds[0]["task"] == description


def test_sidecar_links_episodes_to_their_logs(dataset, logged) -> None:
    rows = [
        json.loads(line) for line in (dataset.root / schema.SHIELD_EPISODES_FILE).read_text().splitlines()
    ]
    assert [r["episode_index"] for r in rows] == [0, 1, 2]
    for row, ep, path in zip(rows, logged, dataset.logs.paths):
        assert row["source_log"] == str(path.resolve())
        assert row["source_sha256"] == file_sha256(path)
        assert row["complete_log"] is True and row["success"] == ep.success
        assert row["steps"] == ep.num_steps and row["task"] == "nist-usb"
        assert row["source_counts"] == {"agent": 0, "demo": ep.num_steps, "correction": 0}
        np.testing.assert_array_equal(np.array(row["final_state"], np.float32), ep.state()[-1])
        assert row["meta"]["seed"] == ep.meta["seed"]


def test_dataset_episode_equals_the_log(dataset, logged) -> None:
    for i, ep in enumerate(logged):
        back = dataset_episode(dataset.root, i, repo_id=dataset.repo_id)
        back.validate()
        np.testing.assert_array_equal(back.state(), ep.state())
        np.testing.assert_array_equal(back.action, ep.action)
        np.testing.assert_array_equal(back.reward, ep.reward)
        np.testing.assert_array_equal(back.source, ep.source)
        np.testing.assert_array_equal(back.terminated, ep.terminated)
        np.testing.assert_array_equal(back.truncated, ep.truncated)
        np.testing.assert_array_equal(back.t_ns - back.t_ns[0], ep.t_ns - ep.t_ns[0])
        # The absolute path is rebuilt from the float32 relative pose and the logged reset pose.
        np.testing.assert_allclose(back.pose_abs, ep.pose_abs, rtol=0, atol=1e-6)
        assert back.success == ep.success and back.meta["seed"] == ep.meta["seed"]
    with pytest.raises(DatasetError, match="out of range"):
        dataset_episode(dataset.root, 3, repo_id=dataset.repo_id)


def test_lerobot_replay_buffer_loads_it(ds) -> None:
    from lerobot.rl.buffer import ReplayBuffer

    buf = ReplayBuffer.from_lerobot_dataset(ds, device="cpu", state_keys=[schema.OBS_STATE], use_drq=False)
    assert len(buf) == len(ds)


# ------------------------------------------------------------------------------------------ refusals
def test_refuses_an_existing_root(dataset, tmp_path) -> None:
    before = sorted(p.relative_to(dataset.root) for p in dataset.root.rglob("*"))
    with pytest.raises(DatasetError, match="exists already"):
        convert_logs(dataset.logs.dir, repo_id=dataset.repo_id, root=dataset.root)
    assert sorted(p.relative_to(dataset.root) for p in dataset.root.rglob("*")) == before
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match=str(empty)):
        convert_logs(dataset.logs.dir, repo_id=dataset.repo_id, root=empty)


def test_log_dir_without_mcap(tmp_path) -> None:
    (tmp_path / "logs").mkdir()
    with pytest.raises(LogError, match="no .mcap files"):
        convert_logs(tmp_path / "logs", repo_id="local/x", root=tmp_path / "ds")
    with pytest.raises(LogError, match="no such directory"):
        convert_logs(tmp_path / "missing", repo_id="local/x", root=tmp_path / "ds")
    assert not (tmp_path / "ds").exists()


def test_non_mcap_file_is_named(tmp_path, dataset) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    shutil.copy(dataset.logs.paths[0], logs / "a.mcap")
    (logs / "x.mcap").write_text("not an mcap file\n")
    with pytest.raises(LogError) as err:
        convert_logs(logs, repo_id="local/x", root=tmp_path / "ds")
    assert str(logs / "x.mcap") in str(err.value) and "not an MCAP file" in str(err.value)
    assert list(tmp_path.glob("*ds*")) == []  # nothing half-written


def test_incomplete_log_is_skipped_or_included(tmp_path, dataset) -> None:
    """A log cut short (a killed collector) is skipped by default and its readable part kept on request."""
    logs = tmp_path / "logs"
    logs.mkdir()
    whole = dataset.logs.paths[1]
    shutil.copy(dataset.logs.paths[0], logs / "a.mcap")
    data = whole.read_bytes()
    (logs / "b.mcap").write_bytes(data[: int(len(data) * 0.4)])  # inside the data, before the end metadata
    rep = convert_logs(logs, repo_id="local/cut", root=tmp_path / "skip")
    assert rep.episodes == 1 and [pathlib.Path(p).name for p, _ in rep.skipped] == ["b.mcap"]
    rep = convert_logs(logs, repo_id="local/cut", root=tmp_path / "keep", include_incomplete=True)
    assert rep.episodes == 2 and rep.included_incomplete == [str(logs / "b.mcap")]
    part = dataset_episode(tmp_path / "keep", 1, repo_id="local/cut")
    full = read_episode(whole)
    assert (
        0 < part.num_steps < full.num_steps
        and "success" not in read_episode(logs / "b.mcap", allow_incomplete=True).meta
    )
    np.testing.assert_array_equal(part.state()[:-1], full.state()[: part.num_steps])


def test_a_faulted_episode_is_skipped_by_name_and_never_becomes_data(tmp_path, scripted_logs) -> None:
    """The collector flags a physics fault in the log; convert names the log, skips it, and every episode it
    does write carries ``sim_fault: false`` in the sidecar."""
    from shield_data.datasets.format import read_sidecar
    from shield_data.sim_collect.collector import run_episode
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.sim_collect.tasks import get_task

    logs = tmp_path / "logs"
    shutil.copytree(scripted_logs.dir, logs)
    env = InsertionEnv(get_task("nist-usb").replace(penetration_limit=1e-6))
    faulted = logs / "episode_000099.mcap"
    res = run_episode(env, make_scripted_policy("spiral", env.spec_task), seed=3, out_path=faulted,
                      options={"offset": (0.0015, 0.0, 0.0, 0.0)})
    assert res.sim_fault and read_episode(faulted).meta["sim_fault"] is True
    report = convert_logs(logs, repo_id="local/f", root=tmp_path / "ds")
    assert report.episodes == len(scripted_logs.paths)
    assert [p for p, _ in report.skipped] == [str(faulted)]
    assert "sim fault" in report.skipped[0][1]
    rows = read_sidecar(tmp_path / "ds")
    assert len(rows) == len(scripted_logs.paths) and all(r["sim_fault"] is False for r in rows)
