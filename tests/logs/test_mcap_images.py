"""Camera frames in episode logs: lossless PNG CompressedImage round trips, CDR bytes, rerun, recovery."""

from __future__ import annotations

import collections
import io
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory

from shield_data.errors import LogError
from shield_data.logs import EpisodeReader, EpisodeWriter, IncompleteLogError, messages, read_episode
from shield_data.schema import ACTION_NAMES_XYZRZ, ActionSource

DT = 50_000_000


def frames(n: int, h: int = 24, w: int = 32, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def write(path: Path, imgs: np.ndarray, *, steps: int | None = None, skip_image: int | None = None,
          chunk_size: int = 256 * 1024) -> Path:
    T = len(imgs) - 1 if steps is None else steps
    log = EpisodeWriter(path, meta_start={"task": "peg"}, chunk_size=chunk_size)
    for k in range(T + 1):
        log.write_state(k * DT, np.zeros(6), [0, 0, 0, 1, 0, 0, 0], np.zeros(6), np.zeros(6))
        if k != skip_image:
            log.write_image(k * DT, imgs[k])
        if k < T:
            log.write_step(k * DT, np.zeros(4), ACTION_NAMES_XYZRZ, np.zeros(6), ActionSource.AGENT)
            log.write_label((k + 1) * DT, 0.0, False, False)
    log.finish({"success": False})
    return path


def test_round_trip_is_lossless(tmp_path: Path) -> None:
    imgs = frames(9)
    ep = read_episode(write(tmp_path / "e.mcap", imgs))
    assert list(ep.images) == ["wrist"]
    assert ep.images["wrist"].dtype == np.uint8 and ep.images["wrist"].shape == (9, 24, 32, 3)
    np.testing.assert_array_equal(ep.images["wrist"], imgs)


def test_topic_schema_and_cdr_bytes_match_mcap_ros2(tmp_path: Path) -> None:
    path = write(tmp_path / "e.mcap", frames(3))
    enc = serialize_dynamic(messages.COMPRESSED_IMAGE, messages.MSGDEFS[messages.COMPRESSED_IMAGE])
    n = 0
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for schema, _channel, message, decoded in reader.iter_decoded_messages(topics=[messages.TOPIC_WRIST_IMAGE]):
            assert schema.name == "sensor_msgs/msg/CompressedImage"
            assert decoded.format == "png" and decoded.header.frame_id == "wrist_camera"
            assert decoded.header.stamp.sec * 10**9 + decoded.header.stamp.nanosec == message.log_time
            assert enc[messages.COMPRESSED_IMAGE](decoded) == message.data
            n += 1
    assert n == 3
    assert messages.TOPIC_WRIST_IMAGE == "/wrist_camera/image/compressed"


def test_rerun_reads_the_frames_as_encoded_images(tmp_path: Path) -> None:
    rc = pytest.importorskip("rerun.chunk")
    from PIL import Image

    imgs = frames(4)
    path = write(tmp_path / "e.mcap", imgs)
    blobs = []
    columns: dict[str, set[str]] = collections.defaultdict(set)
    for chunk in rc.McapReader(str(path)).stream():
        rb = chunk.to_record_batch()
        columns[str(chunk.entity_path)].update(rb.schema.names)
        if str(chunk.entity_path) == messages.TOPIC_WRIST_IMAGE and "EncodedImage:blob" in rb.schema.names:
            blobs.extend(row[0] for row in rb.column("EncodedImage:blob").to_pylist() if row)
    assert "EncodedImage:blob" in columns[messages.TOPIC_WRIST_IMAGE]
    decoded = [np.asarray(Image.open(io.BytesIO(bytes(b))).convert("RGB")) for b in blobs]
    np.testing.assert_array_equal(np.stack(decoded), imgs)


def test_logs_without_frames_have_no_image_channel(tmp_path: Path) -> None:
    path = tmp_path / "e.mcap"
    with EpisodeWriter(path, meta_start={}) as log:
        log.write_state(0, np.zeros(6), [0, 0, 0, 1, 0, 0, 0], np.zeros(6), np.zeros(6))
    reader = EpisodeReader(path)
    assert reader.read().images == {}
    assert reader.topics == messages.TOPIC_SCHEMAS  # no image channel, no image schema


def test_writer_rejects_bad_frames(tmp_path: Path) -> None:
    with EpisodeWriter(tmp_path / "e.mcap", meta_start={}) as log:
        with pytest.raises(ValueError, match="uint8"):
            log.write_image(0, np.zeros((8, 8, 3), np.float32))
        with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
            log.write_image(0, np.zeros((8, 8), np.uint8))
        log.write_image(0, np.zeros((8, 8, 3), np.uint8))
        with pytest.raises(ValueError, match="differs from the first"):
            log.write_image(1, np.zeros((8, 9, 3), np.uint8))
        with pytest.raises(ValueError, match="camera name"):
            log.write_image(1, np.zeros((8, 8, 3), np.uint8), camera="a/b")


def test_a_missing_frame_in_a_complete_log_is_an_error(tmp_path: Path) -> None:
    path = write(tmp_path / "e.mcap", frames(6), skip_image=3)
    with pytest.raises(LogError, match=messages.TOPIC_WRIST_IMAGE):
        read_episode(path)


def test_killed_writer_recovers_whole_steps_with_their_frames(tmp_path: Path) -> None:
    imgs = frames(60, 16, 16)
    path = write(tmp_path / "e.mcap", imgs, chunk_size=4096)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])  # a killed writer: whole chunks so far, no footer
    with pytest.raises(IncompleteLogError):
        read_episode(path)
    ep = read_episode(path, allow_incomplete=True)
    assert not ep.complete and 0 < ep.num_steps < 59
    np.testing.assert_array_equal(ep.images["wrist"], imgs[: ep.num_steps + 1])
