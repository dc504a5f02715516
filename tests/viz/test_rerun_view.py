"""Round trips of ``record_episode``: write real .rrd files in tmp_path and read them back with rerun's reader."""

from __future__ import annotations

import pathlib
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from shield_data.episode import Episode
from shield_data.errors import ConfigError, ShieldDataError
from shield_data.schema import ActionSource
from shield_data.viz import ViewError, record_episode

T = 40
CORRECTION = slice(10, 18)  # steps 10..17
DEMO_FROM = 30


def make_episode(
    *, steps: int = T, meta: dict[str, Any] | None = None, action_dim: int = 4, seed: int = 0
) -> Episode:
    rng = np.random.default_rng(seed)
    source = np.full(steps, ActionSource.AGENT, np.int8)
    source[CORRECTION] = ActionSource.CORRECTION
    source[DEMO_FROM:] = ActionSource.DEMO
    pose_abs = np.zeros((steps + 1, 7))
    pose_abs[:, 0] = 0.4 + 0.001 * np.sin(np.arange(steps + 1) / 5)
    pose_abs[:, 2] = np.linspace(0.02, 0.0, steps + 1)
    pose_abs[:, 3] = 1.0  # qw
    reward = np.zeros(steps, np.float32)
    terminated = np.zeros(steps, bool)
    if steps:
        reward[-1], terminated[-1] = 1.0, True
    if meta is None:
        meta = {
            "task": "usb",
            "policy": "scripted",
            "seed": 3,
            "episode_index": 7,
            "success": True,
            "epsilon": [0.002, 0.002, 0.0, 0.05],
            "socket_pose": [0.4, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
            "hole_size": [0.012, 0.0045],
            "clearance": 0.0002,
            "action_names": ["vx", "vy", "vz", "wz"],
            "reset_pose": [0.401, 0.001, 0.02, 0.0, 0.0, 0.03],
        }
    return Episode(
        meta=meta,
        t_ns=np.arange(steps + 1, dtype=np.int64) * 50_000_000 + 1_000_000_000,
        pose_rel=rng.normal(0, 1e-3, (steps + 1, 6)),
        pose_abs=pose_abs,
        velocity=rng.normal(0, 1e-2, (steps + 1, 6)),
        wrench=rng.normal(0, 5.0, (steps + 1, 6)),
        action=rng.uniform(-1, 1, (steps, action_dim)).astype(np.float32),
        source=source,
        reward=reward,
        terminated=terminated,
        truncated=np.zeros(steps, bool),
    )


def read_chunks(path: pathlib.Path) -> dict[str, list[Any]]:
    """Entity path (without the leading slash) -> chunks, static and temporal."""
    out: dict[str, list[Any]] = {}
    for chunk in RrdReader(path).stream():
        out.setdefault(chunk.entity_path.lstrip("/"), []).append(chunk)
    return out


def column(chunks: dict[str, list[Any]], entity: str, component: str) -> tuple[np.ndarray, list[Any]]:
    """(step values, per-row component batches) of the temporal rows of one entity, sorted by step."""
    tables = [c.to_record_batch() for c in chunks[entity] if not c.is_static]
    tables = [t for t in tables if component in t.schema.names]
    table = (
        pa.Table.from_batches(tables)
        if len(tables) == 1
        else pa.concat_tables([pa.Table.from_batches([t]) for t in tables], promote_options="permissive")
    )
    steps = np.asarray(table.column("step").to_pylist())
    values = table.column(component).to_pylist()
    order = np.argsort(steps, kind="stable")
    return steps[order], [values[i] for i in order]


def scalars(chunks: dict[str, list[Any]], entity: str) -> tuple[np.ndarray, np.ndarray]:
    steps, values = column(chunks, entity, "Scalars:scalars")
    return steps, np.array([v[0] for v in values])


def static_value(chunks: dict[str, list[Any]], entity: str, component: str) -> Any:
    for c in chunks[entity]:
        rb = c.to_record_batch()
        if c.is_static and component in rb.schema.names:
            return rb.column(component).to_pylist()[0]
    raise KeyError((entity, component))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Episode, pathlib.Path, dict[str, list[Any]]]:
    ep = make_episode()
    out = tmp_path_factory.mktemp("rrd") / "episode.rrd"
    assert record_episode(ep, out) == out
    return ep, out, read_chunks(out)


def test_file_is_written_in_place_with_blueprint(recorded) -> None:
    _, out, _ = recorded
    assert out.is_file() and out.stat().st_size > 0
    assert [p.name for p in out.parent.iterdir()] == ["episode.rrd"]  # the temporary file is gone
    reader = RrdReader(out)
    (rec,) = reader.recordings()
    assert rec.application_id == "shield-data"
    assert len(reader.blueprints()) == 1


def test_entities_exist(recorded) -> None:
    _, _, chunks = recorded
    expected = {
        f"plots/wrench/{n}" for n in ("force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z")
    }
    expected |= {f"plots/velocity/vel_{a}" for a in ("x", "y", "z", "rx", "ry", "rz")}
    expected |= {f"plots/action/{n}" for n in ("vx", "vy", "vz", "wz")}
    expected |= {
        "plots/reward",
        "plots/action_source",
        "plots/correction",
        "episode/events",
        "episode/action_source",
        "episode/metadata",
        "world/tcp_path",
        "world/tcp",
        "world/socket",
        "world/reset_pose",
    }
    assert expected <= set(chunks)


def test_state_series_have_t_plus_one_points_on_both_timelines(recorded) -> None:
    ep, _, chunks = recorded
    steps, values = scalars(chunks, "plots/wrench/force_z")
    assert len(steps) == T + 1
    np.testing.assert_array_equal(steps, np.arange(T + 1))
    np.testing.assert_allclose(values, ep.wrench[:, 2])
    (temporal,) = [c for c in chunks["plots/wrench/force_z"] if not c.is_static]
    assert sorted(temporal.timeline_names) == ["step", "time"]
    times = temporal.to_record_batch().column("time").cast(pa.int64()).to_numpy()
    np.testing.assert_array_equal(np.sort(times), ep.t_ns - ep.t_ns[0])
    assert "(N)" in static_value(chunks, "plots/wrench/force_z", "SeriesLines:names")[0]
    assert "(N·m)" in static_value(chunks, "plots/wrench/torque_x", "SeriesLines:names")[0]
    assert "(m/s)" in static_value(chunks, "plots/velocity/vel_z", "SeriesLines:names")[0]


def test_step_series_and_correction_track(recorded) -> None:
    ep, _, chunks = recorded
    steps, wz = scalars(chunks, "plots/action/wz")
    np.testing.assert_array_equal(steps, np.arange(T))
    np.testing.assert_allclose(wz, ep.action[:, 3], rtol=1e-6)
    _, correction = scalars(chunks, "plots/correction")
    expected = np.zeros(T)
    expected[CORRECTION] = 1.0
    np.testing.assert_array_equal(correction, expected)
    _, source = scalars(chunks, "plots/action_source")
    np.testing.assert_array_equal(source, ep.source)
    steps, states = column(chunks, "episode/action_source", "StateChange:state")
    assert steps.tolist() == [0, CORRECTION.start, CORRECTION.stop, DEMO_FROM]
    assert [s[0] for s in states] == ["agent", "correction", "agent", "demo"]


def test_events_mark_correction_spans_and_source_changes(recorded) -> None:
    _, _, chunks = recorded
    steps, texts = column(chunks, "episode/events", "TextLog:text")
    events = list(zip(steps.tolist(), [t[0] for t in texts], strict=True))
    starts = [s for s, text in events if text.startswith("correction starts")]
    ends = [s for s, text in events if text.startswith("correction ends")]
    assert starts == [CORRECTION.start] and ends == [CORRECTION.stop]
    assert (DEMO_FROM, "action source: agent -> demo") in events
    assert events[0][1].startswith("episode starts") and "task=usb" in events[0][1]
    assert events[-1] == (T, f"episode ends ({T} steps, success=True)")


def test_world_and_metadata(recorded) -> None:
    ep, _, chunks = recorded
    strips = static_value(chunks, "world/tcp_path", "LineStrips3D:strips")
    assert len(strips) == 4  # one strip per run of action source
    assert sum(len(s) for s in strips) == T + 1 + 3  # runs share their boundary points
    steps, translations = column(chunks, "world/tcp", "Transform3D:translation")
    np.testing.assert_array_equal(steps, np.arange(T + 1))
    np.testing.assert_allclose(np.array(translations)[:, 0], ep.pose_abs[:, :3], rtol=1e-6)
    half = static_value(chunks, "world/socket", "Boxes3D:half_sizes")
    np.testing.assert_allclose(half, [[0.006, 0.00225, 0.0]], rtol=1e-6)
    (text,) = static_value(chunks, "episode/metadata", "TextDocument:text")
    assert '"hole_size"' in text and "| task | usb |" in text and "correction 8" in text


def test_overwrite_is_refused(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "episode.rrd"
    out.write_bytes(b"keep me")
    with pytest.raises(ViewError, match="exists already, not overwriting") as info:
        record_episode(make_episode(), out)
    assert isinstance(info.value, ShieldDataError)
    assert out.read_bytes() == b"keep me"
    assert [p.name for p in tmp_path.iterdir()] == ["episode.rrd"]


def test_missing_optional_metadata_still_records(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "sub" / "bare.rrd"
    record_episode(make_episode(meta={}, action_dim=3), out)
    chunks = read_chunks(out)
    assert {"plots/action/a0", "plots/action/a1", "plots/action/a2", "world/tcp", "episode/metadata"} <= set(
        chunks
    )
    assert "world/socket" not in chunks and "world/reset_pose" not in chunks
    assert len(scalars(chunks, "plots/wrench/force_z")[0]) == T + 1


def test_two_recordings_in_one_process_stay_apart(tmp_path: pathlib.Path) -> None:
    global_before = rr.get_global_data_recording()
    a, b = make_episode(seed=1), make_episode(seed=2)
    record_episode(a, tmp_path / "a.rrd")
    record_episode(b, tmp_path / "b.rrd", recording_name="other-app")
    assert rr.get_global_data_recording() is global_before
    ids = {RrdReader(tmp_path / n).recordings()[0].recording_id for n in ("a.rrd", "b.rrd")}
    assert len(ids) == 2
    assert RrdReader(tmp_path / "b.rrd").recordings()[0].application_id == "other-app"
    for ep, name in ((a, "a.rrd"), (b, "b.rrd")):
        _, fz = scalars(read_chunks(tmp_path / name), "plots/wrench/force_z")
        np.testing.assert_allclose(fz, ep.wrench[:, 2])


def test_zero_step_episode_records(tmp_path: pathlib.Path) -> None:
    out = tmp_path / "empty.rrd"
    record_episode(make_episode(steps=0), out)
    chunks = read_chunks(out)
    assert len(scalars(chunks, "plots/wrench/force_z")[0]) == 1
    assert "plots/correction" not in chunks


def test_malformed_socket_pose_leaves_no_file(tmp_path: pathlib.Path) -> None:
    ep = make_episode()
    ep.meta["socket_pose"] = [0.0, 0.0, 0.0]
    with pytest.raises(ViewError, match="socket_pose"):
        record_episode(ep, tmp_path / "bad.rrd")
    assert list(tmp_path.iterdir()) == []


def test_mismatched_arrays_are_a_view_error(tmp_path: pathlib.Path) -> None:
    ep = make_episode()
    ep.wrench = ep.wrench[:-1]
    with pytest.raises(ViewError, match="wrench"):
        record_episode(ep, tmp_path / "bad.rrd")
    assert list(tmp_path.iterdir()) == []


def test_viewer_that_cannot_start_leaves_no_file(
    tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    empty = tmp_path / "bin"
    empty.mkdir()
    monkeypatch.setenv("PATH", str(empty))  # no `rerun` executable to spawn
    with pytest.raises(ViewError, match="cannot spawn"):
        record_episode(make_episode(), tmp_path / "live.rrd", spawn=True)
    assert [p.name for p in tmp_path.iterdir()] == ["bin"]


def test_nothing_to_do_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="out"):
        record_episode(make_episode(), None)


def test_disabled_rerun_is_a_view_error(tmp_path: pathlib.Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RERUN", "off")
    with pytest.raises(ViewError, match="disabled"):
        record_episode(make_episode(), tmp_path / "off.rrd")
    assert list(tmp_path.iterdir()) == []


def test_camera_frames_are_recorded_per_state(tmp_path):
    import rerun.chunk as rc

    from shield_data.logs import list_episode_logs, read_episode
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.viz import record_episode

    env = InsertionEnv("nist-usb")
    collect(env, make_scripted_policy("spiral", env.spec_task), episodes=1, seed=2, out_dir=tmp_path / "logs")
    ep = read_episode(list_episode_logs(tmp_path / "logs")[0])
    rng = np.random.default_rng(0)
    ep.images = {"wrist": rng.integers(0, 255, (ep.num_steps + 1, 32, 40, 3), dtype=np.uint8)}
    out = record_episode(ep, tmp_path / "cam.rrd")
    rows = sum(ch.to_record_batch().num_rows for ch in rc.RrdReader(str(out)).stream()
               if str(ch.entity_path) == "/cameras/wrist")
    assert rows == ep.num_steps + 1
