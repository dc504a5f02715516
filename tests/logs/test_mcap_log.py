"""Round trips, crash recovery and third-party readability of MCAP episode logs, on real files."""

from __future__ import annotations

import collections
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from log_factory import DT_NS, assert_prefix, make_data, write_episode
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from shield_data import geometry
from shield_data import schema as S
from shield_data.errors import LogError, LogExistsError
from shield_data.logs import (
    EpisodeReader,
    EpisodeWriter,
    IncompleteLogError,
    list_episode_logs,
    messages,
    read_episode,
)
from shield_data.schema import ActionSource

NAMES = S.ACTION_NAMES_XYZRZ


@pytest.fixture
def data() -> dict[str, np.ndarray]:
    return make_data(40)


@pytest.fixture
def log_path(tmp_path: Path, data: dict[str, np.ndarray]) -> Path:
    # small chunks so crash tests cut across several chunks
    return write_episode(tmp_path / "ep.mcap", data, chunk_size=2048)


# ------------------------------------------------------------------------------------------ round trip
def test_round_trip(log_path: Path, data: dict[str, np.ndarray]) -> None:
    reader = EpisodeReader(log_path)
    ep = reader.read()
    assert ep.complete and reader.complete
    assert_prefix(ep, data, 40)
    assert ep.action.dtype == np.float32 and ep.source.dtype == np.int8 and ep.t_ns.dtype == np.int64
    assert reader.action_names == NAMES
    assert ep.meta == {
        "task": "peg",
        "seed": 7,
        "eps": 0.25,
        "log_format_version": "1",
        "success": True,
        "steps": 40,
    }
    assert reader.topics == messages.TOPIC_SCHEMAS


def test_zero_step_episode(tmp_path: Path) -> None:
    d = make_data(0)
    ep = read_episode(write_episode(tmp_path / "e.mcap", d))
    assert ep.num_steps == 0 and ep.action.shape == (0, 0)  # no /action message: width unknown
    ep.action = d["action"]
    assert_prefix(ep, d, 0)


def test_rotvec_quat_round_trip() -> None:
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(500, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.r_[0.0, 1e-12, 1e-6, rng.uniform(0, 2 * np.pi - 1e-3, size=497)]
    rotvecs = axes * angles[:, None]
    quats = np.array([geometry.rotvec_to_quat(r) for r in rotvecs])
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(geometry.quat_to_rotvec(quats), rotvecs, rtol=0, atol=1e-9)


def test_cdr_bytes_match_mcap_ros2_encoder(tmp_path: Path) -> None:
    """The hand-packed CDR equals mcap_ros2's generic encoder for every topic."""
    d = make_data(3)
    path = write_episode(tmp_path / "e.mcap", d)
    encoders = {name: serialize_dynamic(name, text)[name] for name, text in messages.MSGDEFS.items()}
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        seen = set()
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert encoders[schema.name](decoded) == message.data, channel.topic
            seen.add(channel.topic)
    assert seen == set(messages.TOPIC_SCHEMAS)


def test_write_200_steps_is_fast(tmp_path: Path) -> None:
    d = make_data(200)
    best = min(_timed(lambda i=i: write_episode(tmp_path / f"e{i}.mcap", d)) for i in range(3))
    assert best < 0.05, f"writing 200 steps took {best * 1e3:.1f} ms"


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


# ------------------------------------------------------------------------------------------- writer
def test_refuses_to_overwrite(log_path: Path) -> None:
    before = log_path.read_bytes()
    with pytest.raises(LogExistsError, match="exists already, not overwriting"):
        EpisodeWriter(log_path, meta_start={})
    assert log_path.read_bytes() == before


def test_exception_in_block_finishes_aborted(tmp_path: Path, data: dict[str, np.ndarray]) -> None:
    path = tmp_path / "aborted.mcap"
    with (
        pytest.raises(RuntimeError, match="diverged"),
        EpisodeWriter(path, meta_start={"task": "peg"}) as log,
    ):
        d = data
        log.write_state(d["t_ns"][0], d["pose_rel"][0], d["pose_abs"][0], d["velocity"][0], d["wrench"][0])
        for k in range(3):
            log.write_step(d["t_ns"][k], d["action"][k], NAMES, d["cmd"][k], ActionSource(d["source"][k]))
            log.write_label(d["t_ns"][k + 1], d["reward"][k], d["terminated"][k], d["truncated"][k])
            j = k + 1
            log.write_state(
                d["t_ns"][j], d["pose_rel"][j], d["pose_abs"][j], d["velocity"][j], d["wrench"][j]
            )
        log.write_step(d["t_ns"][3], d["action"][3], NAMES, d["cmd"][3], "demo")  # a half step
        raise RuntimeError("physics diverged")
    reader = EpisodeReader(path)
    ep = reader.read()
    assert reader.complete and ep.meta["aborted"] is True
    assert ep.meta["error"] == "RuntimeError: physics diverged"
    assert_prefix(ep, data, 3)  # the half step is dropped


def test_writer_rejects_bad_input(tmp_path: Path) -> None:
    with EpisodeWriter(tmp_path / "e.mcap", meta_start={}) as log:
        with pytest.raises(ValueError, match="pose_rel6 must have shape"):
            log.write_state(0, np.zeros(5), np.zeros(7), np.zeros(6), np.zeros(6))
        with pytest.raises(ValueError, match="t_ns"):
            log.write_label(0.5, 0.0, False, False)
        with pytest.raises(ValueError, match="action_names"):
            log.write_step(0, np.zeros(4), ["a", "b"], np.zeros(6), ActionSource.AGENT)
        log.finish()
        log.finish()  # idempotent
        with pytest.raises(LogError, match="finished"):
            log.write_label(0, 0.0, False, False)
    with pytest.raises(ValueError, match="meta_start"):
        EpisodeWriter(tmp_path / "bad.mcap", meta_start={"x": object()})
    assert not (tmp_path / "bad.mcap").exists()


# --------------------------------------------------------------------------------------- crash recovery
def test_truncated_files_recover_a_consistent_prefix(
    tmp_path: Path, log_path: Path, data: dict[str, np.ndarray]
) -> None:
    blob = log_path.read_bytes()
    size = len(blob)
    offsets = sorted(
        {8, 20, 200, size // 5, size // 3, size // 2, 2 * size // 3, 9 * size // 10, size - 40, size - 1}
    )
    recovered = []
    for off in offsets:
        cut = tmp_path / f"cut{off}.mcap"
        cut.write_bytes(blob[:off])
        with pytest.raises(IncompleteLogError, match=r"incomplete log \(no footer\)"):
            read_episode(cut)
        try:
            ep = read_episode(cut, allow_incomplete=True)
        except IncompleteLogError as exc:  # cut before the first whole state
            assert "no whole state readable" in str(exc)
            recovered.append(-1)
            continue
        assert not ep.complete
        assert ep.meta["task"] == "peg"  # start metadata precedes every chunk
        assert_prefix(ep, data, ep.num_steps)
        recovered.append(ep.num_steps)
    assert recovered == sorted(recovered)  # longer files never recover less
    assert recovered[-1] == 40  # only the footer was lost
    assert len(set(recovered)) >= 4  # several chunks: cuts land in different places


def test_end_metadata_follows_every_step(tmp_path: Path, log_path: Path, data: dict[str, np.ndarray]) -> None:
    """A kill inside finish() right after the end metadata is written still leaves every step before it."""
    import struct

    blob = log_path.read_bytes()
    name = S.METADATA_END.encode()
    # a Metadata record: opcode 0x0C, u64 record length, u32 name length, name, ...
    at = blob.find(struct.pack("<I", len(name)) + name)
    assert at > 0 and blob[at - 9] == 0x0C, "no end metadata record"
    end_at = at - 9 + 9 + struct.unpack_from("<Q", blob, at - 8)[0]
    assert end_at < len(blob) - 40  # the footer (summary, magic) comes after it
    cut = tmp_path / "cut_after_end_meta.mcap"
    cut.write_bytes(blob[:end_at])
    ep = read_episode(cut, allow_incomplete=True)
    assert not ep.complete and ep.meta["success"] is True
    assert_prefix(ep, data, 40)


def test_killed_writer_leaves_a_readable_prefix(tmp_path: Path) -> None:
    """A real ``kill -9`` mid-episode: finished chunks are on disk, the chunk in progress is lost."""
    path = tmp_path / "killed.mcap"
    script = f"""
import os, signal, numpy as np
from shield_data.logs import EpisodeWriter
from shield_data.schema import ActionSource
z = np.zeros(6); q = np.array([0, 0, 0, 1.0, 0, 0, 0])
log = EpisodeWriter({str(path)!r}, meta_start={{"task": "peg"}}, chunk_size=4096)
for k in range(300):
    log.write_state(k * {DT_NS}, z + k, q, z, z)
    log.write_step(k * {DT_NS}, np.zeros(4, np.float32), ["vx", "vy", "vz", "wz"], z, ActionSource.AGENT)
    log.write_label((k + 1) * {DT_NS}, 0.0, False, False)
os.kill(os.getpid(), signal.SIGKILL)
"""
    proc = subprocess.run([sys.executable, "-c", script], env={**os.environ}, timeout=60, check=False)
    assert proc.returncode == -9
    ep = read_episode(path, allow_incomplete=True)
    assert not ep.complete and 100 < ep.num_steps < 300
    np.testing.assert_array_equal(ep.pose_rel[:, 0], np.arange(ep.num_steps + 1))
    with pytest.raises(IncompleteLogError, match=f"{ep.num_steps} steps readable"):
        read_episode(path)


# -------------------------------------------------------------------------------------- bad files
def test_garbage_and_missing_files(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(LogError, match=r"not an MCAP file \(bad magic\)"):
        read_episode(garbage)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="not an MCAP"):
        read_episode(empty)
    with pytest.raises(LogError, match="no such file"):
        read_episode(tmp_path / "nope.mcap")


def _copy_without(src: Path, dst: Path, topic: str) -> None:
    """Rewrite ``src`` with the plain mcap writer, leaving out one topic's channel."""
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        writer = McapWriter(out)
        writer.start(profile="ros2")
        schema_ids = {
            s.id: writer.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()
        }
        channel_ids = {
            c.id: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
            for c in summary.channels.values()
            if c.topic != topic
        }
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        for _, channel, message in reader.iter_messages():
            if channel.id in channel_ids:
                writer.add_message(
                    channel_ids[channel.id], message.log_time, message.data, message.publish_time
                )
        writer.finish()


def test_missing_topic_is_named(tmp_path: Path, log_path: Path) -> None:
    dst = tmp_path / "no_reward.mcap"
    _copy_without(log_path, dst, S.TOPIC_REWARD)
    with pytest.raises(LogError, match="missing topic /reward; file has topics") as info:
        read_episode(dst)
    assert "/tcp/pose_rel" in str(info.value)
    # an optional topic may be absent: the absolute pose becomes NaN
    dst2 = tmp_path / "no_abs_pose.mcap"
    _copy_without(log_path, dst2, S.TOPIC_POSE)
    ep = read_episode(dst2)
    assert ep.num_steps == 40 and np.isnan(ep.pose_abs).all()


def test_misaligned_stamps_name_the_topic(tmp_path: Path, data: dict[str, np.ndarray]) -> None:
    path = tmp_path / "skew.mcap"
    d = data
    with EpisodeWriter(path, meta_start={}) as log:
        log.write_state(d["t_ns"][0], d["pose_rel"][0], d["pose_abs"][0], d["velocity"][0], d["wrench"][0])
        log.write_step(d["t_ns"][0], d["action"][0], NAMES, d["cmd"][0], "agent")
        log.write_label(d["t_ns"][1] + 1, 0.0, False, False)  # one nanosecond late
        log.write_state(d["t_ns"][1], d["pose_rel"][1], d["pose_abs"][1], d["velocity"][1], d["wrench"][1])
    with pytest.raises(LogError, match=r"topic /reward message 0 is stamped"):
        read_episode(path)


def test_list_episode_logs(tmp_path: Path, data: dict[str, np.ndarray]) -> None:
    with pytest.raises(LogError, match="no such directory"):
        list_episode_logs(tmp_path / "missing")
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(LogError, match=r"no \.mcap files"):
        list_episode_logs(tmp_path)
    for name in ("ep_0002.mcap", "ep_0000.mcap", "ep_0001.mcap"):
        write_episode(tmp_path / name, make_data(2))
    assert [p.name for p in list_episode_logs(tmp_path)] == ["ep_0000.mcap", "ep_0001.mcap", "ep_0002.mcap"]


# ------------------------------------------------------------------------------- third-party readers
def test_plain_mcap_reader_sees_standard_schemas(log_path: Path) -> None:
    with open(log_path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert reader.get_header().profile == "ros2"
        names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        encodings = {summary.schemas[c.schema_id].encoding for c in summary.channels.values()}
        counts = collections.Counter(ch.topic for _, ch, _ in reader.iter_messages())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert names[S.TOPIC_POSE_REL] == "geometry_msgs/msg/PoseStamped"
    assert names[S.TOPIC_WRENCH] == "geometry_msgs/msg/WrenchStamped"
    assert any("PoseStamped" in n for n in names.values()) and any(
        "WrenchStamped" in n for n in names.values()
    )
    assert encodings == {"ros2msg"}
    assert counts[S.TOPIC_ACTION] == 40 and counts[S.TOPIC_POSE_REL] == 41 and counts[S.TOPIC_EPISODE] == 2
    assert metadata[S.METADATA_START]["task"] == '"peg"'  # str -> str, JSON values
    assert metadata[S.METADATA_END] == {"success": "true", "steps": "40"}


def test_rerun_reads_poses(log_path: Path, data: dict[str, np.ndarray]) -> None:
    rc = pytest.importorskip("rerun.chunk")
    columns: dict[str, set[str]] = collections.defaultdict(set)
    translations = []
    for chunk in rc.McapReader(str(log_path)).stream():
        rb = chunk.to_record_batch()
        columns[str(chunk.entity_path)].update(f.name for f in rb.schema)
        if str(chunk.entity_path) == S.TOPIC_POSE_REL and "InstancePoses3D:translations" in rb.schema.names:
            for row in rb.column("InstancePoses3D:translations").to_pylist():
                if row:
                    translations.extend(row)
    pose_cols = columns[S.TOPIC_POSE_REL] | columns[S.TOPIC_POSE]
    assert any(k in " ".join(pose_cols) for k in ("Transform3D", "Pose", "translation"))
    assert {S.TOPIC_WRENCH, S.TOPIC_ACTION, S.TOPIC_EPISODE} <= set(columns)
    np.testing.assert_allclose(np.array(translations, dtype=np.float64), data["pose_rel"][:, :3], rtol=1e-6)
