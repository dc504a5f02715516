"""Corrupted datasets: ``check`` reports each problem as a finding (never a traceback, never a pass) and the
loaders refuse them with one-line ``DatasetError``s. Every case corrupts a copy of a real converted dataset."""

from __future__ import annotations

import json
import os
import shutil

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from shield_data import schema
from shield_data.check import check_path
from shield_data.datasets import load_replay
from shield_data.datasets.format import read_sidecar
from shield_data.datasets.reader import dataset_episode
from shield_data.errors import DatasetError

DATA = "data/chunk-000/file-000.parquet"
EPISODES = "meta/episodes/chunk-000/file-000.parquet"
INFO = "meta/info.json"
VIDEO = "videos/observation.images.wrist/chunk-000/file-000.mp4"


@pytest.fixture
def copy(dataset, tmp_path):
    """A writable copy of the session's converted dataset (3 scripted nist-usb episodes, no camera)."""
    root = tmp_path / "usb-demos"
    shutil.copytree(dataset.root, root)
    return root


@pytest.fixture(scope="module")
def camera_dataset(tmp_path_factory):
    """Two hdmi-moving demonstrations with the wrist camera as a video feature (read-only)."""
    from shield_data.converters import convert_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy

    base = tmp_path_factory.mktemp("camera")
    env = InsertionEnv("hdmi-moving")
    collect(env, make_scripted_policy("scripted", env.spec_task), episodes=2, seed=0, out_dir=base / "logs",
            policy_id="scripted")
    convert_logs(base / "logs", repo_id="local/hdmi", root=base / "hdmi")
    return base / "hdmi"


def _edit_parquet(path, edit) -> None:
    table = pq.read_table(path)
    pq.write_table(edit(table), path)


def _set(table: pa.Table, key: str, values) -> pa.Table:
    i = table.column_names.index(key)
    return table.set_column(i, key, pa.array(values, type=table.schema.field(key).type))


def _map_column(key: str, fn):
    def edit(table: pa.Table) -> pa.Table:
        return _set(table, key, fn(table.column(key).to_pylist()))
    return edit


def _edit_info(root, **changes) -> None:
    info = json.loads((root / INFO).read_text())
    info.update(changes)
    (root / INFO).write_text(json.dumps(info))


def _errors(root) -> list[str]:
    report = check_path(root)
    return [f"{f.check}: {f.message}" for f in report.errors]


def _assert_found(root, *needles: str) -> None:
    errors = _errors(root)
    assert errors, "check passed a corrupted dataset"
    text = " | ".join(errors)
    for needle in needles:
        assert needle in text, text


def test_the_clean_dataset_has_no_findings(dataset) -> None:
    assert _errors(dataset.root) == []


# ------------------------------------------------------------------------------ data columns and indices
def _nan_at(k):
    return lambda v: [float("nan") if i == k else x for i, x in enumerate(v)]


CASES = {
    "nan timestamp": (DATA, _map_column("timestamp", _nan_at(4)), ["timestamp: 1 non-finite"]),
    "reversed timestamps": (DATA, _map_column("timestamp", lambda v: v[:5][::-1] + v[5:]), ["go backwards"]),
    "constant timestamps": (DATA, _map_column("timestamp", lambda v: [0.0] * len(v)), ["stand still"]),
    "timestamps off fps": (DATA, _map_column("timestamp", lambda v: [2 * x for x in v]), ["disagrees with fps"]),
    "frame_index corrupted": (DATA, _map_column("frame_index", lambda v: [v[0] + 7] + v[1:]), ["frame_index is 7"]),
    "episode_index corrupted": (DATA, _map_column("episode_index", lambda v: [2] + v[1:]), ["episode_index"]),
    "index corrupted": (DATA, _map_column("index", lambda v: v[:3] + [99] + v[4:]), ["index is 99 at row 3"]),
    "frame_index dropped": (DATA, lambda t: t.drop_columns(["frame_index"]), ["'frame_index' is in info.json"]),
    "episode_index dropped": (DATA, lambda t: t.drop_columns(["episode_index"]), ["'episode_index'"]),
    "index dropped": (DATA, lambda t: t.drop_columns(["index"]), ["'index' is in info.json"]),
    "a row deleted": (DATA, lambda t: pa.concat_tables([t.slice(0, 5), t.slice(6)]), ["total_frames="]),
    "state as float64": (DATA, lambda t: t.set_column(0, schema.OBS_STATE, t.column(0).cast(
        pa.list_(pa.float64(), 18))), ["is double in the data, float32 in info.json"]),
    "action of 3 values": (DATA, lambda t: t.set_column(t.column_names.index(schema.ACTION), schema.ACTION, pa.array(
        [a[:3] for a in t.column(schema.ACTION).to_pylist()], pa.list_(pa.float32(), 3))),
        ["'action' has 3 values per row"]),
    "reward as int": (DATA, lambda t: t.set_column(t.column_names.index(schema.REWARD), schema.REWARD,
                                                   t.column(schema.REWARD).cast(pa.int64())), ["'next.reward' is int64"]),
    "inf in the rotation": (DATA, _map_column(schema.OBS_STATE, lambda v: [
        [float("inf") if (i == 2 and j == 4) else x for j, x in enumerate(row)] for i, row in enumerate(v)]),
        ["nan/inf: pose_rel has 1 non-finite"]),
    "nan in the rotation": (DATA, _map_column(schema.OBS_STATE, lambda v: [
        [float("-inf") if (i == 0 and j == 3) else x for j, x in enumerate(row)] for i, row in enumerate(v)]),
        ["nan/inf: pose_rel"]),
    "episodes meta length": (EPISODES, _map_column("length", lambda v: [v[0] + 1] + v[1:]), ["episode 0: length"]),
    "episodes meta from/to": (EPISODES, _map_column("dataset_from_index", lambda v: [v[0]] + [x + 1 for x in v[1:]]),
                              ["episode 1: rows"]),
    "episodes meta data file index": (EPISODES, _map_column("data/file_index", lambda v: [7] + v[1:]),
                                      ["episode 0: data chunk 0 file 7 names data/chunk-000/file-007.parquet"]),
    "episodes meta data chunk index": (EPISODES, _map_column("data/chunk_index", lambda v: v[:-1] + [3]),
                                       ["episode 2: data chunk 3 file 0", "does not exist"]),
    "episodes meta own file index": (EPISODES, _map_column("meta/episodes/file_index", lambda v: [0, 4] + v[2:]),
                                     ["episode 1: meta/episodes chunk 0 file 4"]),
    "episodes meta action stats": (EPISODES, _map_column("stats/action/min", lambda v: [[x - 0.5 for x in v[0]]] + v[1:]),
                                   ["episode 0: stats/action/min[0]"]),
    "episodes meta state stats": (EPISODES, _map_column("stats/observation.state/max",
                                                        lambda v: v[:1] + [[x * 3 + 1 for x in v[1]]] + v[2:]),
                                  ["episode 1: stats/observation.state/max[0]"]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_check_reports_corrupted_columns(copy, name) -> None:
    rel, edit, needles = CASES[name]
    _edit_parquet(copy / rel, edit)
    _assert_found(copy, *needles)


def test_zero_episodes(copy) -> None:
    _edit_parquet(copy / DATA, lambda t: t.slice(0, 0))
    _edit_info(copy, total_episodes=0, total_frames=0)
    _assert_found(copy, "empty: the dataset has no episodes")


def test_info_shape_differs_from_data(copy) -> None:
    info = json.loads((copy / INFO).read_text())
    info["features"][schema.ACTION]["shape"] = [5]
    (copy / INFO).write_text(json.dumps(info))
    _assert_found(copy, "'action' has 4 values per row in the data, info.json shape (5,)")


# ------------------------------------------------------------------------------ the sidecar
def _edit_sidecar(root, edit) -> None:
    path = root / schema.SHIELD_EPISODES_FILE
    path.write_bytes(edit(path.read_bytes()))


def _rows(fn):
    def edit(raw: bytes) -> bytes:
        rows = [json.loads(line) for line in raw.decode().splitlines()]
        return "".join(json.dumps(r) + "\n" for r in fn(rows)).encode()
    return edit


def _set_row(k, **fields):
    return _rows(lambda rows: [r | fields if i == k else r for i, r in enumerate(rows)])


SIDECAR = {
    "cut line": (lambda raw: raw[: raw.index(b"\n") + 40], ["line 2: not valid JSON"]),
    "non-UTF-8 line": (lambda raw: raw.replace(b'"task"', b'"t\xffsk"', 1), ["line 1: not UTF-8"]),
    "non-object line": (lambda raw: raw + b"[1, 2]\n", ["line 4: expected a JSON object, got list"]),
    "duplicate episode": (_set_row(1, episode_index=0), ["episode 0 appears twice"]),
    "missing episode": (_rows(lambda rows: rows[:2]), ["no row for episodes [2]"]),
    "wrong steps": (_set_row(0, steps=3), ["episode 0: steps=3"]),
    "success vs reward": (_set_row(1, success=False), ["success: metadata success=False"]),
    "success not a bool": (_set_row(1, success="yes"), ["success='yes', not a boolean"]),
    "short final_state": (_set_row(2, final_state=[0.0, 1.0]), ["final_state is not 18 numbers"]),
}


@pytest.mark.parametrize("name", sorted(SIDECAR))
def test_check_reports_a_bad_sidecar(copy, name) -> None:
    edit, needles = SIDECAR[name]
    _edit_sidecar(copy, edit)
    _assert_found(copy, *needles)


def test_missing_sidecar(copy) -> None:
    (copy / schema.SHIELD_EPISODES_FILE).unlink()
    _assert_found(copy, "sidecar: missing")


@pytest.mark.parametrize("name", ["cut line", "non-UTF-8 line", "non-object line"])
def test_read_sidecar_names_file_and_line(copy, name) -> None:
    edit, needles = SIDECAR[name]
    _edit_sidecar(copy, edit)
    with pytest.raises(DatasetError) as err:
        read_sidecar(copy)
    msg = str(err.value)
    assert str(copy / schema.SHIELD_EPISODES_FILE) in msg and needles[0] in msg and "\n" not in msg
    with pytest.raises(DatasetError, match="line"):
        load_replay("local/usb-demos", copy)


# ------------------------------------------------------------------------------ videos
def test_camera_dataset_checks_clean(camera_dataset) -> None:
    assert _errors(camera_dataset) == []


@pytest.mark.parametrize("cut", [0.0, 0.5, 0.9])
def test_truncated_or_empty_video_fails_check(camera_dataset, tmp_path, cut) -> None:
    root = tmp_path / "hdmi"
    shutil.copytree(camera_dataset, root)
    video = root / VIDEO
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * cut)])
    _assert_found(root, "video: ")


def test_missing_video_fails_check(camera_dataset, tmp_path) -> None:
    root = tmp_path / "hdmi"
    shutil.copytree(camera_dataset, root)
    (root / VIDEO).unlink()
    _assert_found(root, "missing video file")


def test_video_with_broken_magic_fails_check(camera_dataset, tmp_path) -> None:
    root = tmp_path / "hdmi"
    shutil.copytree(camera_dataset, root)
    data = (root / VIDEO).read_bytes()
    assert data[4:8] == b"ftyp"
    (root / VIDEO).write_bytes(data[:4] + b"XXXX" + data[8:])  # FFmpeg still decodes it; stricter readers do not
    report = check_path(root)
    assert [(f.where, f.check) for f in report.errors] == [(str(root / VIDEO), "video")]
    assert "unreadable video file of episodes [0, 1]: starts with" in report.errors[0].message
    assert "not an MP4 'ftyp' box" in report.errors[0].message


# ------------------------------------------------------------------------------ loaders
@pytest.mark.parametrize("fps, why", [(float("nan"), "fps=nan"), (1e12, "fps=1000000000000.0"), ("20", "fps='20'"),
                                      (0, "fps=0")])
def test_bad_fps_is_one_line_everywhere(copy, fps, why) -> None:
    text = (copy / INFO).read_text()
    (copy / INFO).write_text(text.replace('"fps": 20', f'"fps": {json.dumps(fps)}'))
    for load in (lambda: load_replay("local/usb-demos", copy), lambda: dataset_episode(copy, 0)):
        with pytest.raises(DatasetError) as err:
            load()
        assert why in str(err.value) and "\n" not in str(err.value)
    _assert_found(copy, f"info: {why}")


def test_dataset_without_action_column(copy) -> None:
    _edit_parquet(copy / DATA, lambda t: t.drop_columns([schema.ACTION]))
    info = json.loads((copy / INFO).read_text())
    del info["features"][schema.ACTION]
    (copy / INFO).write_text(json.dumps(info))
    with pytest.raises(DatasetError, match="missing features \\['action'\\]") as err:
        load_replay("local/usb-demos", copy)
    assert "\n" not in str(err.value)
    _assert_found(copy, "missing features ['action']")


LOAD_CASES = {  # load_replay reads the data files itself: each refusal names the file and the field
    "listed data file missing": (EPISODES, _map_column("data/chunk_index", lambda v: v[:-1] + [3]),
                                 "data/chunk-003/file-000.parquet", "data file listed in meta/episodes is missing"),
    "column dropped": (DATA, lambda t: t.drop_columns(["frame_index"]), DATA,
                       "columns differ from info.json's features: missing \\['frame_index'\\]"),
    "action of 3 values": (DATA, CASES["action of 3 values"][1], DATA, "feature 'action': .* does not cast to"),
    "episode without rows": (DATA, lambda t: t.filter(pc.not_equal(t.column("episode_index"), 2)), "",
                             "no data rows for episodes \\[2\\] of meta/episodes"),
}


@pytest.mark.parametrize("name", sorted(LOAD_CASES))
def test_load_replay_names_the_data_file(copy, name) -> None:
    rel, edit, where, message = LOAD_CASES[name]
    _edit_parquet(copy / rel, edit)
    with pytest.raises(DatasetError, match=message) as err:
        load_replay("local/usb-demos", copy)
    assert err.value.where == (copy / where if where else copy) and "\n" not in str(err.value)


def test_old_codebase_version_is_one_line(copy) -> None:
    _edit_info(copy, codebase_version="v2.1")
    with pytest.raises(DatasetError, match="cannot load with LeRobotDataset") as err:
        load_replay("local/usb-demos", copy)
    msg = str(err.value)  # lerobot's BackwardCompatibilityError spans many lines; its gist is kept
    assert "\n" not in msg and "2.1 format" in msg and "suggested: python -m lerobot" in msg, msg
    _assert_found(copy, "load: ", "2.1 format")


def test_malformed_info_json(copy) -> None:
    (copy / INFO).write_bytes(b"{\"fps\": 20,\xff")
    _assert_found(copy, "info: not UTF-8")
    (copy / INFO).write_text('{"fps": 20, "features": []}')
    _assert_found(copy, "info: features=[]")
    with pytest.raises(DatasetError, match="features"):
        load_replay("local/usb-demos", copy)


def test_nothing_is_written_by_check(copy) -> None:
    _edit_parquet(copy / DATA, _map_column("timestamp", _nan_at(0)))
    before = {p: p.stat().st_mtime_ns for p in copy.rglob("*")}
    _errors(copy)
    assert {p: p.stat().st_mtime_ns for p in copy.rglob("*")} == before
    assert os.listdir(copy.parent) == [copy.name]


def test_check_cli_exits_1_with_findings(copy, capsys) -> None:
    from shield_data.cli import main

    _edit_parquet(copy / DATA, _map_column("frame_index", lambda v: [v[0] + 7] + v[1:]))
    (copy / schema.SHIELD_EPISODES_FILE).write_bytes(b'{"episode_index": 0, "ste')
    assert main(["check", str(copy)]) == 1
    out = capsys.readouterr()
    assert "frame_index is 7" in out.out and "Traceback" not in out.out + out.err


@pytest.mark.parametrize("rel, check, loading", [
    (DATA, "data: unreadable parquet file", "unreadable parquet file: Parquet magic bytes"),  # read by pyarrow
    (EPISODES, "episodes meta: unreadable parquet file", "cannot load with LeRobotDataset.*: .*Parquet magic bytes"),
    ("meta/tasks.parquet", "load: cannot load with LeRobotDataset",
     "cannot load with LeRobotDataset.*: .*Parquet magic bytes")])
def test_a_cut_parquet_file(copy, rel, check, loading) -> None:
    data = (copy / rel).read_bytes()
    (copy / rel).write_bytes(data[: len(data) // 2])
    _assert_found(copy, check)
    with pytest.raises(DatasetError, match=loading) as err:
        load_replay("local/usb-demos", copy)
    assert "\n" not in str(err.value)
    if rel == DATA:
        assert err.value.where == copy / DATA
