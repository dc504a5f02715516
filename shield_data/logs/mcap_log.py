"""Episode logs: one episode per MCAP file, ROS 2 CDR messages with embedded ``ros2msg`` schemas.

A log holds, per control step k, the state at ``t_ns[k]`` (:data:`~shield_data.schema.STATE_TOPICS`), the
action applied at ``t_ns[k]`` (:data:`~shield_data.schema.STEP_TOPICS`) and the labels of the transition
k -> k+1 stamped ``t_ns[k+1]`` (:data:`~shield_data.schema.LABEL_TOPICS`). Episode metadata is stored twice:
as MCAP metadata records (:data:`~shield_data.schema.METADATA_START` / ``METADATA_END``, each value JSON) and
as JSON ``std_msgs/msg/String`` messages on :data:`~shield_data.schema.TOPIC_EPISODE` for viewers that show
only messages. Every message type is a standard ROS 2 type, so Foxglove, rerun and ``ros2 bag`` read the
files without our code.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import struct
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2.decoder import DecoderFactory

from shield_data import schema as S
from shield_data.episode import Episode
from shield_data.errors import LogError, LogExistsError
from shield_data.schema import ActionSource

__all__ = [
    "TOPIC_SCHEMAS",
    "TOPIC_WRIST_IMAGE",
    "EpisodeReader",
    "EpisodeWriter",
    "IncompleteLogError",
    "camera_topic",
    "list_episode_logs",
    "quat_to_rotvec",
    "read_episode",
    "rotvec_to_quat",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD_SIZE = 1 + 8 + 20  # opcode, record length, summary_start + summary_offset_start + crc
_FOOTER_OPCODE = 0x02


class IncompleteLogError(LogError):
    """The log has no footer (its writer was killed); only a prefix of its steps is readable."""

    def __init__(self, path: object, num_steps: int, why: str | None = None) -> None:
        self.num_steps = num_steps
        super().__init__(
            path,
            "incomplete log (no footer): "
            + (why or f"{num_steps} steps readable; pass allow_incomplete=True to recover them"),
        )


# ------------------------------------------------------------------------------- message definitions
def _msgdef(top: str, *deps: str) -> str:
    """Concatenate a ``ros2msg`` definition: the top-level text, then each dependency after a delimiter.

    Dependencies are named ``MSG: pkg/Type`` as rosbag2 writes them, not ``pkg/msg/Type``: rerun's ROS 2
    reflection resolves ``std_msgs/Header`` fields only against the short name (mcap_ros2 accepts both).
    """
    sep = "=" * 80
    return "\n".join([top.strip(), *(f"{sep}\n{d.strip()}" for d in deps)]) + "\n"


_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
_QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
_POSE = "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
_TWIST = "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular"
_WRENCH = "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque"
_LAYOUT = "MSG: std_msgs/MultiArrayLayout\nstd_msgs/MultiArrayDimension[] dim\nuint32 data_offset"
_DIMENSION = "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride"

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
FLOAT32_MULTI_ARRAY = "std_msgs/msg/Float32MultiArray"
STRING = "std_msgs/msg/String"
FLOAT32 = "std_msgs/msg/Float32"
BOOL = "std_msgs/msg/Bool"

MSGDEFS: dict[str, str] = {
    POSE_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose", _HEADER, _TIME, _POSE, _POINT, _QUATERNION
    ),
    TWIST_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Twist twist", _HEADER, _TIME, _TWIST, _VECTOR3
    ),
    WRENCH_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Wrench wrench", _HEADER, _TIME, _WRENCH, _VECTOR3
    ),
    FLOAT32_MULTI_ARRAY: _msgdef("std_msgs/MultiArrayLayout layout\nfloat32[] data", _LAYOUT, _DIMENSION),
    STRING: _msgdef("string data"),
    FLOAT32: _msgdef("float32 data"),
    BOOL: _msgdef("bool data"),
    COMPRESSED_IMAGE: _msgdef("std_msgs/Header header\nstring format\nuint8[] data", _HEADER, _TIME),
}
"""Complete ``ros2msg`` definitions (ROS 2 field layout, comments dropped) keyed by schema name."""

TOPIC_SCHEMAS: dict[str, str] = {
    S.TOPIC_EPISODE: STRING,
    S.TOPIC_POSE_REL: POSE_STAMPED,
    S.TOPIC_POSE: POSE_STAMPED,
    S.TOPIC_TWIST: TWIST_STAMPED,
    S.TOPIC_WRENCH: WRENCH_STAMPED,
    S.TOPIC_ACTION: FLOAT32_MULTI_ARRAY,
    S.TOPIC_CMD_TWIST: TWIST_STAMPED,
    S.TOPIC_SOURCE: STRING,
    S.TOPIC_REWARD: FLOAT32,
    S.TOPIC_TERMINATED: BOOL,
    S.TOPIC_TRUNCATED: BOOL,
}
"""The schema name of every topic an episode log has."""

TOPIC_WRIST_IMAGE = S.TOPIC_WRIST_IMAGE
"""sensor_msgs/msg/CompressedImage (PNG), frame ``wrist_camera``, one frame per state (T+1). Optional."""

_CAMERA_TOPIC_PREFIX, _CAMERA_TOPIC_SUFFIX = "/", "_camera/image/compressed"


def camera_topic(camera: str) -> str:
    """The image topic of a camera name (``wrist`` -> ``/wrist_camera/image/compressed``)."""
    if not camera or "/" in camera:
        raise ValueError(f"camera name {camera!r} must be a non-empty name without '/'")
    return f"{_CAMERA_TOPIC_PREFIX}{camera}{_CAMERA_TOPIC_SUFFIX}"


def _topic_camera(topic: str) -> str | None:
    if topic.startswith(_CAMERA_TOPIC_PREFIX) and topic.endswith(_CAMERA_TOPIC_SUFFIX):
        name = topic[len(_CAMERA_TOPIC_PREFIX):-len(_CAMERA_TOPIC_SUFFIX)]
        return name if name and "/" not in name else None
    return None


assert camera_topic("wrist") == TOPIC_WRIST_IMAGE


# ------------------------------------------------------------------------------------- image codecs
@functools.cache
def _cv2():
    """OpenCV if installed (the fast codec), else None; looked up once, not per frame."""
    try:
        import cv2
    except ImportError:
        return None
    return cv2


def _encode_png(rgb: np.ndarray) -> bytes:
    """Lossless PNG of an RGB uint8 (H, W, 3) frame: OpenCV if installed (fast), else Pillow."""
    cv2 = _cv2()
    if cv2 is not None:
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise ValueError(f"cannot PNG-encode a frame of shape {rgb.shape}")
        return buf.tobytes()
    import io

    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(rgb).save(out, format="PNG", compress_level=1)
    return out.getvalue()


def _decode_image(data: bytes) -> np.ndarray:
    """RGB uint8 (H, W, 3) of a PNG or JPEG frame."""
    cv2 = _cv2()
    if cv2 is not None:
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError("not a decodable PNG/JPEG image")
        return np.ascontiguousarray(bgr[..., ::-1])
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


# ------------------------------------------------------------------------------------- CDR encoding
# Hand-packed little-endian CDR (XCDR1): mcap_ros2's generic encoder costs ~25 us per message, these
# precompiled structs ~1 us. tests/logs check the bytes equal mcap_ros2's encoder output.
_CDR_LE = b"\x00\x01\x00\x00"  # encapsulation header: CDR little-endian, no options


def _cdr_struct(*parts: str | int) -> struct.Struct:
    """A struct for one CDR layout. Parts: ``"<n><code>"`` for n primitives, or an int for a string of
    that many UTF-8 bytes (uint32 length incl. NUL, bytes, NUL). Offsets align after the 4-byte header."""
    fmt, off = "<", 0
    for part in parts:
        if isinstance(part, int):
            count, code, tail = 1, "I", part + 1
        else:
            count, code, tail = int(part[:-1] or 1), part[-1], 0
        size = struct.calcsize(code)
        pad = -off % size
        fmt += (f"{pad}x" if pad else "") + f"{count}{code}"
        off += pad + size * count
        if tail:
            fmt += f"{tail}s"
            off += tail
    return struct.Struct(fmt)


def _stamped_struct(frame_id: str, n_float64: int) -> tuple[struct.Struct, bytes]:
    """Struct and encoded frame id for a ``std_msgs/Header`` followed by ``n_float64`` float64 fields."""
    frame = frame_id.encode()
    return _cdr_struct("i", "I", len(frame), f"{n_float64}d"), frame


def _encode_string(text: str) -> bytes:
    data = text.encode()
    return _CDR_LE + struct.pack("<I", len(data) + 1) + data + b"\0"


_FLOAT32 = struct.Struct("<f")
_BOOL = struct.Struct("<B")


# ---------------------------------------------------------------------------------------- rotations
def rotvec_to_quat(rotvec: Sequence[float]) -> tuple[float, float, float, float]:
    """Unit quaternion ``(w, x, y, z)`` of a rotation vector (axis * angle, rad).

    The sign is not canonicalised (``w < 0`` for angles above pi), so :func:`quat_to_rotvec` returns the
    same vector for every angle below 2 pi.
    """
    rx, ry, rz = (float(v) for v in rotvec)
    angle = math.hypot(rx, ry, rz)
    if angle == 0.0:
        return 1.0, 0.0, 0.0, 0.0
    k = math.sin(0.5 * angle) / angle
    return math.cos(0.5 * angle), rx * k, ry * k, rz * k


def quat_to_rotvec(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) of quaternions (..., 4) in ``(w, x, y, z)`` order; need not be unit length."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, q[..., 0])  # exact for small angles too, unlike 2*arccos(w)
    k = np.divide(angle, s, out=np.zeros_like(s), where=s > 0)
    return v * k[..., None]


# ------------------------------------------------------------------------------------------- helpers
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


def _decode_meta(meta: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in meta.items():
        try:
            out[key] = json.loads(value)
        except ValueError:  # written by another tool: keep the raw string
            out[key] = value
    return out


def _vector(value: Any, n: int, name: str) -> list[float]:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr.tolist()


def _check_time(t_ns: int) -> int:
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)) or t_ns < 0:
        raise ValueError(f"t_ns={t_ns!r} must be a non-negative integer number of nanoseconds")
    return int(t_ns)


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


# -------------------------------------------------------------------------------------------- writer
class EpisodeWriter:
    """Writes one episode to one new MCAP file.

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
        t0 = _check_time(start_time_ns)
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
        self._writer = McapWriter(_FlushOnWrite(self._fh), chunk_size=chunk_size, compression=_compression())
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
        self._pose_reset = _stamped_struct(S.FRAME_RESET, 7)
        self._pose_base = _stamped_struct(S.FRAME_BASE, 7)
        self._twist_reset = _stamped_struct(S.FRAME_RESET, 6)
        self._wrench_ft = _stamped_struct(S.FRAME_FT, 6)
        self._action_structs: dict[tuple[int, int], struct.Struct] = {}
        self._schema_ids = schema_ids
        self._image_structs: dict[str, tuple[struct.Struct, bytes]] = {}
        self._image_shape: dict[str, tuple[int, ...]] = {}
        self._writer.add_metadata(S.METADATA_START, encoded)
        self._add(S.TOPIC_EPISODE, t0, _encode_string(start_json))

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
        self._add(topic, t, _CDR_LE + st.pack(sec, nsec, len(frame) + 1, frame, *values))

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
        t = _check_time(t_ns)
        rel = _vector(pose_rel6, 6, "pose_rel6")
        ab = _vector(pose_abs7, 7, "pose_abs7")
        vel = _vector(velocity6, 6, "velocity6")
        wr = _vector(wrench6, 6, "wrench6")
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
        t = _check_time(t_ns)
        act = np.asarray(action, dtype=np.float32).reshape(-1)
        if len(action_names) != act.size:
            raise ValueError(
                f"action has {act.size} values but action_names has {len(action_names)}: {list(action_names)}"
            )
        if any("," in n for n in action_names):
            raise ValueError(f"action_names must not contain ',': {list(action_names)}")
        cmd = _vector(cmd_twist6, 6, "cmd_twist6")
        src = source if isinstance(source, ActionSource) else ActionSource.parse(source)
        label = ",".join(action_names).encode()
        key = (len(label), act.size)
        st = self._action_structs.get(key)
        if st is None:
            # layout.dim[1]{label, size, stride}, layout.data_offset, data[]
            st = self._action_structs[key] = _cdr_struct("I", len(label), "I", "I", "I", "I", f"{act.size}f")
        n = act.size
        self._add(S.TOPIC_ACTION, t, _CDR_LE + st.pack(1, len(label) + 1, label, n, n, 0, n, *act.tolist()))
        self._stamped(S.TOPIC_CMD_TWIST, self._twist_reset, t, cmd)
        self._add(S.TOPIC_SOURCE, t, _encode_string(src.label))

    def write_image(self, t_ns: int, rgb: Any, camera: str = "wrist") -> None:
        """Write one camera frame, stamped like the state it belongs to, as a lossless PNG
        ``sensor_msgs/msg/CompressedImage`` on :func:`camera_topic` (``/wrist_camera/image/compressed``).

        Args:
            t_ns: integer nanoseconds (the stamp of the state the frame was taken at).
            rgb: uint8 (H, W, 3) RGB frame; every frame of a camera must have the same shape.
            camera: camera name; the frame id is ``<camera>_camera``.
        """
        self._check_open()
        t = _check_time(t_ns)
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
            self._image_structs[topic] = (_cdr_struct("i", "I", len(frame), len(b"png"), "I"), frame)
        elif img.shape != self._image_shape[topic]:
            raise ValueError(f"camera {camera!r}: frame shape {img.shape} differs from the first "
                             f"frame's {self._image_shape[topic]}")
        png = _encode_png(img)
        sec, nsec = divmod(t, 1_000_000_000)
        st, frame = self._image_structs[topic]
        head = st.pack(sec, nsec, len(frame) + 1, frame, 4, b"png", len(png))
        self._add(topic, t, _CDR_LE + head + png)

    def write_label(self, t_ns: int, reward: float, terminated: bool, truncated: bool) -> None:
        """Write the labels of the transition that ends at ``t_ns`` (the next state's stamp)."""
        self._check_open()
        t = _check_time(t_ns)
        self._add(S.TOPIC_REWARD, t, _CDR_LE + _FLOAT32.pack(float(reward)))
        self._add(S.TOPIC_TERMINATED, t, _CDR_LE + _BOOL.pack(bool(terminated)))
        self._add(S.TOPIC_TRUNCATED, t, _CDR_LE + _BOOL.pack(bool(truncated)))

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
            self._add(S.TOPIC_EPISODE, self._last_t, _encode_string(end_json))
            # The last steps reach the file before the end metadata does: a kill inside finish() never
            # leaves a log whose end metadata describes steps that are missing.
            self._writer.flush()
            self._writer.add_metadata(S.METADATA_END, encoded)
            self._writer.finish()
        finally:
            self._fh.close()


# -------------------------------------------------------------------------------------------- reader
@dataclasses.dataclass
class _RawLog:
    """Decoded messages of the topics we read, per topic in file order, plus metadata records."""

    complete: bool
    schemas: dict[str, str]  # topic -> schema name ("" for none)
    messages: dict[str, list[tuple[int, Any]]]
    metadata: dict[str, dict[str, str]]


_READ_TOPICS = frozenset(TOPIC_SCHEMAS) - {S.TOPIC_EPISODE}


def _has_footer(fh: IO[bytes], size: int) -> bool:
    """Whether the file ends in a footer record and the closing magic (a writer that was killed does not)."""
    tail = _FOOTER_RECORD_SIZE + len(MCAP_MAGIC)
    if size < 2 * len(MCAP_MAGIC) + _FOOTER_RECORD_SIZE:
        return False
    fh.seek(size - tail)
    data = fh.read(tail)
    return (
        data.endswith(MCAP_MAGIC)
        and data[0] == _FOOTER_OPCODE
        and struct.unpack_from("<Q", data, 1)[0] == _FOOTER_RECORD_SIZE - 9
    )


class EpisodeReader:
    """Reads an episode log written by :class:`EpisodeWriter` (or any MCAP with the same topics and types).

    Construction checks the file exists and starts with the MCAP magic; :meth:`read` decodes it.

    Usage::

        reader = EpisodeReader(path)
        episode = reader.read(allow_incomplete=True)
        if not reader.complete: ...

    Raises:
        LogError: the file is missing or not an MCAP file.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise LogError(self.path, "no such file")
        with open(self.path, "rb") as fh:
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise LogError(self.path, "not an MCAP file (bad magic)")
        self._raw: _RawLog | None = None
        self._action_names: list[str] = []

    # ---- raw access
    def _load(self) -> _RawLog:
        if self._raw is None:
            with open(self.path, "rb") as fh:
                size = fh.seek(0, 2)
                if _has_footer(fh, size):
                    fh.seek(0)
                    self._raw = self._load_indexed(fh)
                else:
                    fh.seek(0)
                    self._raw = self._load_stream(fh, size)
        return self._raw

    def _decode_all(
        self, records: list[tuple[Schema | None, Channel, Message]], schemas: dict[str, str]
    ) -> dict[str, list[tuple[int, Any]]]:
        factory = DecoderFactory()
        decoders: dict[int, Callable[[bytes], Any]] = {}
        out: dict[str, list[tuple[int, Any]]] = defaultdict(list)
        for schema, channel, message in records:
            topic = channel.topic
            schemas.setdefault(topic, schema.name if schema else "")
            is_image = _topic_camera(topic) is not None
            if topic not in _READ_TOPICS and not is_image:
                continue
            decoder = decoders.get(channel.id)
            if decoder is None:
                expected = COMPRESSED_IMAGE if is_image else TOPIC_SCHEMAS[topic]
                if schema is None or schema.name != expected:
                    raise LogError(
                        self.path,
                        f"topic {topic} has schema "
                        f"{schema.name if schema else None!r}, expected {expected!r}",
                    )
                try:
                    decoder = factory.decoder_for(channel.message_encoding, schema)
                except Exception as exc:  # a bad schema text surfaces as any parser error
                    raise LogError(
                        self.path, f"topic {topic}: cannot parse schema {schema.name}: {exc}"
                    ) from exc
                if decoder is None:
                    raise LogError(
                        self.path,
                        f"topic {topic}: cannot decode message encoding "
                        f"{channel.message_encoding!r} with schema encoding {schema.encoding!r}",
                    )
                decoders[channel.id] = decoder
            try:
                out[topic].append((message.log_time, decoder(message.data)))
            except Exception as exc:  # CDR decoding fails with struct/index/unicode errors
                raise LogError(
                    self.path, f"topic {topic}: cannot decode message at t={message.log_time} ns: {exc}"
                ) from exc
        return out

    def _load_indexed(self, fh: IO[bytes]) -> _RawLog:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            schemas: dict[str, str] = {}
            if summary is not None:
                for ch in summary.channels.values():
                    sch = summary.schemas.get(ch.schema_id)
                    schemas[ch.topic] = sch.name if sch else ""
            records = list(reader.iter_messages(log_time_order=False))
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except LogError:
            raise
        except Exception as exc:  # a corrupt file fails anywhere in the mcap reader
            raise LogError(self.path, f"corrupt MCAP file: {type(exc).__name__}: {exc}") from exc
        messages = self._decode_all(records, schemas)
        return _RawLog(True, schemas, messages, metadata)

    def _load_stream(self, fh: IO[bytes], size: int) -> _RawLog:
        """Recover what a killed writer left: every whole record up to the first broken one."""
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records: list[tuple[Schema | None, Channel, Message]] = []
        metadata: dict[str, dict[str, str]] = {}
        try:
            for record in StreamReader(fh, record_size_limit=size).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    records.append((schemas.get(channel.schema_id), channel, record))
                elif isinstance(record, Metadata):
                    metadata[record.name] = dict(record.metadata)
        except Exception:  # noqa: BLE001, S110 -- a cut record fails as EOF, struct, codec or unicode error
            pass
        topics = {
            ch.topic: (schemas[ch.schema_id].name if ch.schema_id in schemas else "")
            for ch in channels.values()
        }
        messages = self._decode_all(records, topics)
        return _RawLog(False, topics, messages, metadata)

    # ---- public
    @property
    def complete(self) -> bool:
        """False when the file has no footer (its writer was killed)."""
        return self._load().complete

    @property
    def topics(self) -> dict[str, str]:
        """Topic -> schema name of every channel in the file."""
        return dict(self._load().schemas)

    @property
    def action_names(self) -> list[str]:
        """The action names from the ``/action`` dimension label (empty before :meth:`read` or if no steps)."""
        return list(self._action_names)

    def read(self, *, allow_incomplete: bool = False) -> Episode:
        """Decode and align the episode.

        Args:
            allow_incomplete: return the longest consistent prefix of whole steps of a log without a
                footer (``episode.complete`` is False) instead of raising.

        Raises:
            IncompleteLogError: the log has no footer and ``allow_incomplete`` is False.
            LogError: a required topic is missing, a topic has the wrong schema, or stamps do not align.
        """
        raw = self._load()
        start = _decode_meta(raw.metadata.get(S.METADATA_START, {}))
        end = _decode_meta(raw.metadata.get(S.METADATA_END, {}))
        meta = {**start, **end}
        version = meta.get("log_format_version")
        if version is not None and str(version) != S.LOG_FORMAT_VERSION:
            raise LogError(
                self.path, f"log_format_version={version!r}; this reader reads {S.LOG_FORMAT_VERSION!r}"
            )
        if raw.complete:
            for topic in S.REQUIRED_TOPICS:
                if topic not in raw.schemas:
                    raise LogError(self.path, f"missing topic {topic}; file has topics {sorted(raw.schemas)}")
        # An aborted or killed writer may stop mid-step: keep whole steps only.
        strict = raw.complete and not meta.get("aborted", False)
        num_steps = self._align(raw, strict=strict)
        if not raw.complete and (num_steps < 0 or not allow_incomplete):
            why = "no whole state readable, nothing to recover" if num_steps < 0 else None
            raise IncompleteLogError(self.path, max(num_steps, 0), why)
        return self._episode(raw, meta, num_steps)

    def _align(self, raw: _RawLog, *, strict: bool) -> int:
        """Number of steps T whose states t_0..t_T, steps t_0..t_{T-1} and labels t_1..t_T all line up.

        Returns -1 when not even the first state is whole. With ``strict`` any mismatch raises LogError.
        """
        ref = [t for t, _ in raw.messages.get(S.TOPIC_POSE_REL, [])]
        if strict and not ref:
            raise LogError(self.path, f"topic {S.TOPIC_POSE_REL} has no messages")
        cameras = tuple(sorted(t for t in raw.messages if _topic_camera(t) is not None))
        groups = [(S.STATE_TOPICS + cameras, ref), (S.STEP_TOPICS, ref[:-1]), (S.LABEL_TOPICS, ref[1:])]
        limit = {}
        for topics, expected in groups:
            n = len(expected)
            for topic in topics:
                if topic not in raw.messages and topic not in S.REQUIRED_TOPICS:
                    continue  # optional topic (absolute pose, commanded twist) not recorded
                stamps = [t for t, _ in raw.messages.get(topic, [])]
                k = 0
                for a, b in zip(stamps, expected):
                    if a != b:
                        break
                    k += 1
                if strict and (k != len(expected) or len(stamps) != len(expected)):
                    if k < min(len(stamps), len(expected)):
                        raise LogError(
                            self.path,
                            f"topic {topic} message {k} is stamped {stamps[k]} ns, "
                            f"expected {expected[k]} ns (aligned with {S.TOPIC_POSE_REL})",
                        )
                    raise LogError(
                        self.path,
                        f"topic {topic} has {len(stamps)} messages, expected "
                        f"{len(expected)} to align with {len(ref)} states on {S.TOPIC_POSE_REL}",
                    )
                n = min(n, k)
            limit[topics] = n
        return min(limit[S.STATE_TOPICS + cameras] - 1, limit[S.STEP_TOPICS], limit[S.LABEL_TOPICS])

    def _episode(self, raw: _RawLog, meta: dict[str, Any], T: int) -> Episode:
        m = raw.messages

        def msgs(topic: str, n: int) -> list[Any]:
            return [msg for _, msg in m.get(topic, [])[:n]]

        def xyz(v: Any) -> tuple[float, float, float]:
            return (v.x, v.y, v.z)

        poses = msgs(S.TOPIC_POSE_REL, T + 1)
        pos = np.array([xyz(p.pose.position) for p in poses], dtype=np.float64).reshape(-1, 3)
        quat = np.array(
            [(p.pose.orientation.w, *xyz(p.pose.orientation)) for p in poses], dtype=np.float64
        ).reshape(-1, 4)
        pose_rel = np.concatenate([pos, quat_to_rotvec(quat)], axis=1)
        if S.TOPIC_POSE in m:
            pose_abs = np.array(
                [
                    (*xyz(p.pose.position), p.pose.orientation.w, *xyz(p.pose.orientation))
                    for p in msgs(S.TOPIC_POSE, T + 1)
                ],
                dtype=np.float64,
            ).reshape(-1, 7)
        else:
            pose_abs = np.full((T + 1, 7), np.nan)
        velocity = np.array(
            [(*xyz(v.twist.linear), *xyz(v.twist.angular)) for v in msgs(S.TOPIC_TWIST, T + 1)],
            dtype=np.float64,
        ).reshape(-1, 6)
        wrench = np.array(
            [(*xyz(w.wrench.force), *xyz(w.wrench.torque)) for w in msgs(S.TOPIC_WRENCH, T + 1)],
            dtype=np.float64,
        ).reshape(-1, 6)

        actions = msgs(S.TOPIC_ACTION, T)
        names: list[str] = []
        if actions:
            dims = actions[0].layout.dim
            names = dims[0].label.split(",") if dims and dims[0].label else []
        width = len(actions[0].data) if actions else len(names)
        for k, a in enumerate(actions):
            if len(a.data) != width:
                raise LogError(
                    self.path,
                    f"topic {S.TOPIC_ACTION} message {k} has {len(a.data)} values, message 0 has {width}",
                )
        action = np.array([a.data for a in actions], dtype=np.float32).reshape(T, width)
        self._action_names = names

        source = np.empty(T, dtype=np.int8)
        for k, s in enumerate(msgs(S.TOPIC_SOURCE, T)):
            try:
                source[k] = ActionSource.parse(s.data).value
            except ValueError as exc:
                raise LogError(self.path, f"topic {S.TOPIC_SOURCE} message {k}: {exc}") from None
        reward = np.array([r.data for r in msgs(S.TOPIC_REWARD, T)], dtype=np.float32)
        terminated = np.array([b.data for b in msgs(S.TOPIC_TERMINATED, T)], dtype=bool)
        truncated = np.array([b.data for b in msgs(S.TOPIC_TRUNCATED, T)], dtype=bool)
        t_ns = np.array([t for t, _ in m[S.TOPIC_POSE_REL][: T + 1]], dtype=np.int64)
        images: dict[str, np.ndarray] = {}
        for topic in sorted(m):
            camera = _topic_camera(topic)
            if camera is None:
                continue
            frames = []
            for k, msg in enumerate(msgs(topic, T + 1)):
                try:
                    frames.append(_decode_image(bytes(msg.data)))
                except ValueError as exc:
                    raise LogError(self.path, f"topic {topic} message {k} ({msg.format!r}): {exc}") from None
                if frames[-1].shape != frames[0].shape:
                    raise LogError(self.path, f"topic {topic} message {k} has shape {frames[-1].shape}, "
                                              f"message 0 has {frames[0].shape}")
            images[camera] = np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)

        episode = Episode(
            meta=meta,
            t_ns=t_ns,
            pose_rel=pose_rel,
            pose_abs=pose_abs,
            velocity=velocity,
            wrench=wrench,
            action=action,
            source=source,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            complete=raw.complete,
            images=images,
        )
        episode.validate()
        return episode


def read_episode(path: str | Path, *, allow_incomplete: bool = False) -> Episode:
    """Read one episode log; see :meth:`EpisodeReader.read`."""
    return EpisodeReader(path).read(allow_incomplete=allow_incomplete)


def list_episode_logs(log_dir: str | Path) -> list[Path]:
    """The ``*.mcap`` files directly in ``log_dir``, sorted by name.

    Raises:
        LogError: the directory does not exist or holds no ``.mcap`` file.
    """
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise LogError(log_dir, "no such directory")
    files = sorted(p for p in log_dir.glob("*.mcap") if p.is_file())
    if not files:
        raise LogError(log_dir, "no .mcap files")
    return files
