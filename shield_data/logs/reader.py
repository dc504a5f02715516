"""The MCAP episode log reader: CRC-checked decoding, stamp alignment, footer-less recovery."""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import struct
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from shield_data import schema as S
from shield_data.episode import Episode
from shield_data.errors import LogError
from shield_data.geometry import quat_to_rotvec
from shield_data.logs.builder import build_episode, merge_meta
from shield_data.logs.images import decode_image
from shield_data.logs.messages import COMPRESSED_IMAGE, READ_TOPICS, TOPIC_SCHEMAS, topic_camera
from shield_data.schema import ActionSource

__all__ = ["EpisodeReader", "IncompleteLogError", "list_episode_logs", "read_episode"]

MCAP_MAGIC = b"\x89MCAP0\r\n"
_FOOTER_RECORD_SIZE = 1 + 8 + 20  # opcode, record length, summary_start + summary_offset_start + crc
_FOOTER_OPCODE = 0x02
_DATA_END_RECORD_SIZE = 1 + 8 + 4  # opcode, record length, data_section_crc
_DATA_END_OPCODE = 0x0F

CORRUPT_RECORD_KEY = "corrupt_record"
"""Metadata key of a recovered (footer-less) episode whose readable part ends at a damaged record (a chunk
that fails its CRC or does not decompress) rather than at the end of the file: the reason, so that the
cut is never silent."""


class IncompleteLogError(LogError):
    """The log has no footer (its writer was killed); only a prefix of its steps is readable."""

    def __init__(self, path: object, num_steps: int, why: str | None = None) -> None:
        self.num_steps = num_steps
        super().__init__(
            path,
            "incomplete log (no footer): "
            + (why or f"{num_steps} steps readable; pass allow_incomplete=True to recover them"),
        )


def _decode_meta(meta: Mapping[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in meta.items():
        try:
            out[key] = json.loads(value)
        except ValueError:  # written by another tool: keep the raw string (validation judges it)
            out[key] = value
    return out


@dataclasses.dataclass
class _RawLog:
    """Decoded messages of the topics we read, per topic in file order, plus metadata records."""

    complete: bool
    schemas: dict[str, str]  # topic -> schema name ("" for none)
    messages: dict[str, list[tuple[int, Any]]]
    metadata: dict[str, dict[str, str]]
    corrupt: str | None = None  # why a footer-less log's readable part ends before its end (damage)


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


def _crc32(fh: IO[bytes], start: int, stop: int) -> int:
    fh.seek(start)
    crc, left = 0, stop - start
    while left > 0:
        block = fh.read(min(left, 1 << 20))
        if not block:
            break
        crc, left = zlib.crc32(block, crc), left - len(block)
    return crc


def _file_crc_error(fh: IO[bytes], size: int) -> str | None:
    """Why a complete file fails the CRC of its data section (in the DataEnd record: every record before
    the summary, metadata records, schemas and channels included) or of its summary (in the footer), or
    None when both pass or were not computed. The chunk CRCs cover the messages only."""
    footer_at = size - len(MCAP_MAGIC) - _FOOTER_RECORD_SIZE
    fh.seek(footer_at + 9)
    summary_start, _summary_offset_start, summary_crc = struct.unpack("<QQI", fh.read(20))
    if summary_start > footer_at:
        return f"summary start {summary_start} lies beyond the footer at byte {footer_at}"
    if summary_crc != 0 and summary_start != 0:
        computed = _crc32(fh, summary_start, size - len(MCAP_MAGIC) - 4)
        if computed != summary_crc:
            return f"summary fails its CRC check (stored {summary_crc:#010x}, computed {computed:#010x})"
    data_end_at = (summary_start or footer_at) - _DATA_END_RECORD_SIZE
    if data_end_at < len(MCAP_MAGIC):
        return "no data end record before the summary"
    fh.seek(data_end_at)
    opcode, length, expected = struct.unpack("<BQI", fh.read(_DATA_END_RECORD_SIZE))
    if opcode != _DATA_END_OPCODE or length != 4:
        return "no data end record before the summary"
    if expected != 0:  # 0: the writer did not compute it (mcap's default)
        computed = _crc32(fh, 0, data_end_at)
        if computed != expected:
            return f"data section fails its CRC check (stored {expected:#010x}, computed {computed:#010x})"
    return None


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """Cyclic garbage collection paused: decoding allocates about ten objects per message, all alive until
    the episode is built, so the collector's passes over them (each costing more the more modules a
    process has loaded) find nothing to free."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


class EpisodeReader:
    """Reads an episode log written by :class:`~shield_data.logs.EpisodeWriter` (or any MCAP with the same
    topics and types).

    Construction checks the file exists and starts with the MCAP magic; :meth:`read` decodes it. Every
    chunk's CRC is checked (and, in a complete file, the data section's): a corrupt file is a
    :class:`LogError`, and a footer-less file's readable part ends at its first corrupt chunk.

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
            with _gc_paused(), open(self.path, "rb") as fh:
                size = fh.seek(0, 2)
                if _has_footer(fh, size):
                    self._raw = self._load_indexed(fh, size)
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
            is_image = topic_camera(topic) is not None
            if topic not in READ_TOPICS and not is_image:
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

    def _load_indexed(self, fh: IO[bytes], size: int) -> _RawLog:
        try:
            bad_crc = _file_crc_error(fh, size)
        except (OSError, struct.error) as exc:
            raise LogError(self.path, f"corrupt MCAP file: {type(exc).__name__}: {exc}") from exc
        if bad_crc is not None:
            raise LogError(self.path, f"corrupt MCAP file: {bad_crc}")
        fh.seek(0)
        try:
            reader = make_reader(fh, validate_crcs=True)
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
        except Exception as exc:  # a corrupt file fails anywhere in the mcap reader (CRC mismatch included)
            raise LogError(self.path, f"corrupt MCAP file: {type(exc).__name__}: {exc}") from exc
        messages = self._decode_all(records, schemas)
        return _RawLog(True, schemas, messages, metadata)

    def _load_stream(self, fh: IO[bytes], size: int) -> _RawLog:
        """Recover what a killed writer left: every whole record up to the first broken one.

        A record cut off by the end of the file is what a kill leaves; a whole chunk that fails its CRC
        (or does not decompress) is damage, and its reason is kept in :attr:`_RawLog.corrupt`.
        """
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records: list[tuple[Schema | None, Channel, Message]] = []
        metadata: dict[str, dict[str, str]] = {}
        corrupt: str | None = None
        n_chunks = 0

        def take(record: Any) -> None:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                channel = channels[record.channel_id]
                records.append((schemas.get(channel.schema_id), channel, record))
            elif isinstance(record, Metadata):
                metadata[record.name] = dict(record.metadata)

        try:
            for record in StreamReader(fh, record_size_limit=size, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as exc:  # noqa: BLE001 -- CRC mismatch, codec or struct error
                        corrupt = (f"corrupt chunk {n_chunks} (log times {record.message_start_time}.."
                                   f"{record.message_end_time} ns): {exc}")
                        break
                    n_chunks += 1
                    for r in inner:
                        take(r)
                else:
                    take(record)
        except Exception:  # noqa: BLE001, S110 -- a cut record fails as EOF, struct, codec or unicode error
            pass  # (a damaged record header reads the same as a cut one; a chunk's content has its CRC)
        topics = {
            ch.topic: (schemas[ch.schema_id].name if ch.schema_id in schemas else "")
            for ch in channels.values()
        }
        messages = self._decode_all(records, topics)
        return _RawLog(False, topics, messages, metadata, corrupt)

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
        """The action names from the ``/action`` dimension label (empty before :meth:`read`, or no steps)."""
        return list(self._action_names)

    def read(self, *, allow_incomplete: bool = False) -> Episode:
        """Decode and align the episode.

        Args:
            allow_incomplete: return the longest consistent prefix of whole steps of a log without a
                footer (``episode.complete`` is False) instead of raising. When the prefix ends at a corrupt
                record, ``episode.meta["corrupt_record"]`` says so.

        Raises:
            IncompleteLogError: the log has no footer and ``allow_incomplete`` is False.
            LogError: a chunk fails its CRC, a required topic is missing, a topic has the wrong schema,
                stamps do not align, or the metadata is invalid or disagrees with the messages.
        """
        raw = self._load()
        start = _decode_meta(raw.metadata.get(S.METADATA_START, {}))
        end = _decode_meta(raw.metadata.get(S.METADATA_END, {}))
        meta = merge_meta(start, end)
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
            if num_steps < 0:
                why = "no whole state readable, nothing to recover"
                why += f" ({raw.corrupt})" if raw.corrupt else ""
            elif raw.corrupt:
                why = (f"{num_steps} steps readable before {raw.corrupt}; "
                       f"pass allow_incomplete=True to recover them")
            else:
                why = None
            raise IncompleteLogError(self.path, max(num_steps, 0), why)
        if raw.corrupt:
            meta[CORRUPT_RECORD_KEY] = raw.corrupt
        return self._episode(raw, meta, num_steps)

    def _align(self, raw: _RawLog, *, strict: bool) -> int:
        """Number of steps T whose states t_0..t_T, steps t_0..t_{T-1} and labels t_1..t_T all line up.

        Returns -1 when not even the first state is whole. With ``strict`` any mismatch raises LogError.
        """
        ref = [t for t, _ in raw.messages.get(S.TOPIC_POSE_REL, [])]
        if strict and not ref:
            raise LogError(self.path, f"topic {S.TOPIC_POSE_REL} has no messages")
        cameras = tuple(sorted(t for t in raw.messages if topic_camera(t) is not None))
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
        """Rows of the first T steps of the decoded messages, built by :func:`build_episode`."""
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
        pose_abs = None
        if S.TOPIC_POSE in m:
            pose_abs = [(*xyz(p.pose.position), p.pose.orientation.w, *xyz(p.pose.orientation))
                        for p in msgs(S.TOPIC_POSE, T + 1)]
        actions = msgs(S.TOPIC_ACTION, T)
        names: list[str] = []
        if actions:
            dims = actions[0].layout.dim
            names = dims[0].label.split(",") if dims and dims[0].label else []
        self._action_names = names
        source = []
        for k, s in enumerate(msgs(S.TOPIC_SOURCE, T)):
            try:
                source.append(ActionSource.parse(s.data).value)
            except ValueError as exc:
                raise LogError(self.path, f"topic {S.TOPIC_SOURCE} message {k}: {exc}") from None
        images: dict[str, list[np.ndarray]] = {}
        for topic in sorted(m):
            camera = topic_camera(topic)
            if camera is None:
                continue
            frames = images[camera] = []
            for k, msg in enumerate(msgs(topic, T + 1)):
                try:
                    frames.append(decode_image(bytes(msg.data)))
                except ValueError as exc:
                    raise LogError(self.path, f"topic {topic} message {k} ({msg.format!r}): {exc}") from None
        return build_episode(
            self.path,
            meta,
            t_ns=[t for t, _ in m[S.TOPIC_POSE_REL][: T + 1]],
            pose_rel=np.concatenate([pos, quat_to_rotvec(quat)], axis=1),
            pose_abs=pose_abs,
            velocity=[(*xyz(v.twist.linear), *xyz(v.twist.angular)) for v in msgs(S.TOPIC_TWIST, T + 1)],
            wrench=[(*xyz(w.wrench.force), *xyz(w.wrench.torque)) for w in msgs(S.TOPIC_WRENCH, T + 1)],
            actions=[a.data for a in actions],
            action_names=names,
            source=source,
            reward=[r.data for r in msgs(S.TOPIC_REWARD, T)],
            terminated=[b.data for b in msgs(S.TOPIC_TERMINATED, T)],
            truncated=[b.data for b in msgs(S.TOPIC_TRUNCATED, T)],
            images=images,
            complete=raw.complete,
        )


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
