"""The MCAP episode log writer: a new file per episode, chunks flushed as they fill, abort metadata."""

from __future__ import annotations

import json
import struct
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter

from shield_data import schema as S
from shield_data.errors import LogError, LogExistsError
from shield_data.geometry import rotvec_to_quat
from shield_data.logs.cdr import BOOL, CDR_LE, FLOAT32, cdr_struct, encode_string, stamped_struct
from shield_data.logs.images import encode_png
from shield_data.logs.messages import COMPRESSED_IMAGE, MSGDEFS, TOPIC_SCHEMAS, camera_topic
from shield_data.logs.sinks import check_time, vector
from shield_data.schema import ActionSource

__all__ = ["EpisodeWriter"]


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _encode_meta(meta: Mapping[str, Any], name: str) -> dict[str, str]:
    """MCAP metadata is str -> str: JSON-encode each value. Raises ValueError naming the bad key."""
    if not isinstance(meta, Mapping):
        raise TypeError(f"{name} must be a mapping, got {type(meta).__name__}")
    out: dict[str, str] = {}
    for key, value in meta.items():
        if not isinstance(key, str):
            raise TypeError(f"{name} key {key!r} is not a str")
        try:
            out[key] = json.dumps(value, default=_json_default)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name}[{key!r}]={value!r} is not JSON serialisable: {exc}") from None
    return out


def _compression() -> CompressionType:
    """zstd if installed, else lz4, else none (the mcap writer needs the codec's module)."""
    try:
        import zstandard  # noqa: F401

        return CompressionType.ZSTD
    except ImportError:
        pass
    try:
        import lz4.frame  # noqa: F401

        return CompressionType.LZ4
    except ImportError:
        return CompressionType.NONE


class _FlushOnWrite:
    """File proxy that flushes after each write. The mcap writer buffers messages in a chunk and writes
    only whole records (a finished chunk and its indexes, a metadata record), so every finished chunk
    reaches the OS at once and a killed writer loses at most the chunk in progress."""

    def __init__(self, fh: IO[bytes]) -> None:
        self._fh = fh

    def write(self, data: bytes) -> int:
        n = self._fh.write(data)
        if data:
            self._fh.flush()
        return n

    def tell(self) -> int:
        return self._fh.tell()

    def flush(self) -> None:
        self._fh.flush()


class EpisodeWriter:
    """Writes one episode to one new MCAP file: the MCAP :class:`~shield_data.logs.sinks.EpisodeSink`.

    Usage::

        with EpisodeWriter(path, meta_start={"task": "peg", "seed": 3}) as log:
            log.write_state(t[0], pose_rel, pose_abs, vel, wrench)
            for k in range(T):
                log.write_step(t[k], action, ACTION_NAMES_XYZRZ, cmd_twist, ActionSource.AGENT)
                log.write_label(t[k + 1], reward, terminated, truncated)
                log.write_state(t[k + 1], ...)
            log.finish({"success": True})

    Leaving the ``with`` block finishes the file (``finish({})`` if not called); leaving it by an
    exception finishes it with end metadata ``{"aborted": true, "error": "..."}``.

    Args:
        path: the file to create; an existing file is never overwritten (:class:`LogExistsError`).
        meta_start: JSON-able episode metadata known at the start (task, seed, policy, reset pose, ...).
        chunk_size: bytes of messages per MCAP chunk; a finished chunk is flushed to the OS at once.
        start_time_ns: stamp of the start message on ``/episode`` (use the first state's time).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        meta_start: Mapping[str, Any],
        chunk_size: int = 256 * 1024,
        start_time_ns: int = 0,
    ) -> None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size <= 0:
            raise ValueError(f"chunk_size={chunk_size!r} must be a positive int (bytes)")
        self.path = Path(path)
        meta = {**meta_start, "log_format_version": S.LOG_FORMAT_VERSION}
        encoded = _encode_meta(meta, "meta_start")
        start_json = json.dumps({"event": "start", "meta": meta}, default=_json_default)
        t0 = check_time(start_time_ns)
        try:
            self._fh: IO[bytes] = open(self.path, "xb")  # noqa: SIM115 -- closed by finish()
        except FileExistsError:
            raise LogExistsError(self.path) from None
        try:
            self._start(chunk_size, t0, encoded, start_json)
        except BaseException:
            self._fh.close()
            self.path.unlink()  # we created it a moment ago; a header-only stub helps no one
            raise

    def _start(self, chunk_size: int, t0: int, encoded: dict[str, str], start_json: str) -> None:
        self._finished = False
        self._last_t = t0
        # Chunk CRCs cover the messages; the data section CRC (off by default in mcap) covers the metadata
        # records too, so the reader can tell a flipped bit anywhere before the summary.
        self._writer = McapWriter(_FlushOnWrite(self._fh), chunk_size=chunk_size, compression=_compression(),
                                  enable_crcs=True, enable_data_crcs=True)
        self._writer.start(
            profile=Profile.ROS2, library=f"shield-data log v{S.LOG_FORMAT_VERSION}; {LIBRARY_IDENTIFIER}"
        )
        schema_ids = {
            name: self._writer.register_schema(name, SchemaEncoding.ROS2, text.encode())
            for name, text in MSGDEFS.items()
        }
        self._ch = {
            topic: self._writer.register_channel(topic, MessageEncoding.CDR, schema_ids[name])
            for topic, name in TOPIC_SCHEMAS.items()
        }
        self._pose_reset = stamped_struct(S.FRAME_RESET, 7)
        self._pose_base = stamped_struct(S.FRAME_BASE, 7)
        self._twist_reset = stamped_struct(S.FRAME_RESET, 6)
        self._wrench_ft = stamped_struct(S.FRAME_FT, 6)
        self._action_structs: dict[tuple[int, int], struct.Struct] = {}
        self._schema_ids = schema_ids
        self._image_structs: dict[str, tuple[struct.Struct, bytes]] = {}
        self._image_shape: dict[str, tuple[int, ...]] = {}
        self._writer.add_metadata(S.METADATA_START, encoded)
        self._add(S.TOPIC_EPISODE, t0, encode_string(start_json))

    # ---- context manager
    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if self._finished:
            return
        if exc is None:
            self.finish({})
        else:
            self.finish({"aborted": True, "error": f"{exc_type.__name__ if exc_type else 'Error'}: {exc}"})

    @property
    def finished(self) -> bool:
        return self._finished

    # ---- messages
    def _add(self, topic: str, t: int, data: bytes) -> None:
        self._writer.add_message(self._ch[topic], log_time=t, data=data, publish_time=t)
        self._last_t = max(self._last_t, t)

    def _stamped(self, topic: str, layout: tuple[struct.Struct, bytes], t: int, values: list[float]) -> None:
        st, frame = layout
        sec, nsec = divmod(t, 1_000_000_000)
        self._add(topic, t, CDR_LE + st.pack(sec, nsec, len(frame) + 1, frame, *values))

    def _check_open(self) -> None:
        if self._finished:
            raise LogError(self.path, "writer is finished; no more messages can be written")

    def write_state(self, t_ns: int, pose_rel6: Any, pose_abs7: Any, velocity6: Any, wrench6: Any) -> None:
        """Write the state at ``t_ns`` on the four state topics.

        Args:
            t_ns: integer nanoseconds.
            pose_rel6: TCP pose in the reset frame: position (m) and rotation vector (rad).
            pose_abs7: TCP pose in the base frame: position (m) and quaternion ``(w, x, y, z)``.
            velocity6: TCP twist in the reset frame (m/s, rad/s).
            wrench6: wrist force (N) and torque (N*m) in the ft frame.
        """
        self._check_open()
        t = check_time(t_ns)
        rel = vector(pose_rel6, 6, "pose_rel6")
        ab = vector(pose_abs7, 7, "pose_abs7")
        vel = vector(velocity6, 6, "velocity6")
        wr = vector(wrench6, 6, "wrench6")
        qw, qx, qy, qz = rotvec_to_quat(rel[3:])
        self._stamped(S.TOPIC_POSE_REL, self._pose_reset, t, [*rel[:3], qx, qy, qz, qw])
        self._stamped(S.TOPIC_POSE, self._pose_base, t, [*ab[:3], ab[4], ab[5], ab[6], ab[3]])
        self._stamped(S.TOPIC_TWIST, self._twist_reset, t, vel)
        self._stamped(S.TOPIC_WRENCH, self._wrench_ft, t, wr)

    def write_step(
        self,
        t_ns: int,
        action: Any,
        action_names: Sequence[str],
        cmd_twist6: Any,
        source: ActionSource | str | int,
    ) -> None:
        """Write the action applied at ``t_ns``.

        Args:
            t_ns: integer nanoseconds, the stamp of the state the action was chosen in.
            action: (A,) normalised action, stored as float32.
            action_names: A names, stored comma-joined as the array's dimension label.
            cmd_twist6: commanded TCP twist in SI units, reset frame.
            source: who produced the action.
        """
        self._check_open()
        t = check_time(t_ns)
        act = np.asarray(action, dtype=np.float32).reshape(-1)
        if len(action_names) != act.size:
            raise ValueError(
                f"action has {act.size} values but action_names has {len(action_names)}: {list(action_names)}"
            )
        if any("," in n for n in action_names):
            raise ValueError(f"action_names must not contain ',': {list(action_names)}")
        cmd = vector(cmd_twist6, 6, "cmd_twist6")
        src = source if isinstance(source, ActionSource) else ActionSource.parse(source)
        label = ",".join(action_names).encode()
        key = (len(label), act.size)
        st = self._action_structs.get(key)
        if st is None:
            # layout.dim[1]{label, size, stride}, layout.data_offset, data[]
            st = self._action_structs[key] = cdr_struct("I", len(label), "I", "I", "I", "I", f"{act.size}f")
        n = act.size
        self._add(S.TOPIC_ACTION, t, CDR_LE + st.pack(1, len(label) + 1, label, n, n, 0, n, *act.tolist()))
        self._stamped(S.TOPIC_CMD_TWIST, self._twist_reset, t, cmd)
        self._add(S.TOPIC_SOURCE, t, encode_string(src.label))

    def write_image(self, t_ns: int, rgb: Any, camera: str = "wrist") -> None:
        """Write one camera frame, stamped like the state it belongs to, as a lossless PNG
        ``sensor_msgs/msg/CompressedImage`` on :func:`camera_topic` (``/wrist_camera/image/compressed``).

        Args:
            t_ns: integer nanoseconds (the stamp of the state the frame was taken at).
            rgb: uint8 (H, W, 3) RGB frame; every frame of a camera must have the same shape.
            camera: camera name; the frame id is ``<camera>_camera``.
        """
        self._check_open()
        t = check_time(t_ns)
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"camera {camera!r}: frame must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        topic = camera_topic(camera)
        if topic not in self._ch:
            if COMPRESSED_IMAGE not in self._schema_ids:
                self._schema_ids[COMPRESSED_IMAGE] = self._writer.register_schema(
                    COMPRESSED_IMAGE, SchemaEncoding.ROS2, MSGDEFS[COMPRESSED_IMAGE].encode())
            self._ch[topic] = self._writer.register_channel(
                topic, MessageEncoding.CDR, self._schema_ids[COMPRESSED_IMAGE])
            self._image_shape[topic] = img.shape
            frame = f"{camera}_camera".encode()
            # header{stamp{sec, nanosec}, frame_id}, format, data[] length; the PNG bytes follow
            self._image_structs[topic] = (cdr_struct("i", "I", len(frame), len(b"png"), "I"), frame)
        elif img.shape != self._image_shape[topic]:
            raise ValueError(f"camera {camera!r}: frame shape {img.shape} differs from the first "
                             f"frame's {self._image_shape[topic]}")
        png = encode_png(img)
        sec, nsec = divmod(t, 1_000_000_000)
        st, frame = self._image_structs[topic]
        head = st.pack(sec, nsec, len(frame) + 1, frame, 4, b"png", len(png))
        self._add(topic, t, CDR_LE + head + png)

    def write_label(self, t_ns: int, reward: float, terminated: bool, truncated: bool) -> None:
        """Write the labels of the transition that ends at ``t_ns`` (the next state's stamp)."""
        self._check_open()
        t = check_time(t_ns)
        self._add(S.TOPIC_REWARD, t, CDR_LE + FLOAT32.pack(float(reward)))
        self._add(S.TOPIC_TERMINATED, t, CDR_LE + BOOL.pack(bool(terminated)))
        self._add(S.TOPIC_TRUNCATED, t, CDR_LE + BOOL.pack(bool(truncated)))

    def finish(self, meta_end: Mapping[str, Any] | None = None) -> None:
        """Write the end metadata and the footer, and close the file. Idempotent: later calls do nothing.

        Args:
            meta_end: JSON-able metadata known at the end (success, counts, ...); merged over the start
                metadata by the reader.
        """
        if self._finished:
            return
        meta = dict(meta_end or {})
        encoded = _encode_meta(meta, "meta_end")
        end_json = json.dumps({"event": "end", "meta": meta}, default=_json_default)
        self._finished = True
        try:
            self._add(S.TOPIC_EPISODE, self._last_t, encode_string(end_json))
            # The last steps reach the file before the end metadata does: a kill inside finish() never
            # leaves a log whose end metadata describes steps that are missing.
            self._writer.flush()
            self._writer.add_metadata(S.METADATA_END, encoded)
            self._writer.finish()
        finally:
            self._fh.close()
