"""The learner <-> actor transport on real files: published weights, report files and heartbeats."""

from __future__ import annotations

import json
import os
import time

import pytest
import torch

from shield_data.training.system.transport import (
    Heartbeat,
    ReportTail,
    ReportWriter,
    TransportError,
    WeightStore,
    read_reports,
)


def weights(value: float) -> dict[str, torch.Tensor]:
    return {"layer.weight": torch.full((3, 2), value), "layer.bias": torch.arange(3, dtype=torch.float32) + value}


# ------------------------------------------------------------------------------------------- weights
def test_poll_is_none_until_the_weights_change(tmp_path) -> None:
    path = tmp_path / "live" / "actor.safetensors"
    learner, actor = WeightStore(path), WeightStore(path)
    assert actor.poll() is None and actor.read() is None  # nothing published yet
    learner.publish(weights(1.0), version=1, learner_steps=10, control={"stop": False})
    state, meta = actor.poll()
    torch.testing.assert_close(state, weights(1.0), rtol=0, atol=0)
    assert meta["version"] == 1
    assert actor.poll() is None and actor.poll() is None  # unchanged file: nothing new
    learner.publish(weights(2.0), version=2, learner_steps=20, control={"stop": False})
    state, meta = actor.poll()
    torch.testing.assert_close(state, weights(2.0), rtol=0, atol=0)
    assert meta["version"] == 2
    assert actor.poll() is None
    assert sorted(p.name for p in path.parent.iterdir()) == ["actor.safetensors"]  # no temp file left behind


def test_metadata_round_trips(tmp_path) -> None:
    store = WeightStore(tmp_path / "w.safetensors")
    control = {"options": {"epsilon": [0.001, 0.002, 0.0, 0.1], "action_scale": 0.25}, "level": 2,
               "corrections_left": 3, "stop": False}
    store.publish(weights(0.5), version=7, learner_steps=1234, control=control)
    state, meta = WeightStore(tmp_path / "w.safetensors").read()
    assert meta == {"version": 7, "learner_steps": 1234, "control": control}
    torch.testing.assert_close(state, weights(0.5), rtol=0, atol=0)
    # the stop flag is published over the same weights and version
    store.publish_control({"stop": True})
    state, meta = store.read()
    assert meta == {"version": 7, "learner_steps": 1234, "control": {**control, "stop": True}}
    torch.testing.assert_close(state, weights(0.5), rtol=0, atol=0)


def test_publish_control_without_weights_is_a_no_op(tmp_path) -> None:
    store = WeightStore(tmp_path / "w.safetensors")
    store.publish_control({"stop": True})
    assert not (tmp_path / "w.safetensors").exists()


@pytest.mark.parametrize("damage", ["garbage", "torn", "empty_header"])
def test_a_torn_or_garbage_weight_file_names_the_path(tmp_path, damage) -> None:
    path = tmp_path / "w.safetensors"
    WeightStore(path).publish(weights(1.0), version=1, learner_steps=1, control={})
    data = path.read_bytes()
    if damage == "garbage":
        path.write_bytes(b"not a safetensors file at all, just text")
    elif damage == "torn":
        path.write_bytes(data[: len(data) // 2])
    else:
        path.write_bytes((2).to_bytes(8, "little") + b"{}")  # a valid header without the metadata
    with pytest.raises(TransportError) as err:
        WeightStore(path).poll()
    assert err.value.path == path and str(path) in str(err.value)


def test_a_reader_never_sees_a_half_written_file(tmp_path) -> None:
    """Publishing swaps the file in by rename: the inode a reader opened stays whole."""
    path = tmp_path / "w.safetensors"
    store = WeightStore(path)
    store.publish(weights(1.0), version=1, learner_steps=1, control={})
    with open(path, "rb") as fh:
        store.publish(weights(2.0), version=2, learner_steps=2, control={})
        old = fh.read()
    from safetensors.torch import load

    torch.testing.assert_close(load(old), weights(1.0), rtol=0, atol=0)


# ------------------------------------------------------------------------------------------- reports
def test_report_tail_waits_for_a_partial_last_line(tmp_path) -> None:
    path = tmp_path / "actors" / "actor_0.jsonl"
    tail = ReportTail(path)
    assert tail.read() == []  # not created yet
    writer = ReportWriter(path)
    rows = [{"index": i, "path": f"episode_{i:06d}.mcap"} for i in range(5)]
    writer.write(rows[0])
    writer.write(rows[1])
    assert tail.read() == rows[:2]
    assert tail.read() == []
    line = json.dumps(rows[2]) + "\n"
    with open(path, "a") as fh:  # a writer caught mid-line
        fh.write(line[:7])
    assert tail.read() == []
    with open(path, "a") as fh:
        fh.write(line[7:])
    writer2 = ReportWriter(path)  # a restarted actor appends to the same file
    writer2.write(rows[3])
    writer2.write(rows[4])
    assert tail.read() == rows[2:]
    writer.close()
    writer2.close()
    assert read_reports(path) == rows  # every row, in order


def test_read_reports_ignores_a_torn_last_line(tmp_path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps({"index": 0}) + "\n" + '{"index": 1, "pa')
    assert read_reports(path) == [{"index": 0}]


def test_a_corrupt_complete_report_line_is_a_transport_error(tmp_path) -> None:
    path = tmp_path / "r.jsonl"
    path.write_text(json.dumps({"index": 0}) + "\nnot json\n")
    with pytest.raises(TransportError) as err:
        ReportTail(path).read()
    assert err.value.path == path


# ---------------------------------------------------------------------------------------- heartbeats
def test_heartbeat_age(tmp_path) -> None:
    path = tmp_path / "live" / "actor_0.alive"
    assert Heartbeat.age(path) == float("inf")
    hb = Heartbeat(path, period_s=0.2)  # beats on creation
    assert 0.0 <= Heartbeat.age(path) < 1.0
    old = time.time() - 50
    os.utime(path, (old, old))
    assert 49 < Heartbeat.age(path) < 60
    hb.beat()  # within its period of the last beat: rate-limited, no touch
    assert Heartbeat.age(path) > 49
    time.sleep(0.25)
    hb.beat()
    assert Heartbeat.age(path) < 1.0
    os.utime(path, (old, old))
    hb.beat(force=True)
    assert Heartbeat.age(path) < 1.0
