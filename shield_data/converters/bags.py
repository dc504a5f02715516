"""ROS 1 ``.bag`` files and ROS 2 bags (sqlite3 or MCAP) -> Episodes on the control clock, via a TopicMap.

The flow is: open the bag with rosbags' ``AnyReader`` (types come from the definitions the bag embeds,
else from the map's ``[types]``), resolve every mapped topic and field path against the message types
(errors list what the bag has), read each mapped topic once, cut the pose stream into episodes
(``[boundary]``), put control ticks at ``fps`` from each episode's first pose stamp to its last, and sample
every stream at the ticks with ``numpy.searchsorted`` (``hold``, ``nearest`` or ``average``).

Usage::

    episodes, report = read_bag_episodes("run.bag", load_topic_map("ur5e.toml"), fps=20)
    print(report)                       # per stream: rate, samples, method, staleness
    bag_to_logs("run.bag", "ur5e.toml", "logs/")           # one MCAP episode log per episode
    convert_bag("run.bag", "ur5e.toml", repo_id="local/real", root="datasets/real")
"""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import io
import math
import operator
import pathlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from shield_data import schema
from shield_data.converters.topic_map import (
    ActionSpec,
    AlignSpec,
    BoundarySpec,
    StreamSpec,
    TopicMap,
    TopicMapError,
    load_topic_map,
    parse_field_path,
)
from shield_data.episode import Episode
from shield_data.errors import ConfigError, LogExistsError, ShieldDataError
from shield_data.schema import ActionSource

if TYPE_CHECKING:
    from shield_data.converters.lerobot_writer import ConvertReport

__all__ = [
    "AlignmentReport",
    "BagEpisode",
    "BagError",
    "BagReadError",
    "BoundaryError",
    "EpisodeSummary",
    "FieldPathError",
    "ImageDecodeError",
    "MissingTopicError",
    "NoMessagesError",
    "StaleStreamError",
    "StreamReport",
    "TopicTypeError",
    "bag_to_logs",
    "convert_bag",
    "read_bag_episodes",
    "write_bag_logs",
]

PathLike = str | pathlib.Path
ProgressFn = Callable[[Iterator, int], Iterator]
"""Wraps the message iterator of a bag, given the number of messages it will yield (e.g. with tqdm)."""

_NS = 1_000_000_000
_NEVER = 2**63 - 1
_NUMERIC = frozenset(
    {
        "bool",
        "byte",
        "char",
        "octet",
        "int8",
        "uint8",
        "int16",
        "uint16",
        "int32",
        "uint32",
        "int64",
        "uint64",
        "float32",
        "float64",
    }
)
_STRING = frozenset({"string", "wstring"})
_IMAGE = "sensor_msgs/msg/Image"
_COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
_RAW_ENCODINGS = {
    "rgb8": (3, False),
    "bgr8": (3, True),
    "rgba8": (4, False),
    "bgra8": (4, True),
    "mono8": (1, False),
    "8UC1": (1, False),
    "8UC3": (3, True),
}

_POSE = "geometry_msgs/msg/Pose"
_TWIST = "geometry_msgs/msg/Twist"
_DEFAULT_FIELDS: dict[str, dict[str, tuple[str, ...]]] = {
    "pose": {
        "geometry_msgs/msg/PoseStamped": ("pose.position", "pose.orientation"),
        _POSE: ("position", "orientation"),
        "geometry_msgs/msg/PoseWithCovarianceStamped": ("pose.pose.position", "pose.pose.orientation"),
        "geometry_msgs/msg/TransformStamped": ("transform.translation", "transform.rotation"),
        "nav_msgs/msg/Odometry": ("pose.pose.position", "pose.pose.orientation"),
    },
    "velocity": {
        "geometry_msgs/msg/TwistStamped": ("twist.linear", "twist.angular"),
        _TWIST: ("linear", "angular"),
        "geometry_msgs/msg/TwistWithCovarianceStamped": ("twist.twist.linear", "twist.twist.angular"),
        "nav_msgs/msg/Odometry": ("twist.twist.linear", "twist.twist.angular"),
    },
    "wrench": {
        "geometry_msgs/msg/WrenchStamped": ("wrench.force", "wrench.torque"),
        "geometry_msgs/msg/Wrench": ("force", "torque"),
    },
    "action": {
        "geometry_msgs/msg/TwistStamped": ("twist.linear", "twist.angular"),
        _TWIST: ("linear", "angular"),
        "std_msgs/msg/Float64MultiArray": ("data",),
        "std_msgs/msg/Float32MultiArray": ("data",),
    },
}
"""Field paths used when a numeric stream's ``fields`` is not given, per role and message type."""
_WIDTH = {"pose": 7, "velocity": 6, "wrench": 6}


# ------------------------------------------------------------------------------------------------ errors
class BagError(ShieldDataError):
    """A bag cannot be read as episodes with the given topic map; the message names the bag."""

    def __init__(self, bag: object, why: str) -> None:
        self.bag = bag
        super().__init__(f"{bag}: {why}")


class BagReadError(BagError):
    """The path is missing, is not a bag, or the bag is corrupt or lacks a message definition."""


class MissingTopicError(BagError):
    """A mapped topic is not in the bag; the message lists the bag's topics with their types."""

    def __init__(
        self,
        bag: object,
        role: str,
        topic: str,
        available: Mapping[str, str],
        counts: Mapping[str, int] | None = None,
    ) -> None:
        self.role, self.topic, self.available = role, topic, dict(available)
        close = difflib.get_close_matches(topic, list(available), n=3, cutoff=0.6)
        hint = f" (did you mean {', '.join(close)}?)" if close else ""
        super().__init__(
            bag,
            f"{role} topic {topic!r} is not in the bag{hint}; the bag has "
            f"{len(available)} topics:{_list_topics(available, counts)}",
        )


class TopicTypeError(BagError):
    """A mapped topic has a message type the role cannot read (without ``fields``)."""

    def __init__(self, bag: object, role: str, topic: str, msgtype: str, why: str) -> None:
        self.role, self.topic, self.msgtype = role, topic, msgtype
        super().__init__(bag, f"{role} topic {topic!r} has type {msgtype}: {why}")


class FieldPathError(BagError):
    """A field path does not exist in the message type, or does not hold what the role needs."""

    def __init__(self, bag: object, role: str, topic: str, msgtype: str, path: str, why: str) -> None:
        self.role, self.topic, self.msgtype, self.path = role, topic, msgtype, path
        super().__init__(bag, f"{role} field {path!r} of topic {topic!r} ({msgtype}): {why}")


class NoMessagesError(BagError):
    """A mapped topic has no messages in an episode's time range (or none at all)."""


class StaleStreamError(BagError):
    """At some tick the chosen sample of a stream is older than its ``staleness_s``."""


class BoundaryError(BagError):
    """The boundary topic yields no episode; the message lists the marker values the bag has."""


class ImageDecodeError(BagError):
    """An image message cannot be decoded (unsupported encoding, corrupt data, size change)."""


def _list_topics(available: Mapping[str, str], counts: Mapping[str, int] | None = None) -> str:
    if not available:
        return " (none)"
    width = max(len(t) for t in available)
    rows = [
        f"\n  {t:<{width}}  {available[t]}" + (f"  ({counts[t]} msgs)" if counts and t in counts else "")
        for t in sorted(available)
    ]
    return "".join(rows)


# ------------------------------------------------------------------------------------------------ report
@dataclasses.dataclass
class StreamReport:
    """How one mapped stream was read and aligned.

    Attributes:
        role: ``pose``, ``velocity``, ``wrench``, ``action``, ``correction``, ``reward``, ``success``,
            ``boundary`` or ``image:<name>``.
        topic, msgtype: the bag topic and its message type.
        method: how it was sampled at ticks (``-`` for streams read as events: success, boundary).
        stamp: ``header`` or ``log``: which time the messages were aligned by.
        messages: messages of the topic in the bag.
        rate_hz: the measured rate (1 / median interval between stamps; 0 for fewer than 2 messages).
        ticks: ticks sampled over the kept episodes.
        max_staleness_s: the largest age of a chosen sample at a tick (kept episodes).
        staleness_limit_s: the limit applied (``None``: no limit, for labels).
        stale_ticks: ticks over the limit that were kept (``on_stale = "hold"``).
        clipped: action values clipped to [-1, 1].
    """

    role: str
    topic: str
    msgtype: str
    method: str
    stamp: str
    messages: int
    rate_hz: float
    ticks: int = 0
    max_staleness_s: float = 0.0
    staleness_limit_s: float | None = None
    stale_ticks: int = 0
    clipped: int = 0


@dataclasses.dataclass
class EpisodeSummary:
    """One episode the boundaries found: kept (``dropped`` is None) or dropped and why."""

    index: int
    start_s: float
    duration_s: float
    steps: int
    ended_by: str
    success: bool | None = None
    corrections: int = 0
    dropped: str | None = None


@dataclasses.dataclass
class AlignmentReport:
    """What :func:`read_bag_episodes` read: the bag, each stream's rate and staleness, each episode."""

    bag: str
    storage: str
    fps: float
    streams: dict[str, StreamReport] = dataclasses.field(default_factory=dict)
    episodes: list[EpisodeSummary] = dataclasses.field(default_factory=list)

    @property
    def kept(self) -> list[EpisodeSummary]:
        return [e for e in self.episodes if e.dropped is None]

    @property
    def dropped(self) -> list[EpisodeSummary]:
        return [e for e in self.episodes if e.dropped is not None]

    def table(self) -> str:
        """A plain-text table of the streams and the episodes, for the CLI."""
        head = (
            f"bag {self.bag} ({self.storage}): {len(self.kept)} episodes kept, {len(self.dropped)} dropped, "
            f"control clock {self.fps:g} Hz"
        )
        cols = (
            "stream",
            "topic",
            "type",
            "rate Hz",
            "msgs",
            "method",
            "stamp",
            "ticks",
            "max stale ms",
            "limit ms",
            "stale",
            "clipped",
        )
        rows = [cols]
        for s in self.streams.values():
            limit = (
                "-"
                if s.staleness_limit_s is None or math.isinf(s.staleness_limit_s)
                else f"{1e3 * s.staleness_limit_s:.0f}"
            )
            rows.append(
                (
                    s.role,
                    s.topic,
                    s.msgtype.replace("/msg/", "/"),
                    f"{s.rate_hz:.1f}",
                    str(s.messages),
                    s.method,
                    s.stamp,
                    str(s.ticks),
                    f"{1e3 * s.max_staleness_s:.1f}",
                    limit,
                    str(s.stale_ticks),
                    str(s.clipped),
                )
            )
        ecols = ("episode", "start s", "duration s", "steps", "ended by", "success", "corrections", "dropped")
        erows = [ecols] + [
            (
                str(e.index),
                f"{e.start_s:.2f}",
                f"{e.duration_s:.2f}",
                str(e.steps),
                e.ended_by,
                "-" if e.success is None else str(e.success).lower(),
                str(e.corrections),
                e.dropped or "",
            )
            for e in self.episodes
        ]
        return "\n".join([head, _format_rows(rows), _format_rows(erows)])

    def __str__(self) -> str:
        return self.table()


def _format_rows(rows: list[tuple[str, ...]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


# ----------------------------------------------------------------------------------------------- episode
@dataclasses.dataclass
class BagEpisode:
    """An episode read from a bag, and its camera frames at the T+1 state ticks.

    Attributes:
        episode: the aligned episode (``meta["source"] == "real"``).
        images: camera name -> uint8 (T+1, H, W, 3) RGB frames, decoded on first access.
    """

    episode: Episode
    images: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)


class _LazyImages(Mapping[str, np.ndarray]):
    """Camera frames kept as the messages' payloads (JPEG/PNG bytes or raw rows) until first read."""

    def __init__(self, bag: str, cams: dict[str, tuple[str, list[Any], np.ndarray]]) -> None:
        self._bag, self._cams = bag, cams
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            topic, payloads, idx = self._cams[name]
            frames = {
                int(i): _decode_image(self._bag, topic, int(i), payloads[int(i)]) for i in np.unique(idx)
            }
            shapes = {f.shape for f in frames.values()}
            if len(shapes) > 1:
                raise ImageDecodeError(
                    self._bag,
                    f"image topic {topic!r}: frame size changes within the episode: {sorted(shapes)}",
                )
            self._cache[name] = np.stack([frames[int(i)] for i in idx])
        return self._cache[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._cams)

    def __len__(self) -> int:
        return len(self._cams)


def _decode_image(bag: str, topic: str, index: int, payload: tuple) -> np.ndarray:
    """uint8 (H, W, 3) RGB of a CompressedImage ``("compressed", format, bytes)`` or an Image payload."""
    if payload[0] == "compressed":
        _, fmt, data = payload
        if "compresseddepth" in fmt.lower().replace(" ", ""):
            raise ImageDecodeError(
                bag,
                f"image topic {topic!r}: format {fmt!r} (depth) is not supported; "
                f"supported: JPEG and PNG colour or mono images",
            )
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(io.BytesIO(bytes(data))) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        except (UnidentifiedImageError, OSError, ValueError) as exc:
            raise ImageDecodeError(
                bag, f"image topic {topic!r} message {index} (format {fmt!r}) does not decode: {exc}"
            ) from None
    _, h, w, encoding, step, data = payload
    if encoding not in _RAW_ENCODINGS:
        raise ImageDecodeError(
            bag,
            f"image topic {topic!r}: encoding {encoding!r} is not supported; "
            f"supported: {sorted(_RAW_ENCODINGS)}",
        )
    ch, bgr = _RAW_ENCODINGS[encoding]
    buf = np.asarray(data, dtype=np.uint8).reshape(-1)
    if step < w * ch or buf.size < h * step:
        raise ImageDecodeError(
            bag,
            f"image topic {topic!r} message {index}: {buf.size} bytes do not hold "
            f"{h}x{w} {encoding} with step {step}",
        )
    img = buf[: h * step].reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if ch == 1:
        return np.repeat(img, 3, axis=2)
    img = img[..., :3]
    return np.ascontiguousarray(img[..., ::-1] if bgr else img)


# ------------------------------------------------------------------------------------------- field paths
def _node_name(node: tuple) -> str:
    kind, arg = node
    if kind == 1:  # Nodetype.BASE: (type, string bound)
        return arg[0]
    if kind == 2:  # Nodetype.NAME: message type
        return arg
    sub, n = arg
    return f"{_node_name(sub)}[{n if kind == 3 else ''}]"  # ARRAY (fixed) / SEQUENCE


@dataclasses.dataclass(frozen=True)
class _Leaf:
    """One value (or numeric array) a field path expands to."""

    steps: tuple[str | int, ...]
    base: str  # primitive type of the value (of the elements for arrays)
    vector: bool  # a numeric array or sequence: flattened at run time
    width: int | None  # values it contributes; None for a sequence (known per message)

    @property
    def name(self) -> str:
        out = ""
        for s in self.steps:
            out += f"[{s}]" if isinstance(s, int) else (f".{s}" if out else s)
        return out


class _Extractor:
    """Compiled field paths of one stream: ``values(msg)`` returns its flat tuple or array."""

    def __init__(self, leaves: list[_Leaf]) -> None:
        self.leaves = leaves
        widths = [leaf.width for leaf in leaves]
        self.width = None if any(w is None for w in widths) else sum(widths)  # type: ignore[misc]
        self.kind = "string" if any(leaf.base in _STRING for leaf in leaves) else "numeric"
        simple = all(not leaf.vector and all(isinstance(s, str) for s in leaf.steps) for leaf in leaves)
        if simple:
            # one attrgetter over every leaf: a single C call per message (500 Hz F/T over minutes)
            get = operator.attrgetter(*(".".join(leaf.steps) for leaf in leaves))  # type: ignore[arg-type]
            self.values: Callable[[Any], Any] = get if len(leaves) > 1 else (lambda m, g=get: (g(m),))
        else:
            self.values = self._generic

    def _generic(self, msg: Any) -> Any:
        out: list[Any] = []
        for leaf in self.leaves:
            v = msg
            for s in leaf.steps:
                v = v[s] if isinstance(s, int) else getattr(v, s)
            if leaf.vector:
                out.extend(np.asarray(v, dtype=np.float64).reshape(-1).tolist())
            else:
                out.append(v)
        return out

    def names(self, width: int) -> list[str]:
        """One name per value: the leaf paths (``[i]`` for array elements), without a shared first segment."""
        names: list[str] = []
        dyn = width - sum(leaf.width or 0 for leaf in self.leaves)
        for leaf in self.leaves:
            n = leaf.width if leaf.width is not None else dyn
            names.extend([leaf.name] if not leaf.vector else [f"{leaf.name}[{i}]" for i in range(n)])
        firsts = {n.split(".", 1)[0] for n in names}
        if len(firsts) == 1 and all("." in n for n in names):
            names = [n.split(".", 1)[1] for n in names]
        return names


class _Resolver:
    """Checks topics and field paths against the bag's message types; errors list what exists."""

    def __init__(self, bag: str, typestore: Any, topics: dict[str, str], counts: dict[str, int]) -> None:
        self.bag, self.ts, self.topics, self.counts = bag, typestore, topics, counts

    def msgtype(self, role: str, topic: str) -> str:
        if topic not in self.topics:
            raise MissingTopicError(self.bag, role, topic, self.topics, self.counts)
        msgtype = self.topics[topic]
        if not msgtype:
            raise TopicTypeError(
                self.bag, role, topic, "<several>", "the topic has connections of different types"
            )
        if msgtype not in self.ts.fielddefs:
            raise BagReadError(
                self.bag,
                f"{role} topic {topic!r}: the bag has no definition of {msgtype} and the "
                f"type store does not know it; add it under [types.definitions]",
            )
        return msgtype

    def fields_of(self, msgtype: str) -> str:
        return ", ".join(f"{n} ({_node_name(node)})" for n, node in self.ts.fielddefs[msgtype][1])

    def leaves(self, role: str, topic: str, msgtype: str, path: str) -> list[_Leaf]:
        try:
            steps = parse_field_path(path)
        except ValueError as exc:
            raise FieldPathError(self.bag, role, topic, msgtype, path, str(exc)) from None
        node: tuple = (2, msgtype)
        done: list[str | int] = []
        for step in steps:
            kind, arg = node
            if isinstance(step, str):
                if kind != 2:
                    raise FieldPathError(
                        self.bag, role, topic, msgtype, path,
                        f"{_steps_name(done)!r} is {_node_name(node)}, which has no field {step!r}"
                        + ("; index it first, e.g. [0]" if kind in (3, 4) else ""),
                    )
                fields = dict(self.ts.fielddefs[arg][1])
                if step not in fields:
                    where = f"{_steps_name(done)!r} ({arg})" if done else arg
                    raise FieldPathError(
                        self.bag, role, topic, msgtype, path,
                        f"{where} has no field {step!r}; its fields are: {self.fields_of(arg)}",
                    )
                node = fields[step]
            else:
                if kind not in (3, 4):
                    raise FieldPathError(
                        self.bag, role, topic, msgtype, path,
                        f"{_steps_name(done)!r} is {_node_name(node)}, not an array; it cannot "
                        f"be indexed with [{step}]",
                    )
                sub, n = arg
                if kind == 3 and step >= n:
                    raise FieldPathError(
                        self.bag, role, topic, msgtype, path,
                        f"index [{step}] is out of range: {_steps_name(done)!r} has {n} elements",
                    )
                node = sub
            done.append(step)
        return self._expand(role, topic, msgtype, path, tuple(done), node)

    def _expand(
        self, role: str, topic: str, msgtype: str, path: str, steps: tuple, node: tuple
    ) -> list[_Leaf]:
        kind, arg = node
        if kind == 1:
            return [_Leaf(steps, arg[0], False, 1)]
        if kind == 2:
            out: list[_Leaf] = []
            for name, sub in self.ts.fielddefs[arg][1]:
                out.extend(self._expand(role, topic, msgtype, path, (*steps, name), sub))
            return out
        sub, n = arg
        if sub[0] == 1:
            return [_Leaf(steps, sub[1][0], True, n if kind == 3 else None)]
        if kind == 3:
            out = []
            for i in range(n):
                out.extend(self._expand(role, topic, msgtype, path, (*steps, i), sub))
            return out
        raise FieldPathError(
            self.bag, role, topic, msgtype, path,
            f"{_steps_name(steps)!r} is a sequence of {_node_name(sub)} messages of varying "
            f"length; pick one element, e.g. {_steps_name(steps)}[0]",
        )

    def extractor(
        self, role: str, topic: str, msgtype: str, paths: Sequence[str], *, numeric: bool
    ) -> _Extractor:
        leaves: list[_Leaf] = []
        for path in paths:
            got = self.leaves(role, topic, msgtype, path)
            bad = [leaf for leaf in got if leaf.base not in _NUMERIC and (numeric or leaf.vector)]
            if bad:
                raise FieldPathError(
                    self.bag, role, topic, msgtype, path,
                    f"{bad[0].name!r} is {bad[0].base}{'[]' if bad[0].vector else ''}, not a "
                    f"number{'' if numeric else ' or a string'}; the fields of {msgtype} are: "
                    f"{self.fields_of(msgtype)}",
                )
            leaves.extend(got)
        return _Extractor(leaves)

    def has_header(self, msgtype: str) -> bool:
        fields = dict(self.ts.fielddefs[msgtype][1])
        node = fields.get("header")
        return node is not None and node[0] == 2 and "stamp" in dict(self.ts.fielddefs[node[1]][1])


def _steps_name(steps: Sequence[str | int]) -> str:
    return _Leaf(tuple(steps), "", False, 1).name or "<message>"


# --------------------------------------------------------------------------------------------- streams
@dataclasses.dataclass
class _Stream:
    """One mapped topic role: its compiled fields, its messages as read, then sorted stamps and values."""

    role: str
    topic: str
    msgtype: str
    stamp_mode: str
    header: bool
    extract: Callable[[Any], Any] | None = None  # None: images
    width: int | None = None
    kind: str = "numeric"  # numeric | string | image
    log_t: list[int] = dataclasses.field(default_factory=list)
    hdr_t: list[int] = dataclasses.field(default_factory=list)
    raw: list[Any] = dataclasses.field(default_factory=list)
    t: np.ndarray = dataclasses.field(default_factory=lambda: np.empty(0, np.int64))
    v: Any = None  # (n, width) float64, or a list of payloads/markers
    stamp: str = "log"
    rate_hz: float = 0.0
    names: list[str] = dataclasses.field(default_factory=list)

    def add(self, log_t: int, msg: Any) -> None:
        self.log_t.append(log_t)
        if self.header:
            st = msg.header.stamp
            self.hdr_t.append(st.sec * _NS + st.nanosec)
        if self.kind == "image":
            if self.msgtype == _COMPRESSED_IMAGE:
                self.raw.append(("compressed", msg.format, msg.data))
            else:
                self.raw.append(("raw", msg.height, msg.width, msg.encoding, msg.step, msg.data))
        else:
            self.raw.append(self.extract(msg))  # type: ignore[misc]

    def finish(self, bag: str) -> None:
        """Pick the stamps, sort by them, and stack numeric values into an (n, width) array."""
        if self.stamp_mode == "log" or not self.header:
            self.stamp = "log"
            t = np.asarray(self.log_t, dtype=np.int64)
        else:
            hdr = np.asarray(self.hdr_t, dtype=np.int64)
            if self.stamp_mode == "auto" and hdr.size and np.any(hdr == 0):
                self.stamp = "log (header stamps are zero)"  # drivers that leave stamps unset
                t = np.asarray(self.log_t, dtype=np.int64)
            else:
                self.stamp, t = "header", hdr
        order = np.argsort(t, kind="stable")
        self.t = t[order]
        raw = [self.raw[i] for i in order] if not np.all(order[:-1] < order[1:]) else self.raw
        if self.kind == "numeric" and raw:
            widths = {len(r) for r in raw}
            if len(widths) > 1:
                first = len(raw[0])
                k = next(i for i, r in enumerate(raw) if len(r) != first)
                raise FieldPathError(
                    bag, self.role, self.topic, self.msgtype,
                    ",".join(self.names) or "fields",
                    f"message {k} has {len(raw[k])} values, message 0 has {first}",
                )
            try:
                self.v = np.asarray(raw, dtype=np.float64).reshape(len(raw), -1)
            except (TypeError, ValueError) as exc:
                raise FieldPathError(
                    bag, self.role, self.topic, self.msgtype, "fields", f"values are not numbers: {exc}"
                ) from None
            self.width = self.v.shape[1]
        elif self.kind == "numeric":
            self.v = np.empty((0, self.width or 0))
        else:
            self.v = raw
        self.raw, self.log_t, self.hdr_t = [], [], []
        if self.t.size >= 2:
            dt = np.diff(self.t)
            med = float(np.median(dt[dt > 0])) if np.any(dt > 0) else 0.0
            self.rate_hz = _NS / med if med > 0 else 0.0

    def count_in(self, a: int, b: int) -> int:
        return int(np.searchsorted(self.t, b, side="right") - np.searchsorted(self.t, a, side="left"))

    def span(self, t_ref: int) -> str:
        if not self.t.size:
            return "it has no messages"
        return (
            f"it has {self.t.size} messages from {(self.t[0] - t_ref) / _NS:.3f} s to "
            f"{(self.t[-1] - t_ref) / _NS:.3f} s"
        )


# ------------------------------------------------------------------------------------------- alignment
def _sample_index(t: np.ndarray, ticks: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Index of the sample chosen at each tick (hold / nearest) and its age in ns (inf when none).

    Hold at a tick before the first sample returns index 0 (the first sample after it) with age inf.
    """
    n = t.size
    if method == "nearest":
        r = np.searchsorted(t, ticks, side="left")
        left = r - 1
        lc, rc = np.maximum(left, 0), np.minimum(r, n - 1)
        dl = np.where(left >= 0, (ticks - t[lc]).astype(np.float64), np.inf)
        dr = np.where(r < n, (t[rc] - ticks).astype(np.float64), np.inf)
        return np.where(dr < dl, rc, lc), np.minimum(dl, dr)
    i = np.searchsorted(t, ticks, side="right") - 1
    ic = np.maximum(i, 0)
    return ic, np.where(i >= 0, (ticks - t[ic]).astype(np.float64), np.inf)


def _align(
    t: np.ndarray, v: np.ndarray, ticks: np.ndarray, method: str, period_ns: float
) -> tuple[np.ndarray, np.ndarray]:
    """Values (n_ticks, d) of a stream at ticks, and the age (ns) of the newest sample each one used.

    ``average`` is the mean of the samples in (tick - period, tick] through a cumulative sum (offset by the
    first sample, for precision), and falls back to hold for a period without samples.
    """
    if method in ("hold", "nearest"):
        idx, age = _sample_index(t, ticks, method)
        return v[idx], age
    idx, age = _sample_index(t, ticks, "hold")
    hi = np.searchsorted(t, ticks, side="right")
    lo = np.searchsorted(t, ticks - round(period_ns), side="right")
    cnt = hi - lo
    offset = v[0]
    cs = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v - offset, axis=0)])
    mean = (cs[hi] - cs[lo]) / np.maximum(cnt, 1)[:, None] + offset
    has = cnt > 0
    out = np.where(has[:, None], mean, v[idx])
    return out, age  # the newest sample in the period is the held one


def _ticks(t0: int, t_end: int, fps: float) -> np.ndarray:
    """Control ticks from t0 every 1/fps up to t_end (integer ns; exact for integer fps)."""
    if float(fps).is_integer():
        f = int(fps)
        n = (t_end - t0) * f // _NS
        return t0 + (np.arange(n + 1, dtype=np.int64) * _NS) // f
    n = math.floor((t_end - t0) * fps / _NS + 1e-9)
    return t0 + np.round(np.arange(n + 1) * (_NS / fps)).astype(np.int64)


# -------------------------------------------------------------------------------------------- rotations
def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) quaternions in (w, x, y, z) order."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of unit (..., 4) quaternions (w, x, y, z)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    from shield_data.logs.mcap_log import quat_to_rotvec

    q = np.where(q[..., :1] < 0, -q, q)  # the short way round: angles in [0, pi]
    return quat_to_rotvec(q)


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive samples lie in one hemisphere (needed to average them)."""
    if len(q) < 2:
        return q
    flips = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


# -------------------------------------------------------------------------------------------- the bag
def _bag_paths(path: PathLike | Sequence[PathLike]) -> list[pathlib.Path]:
    if isinstance(path, (str, pathlib.Path)):
        return [pathlib.Path(path)]
    paths = [pathlib.Path(p) for p in path]
    if not paths:
        raise BagReadError("<no path>", "no bag path given")
    if len(paths) > 1 and any(p.suffix != ".bag" for p in paths):
        raise BagReadError(paths, "several paths must all be split ROS 1 .bag files of one recording")
    return paths


def _describe_missing(p: pathlib.Path) -> str:
    parent = p.parent if p.parent != pathlib.Path("") else pathlib.Path(".")
    if not parent.is_dir():
        return f"no such file or directory (and {parent} does not exist)"
    bags = sorted(
        c.name + ("/" if c.is_dir() else "")
        for c in parent.iterdir()
        if c.suffix in (".bag", ".mcap", ".db3") or (c / "metadata.yaml").is_file()
    )
    return "no such file or directory; " + (
        f"bags in {parent}: {', '.join(bags[:20])}"
        if bags
        else f"{parent} holds no .bag, .mcap, .db3 or bag directory"
    )


def _reader_paths(paths: list[pathlib.Path]) -> list[pathlib.Path]:
    """Check the paths look like bags (a directory without metadata.yaml but one storage file reads it)."""
    out = []
    for p in paths:
        if not p.exists():
            raise BagReadError(p, _describe_missing(p))
        if p.is_dir():
            if (p / "metadata.yaml").is_file():
                out.append(p)
                continue
            storage = sorted(c for c in p.iterdir() if c.suffix in (".mcap", ".db3"))
            if len(storage) == 1:
                out.append(storage[0])
                continue
            listing = sorted(c.name for c in p.iterdir())
            raise BagReadError(
                p,
                "not a ROS 2 bag directory: it has no metadata.yaml"
                + (f" and {len(storage)} storage files" if storage else "")
                + f"; it holds: {', '.join(listing[:20]) or 'nothing'}",
            )
        elif p.suffix not in (".bag", ".mcap", ".db3"):
            raise BagReadError(
                p,
                f"not a bag: {p.suffix or 'no'} suffix; expected a ROS 1 .bag file, a ROS 2 bag "
                f"directory (metadata.yaml + .db3/.mcap), or a .mcap/.db3 file",
            )
        else:
            out.append(p)
    return out


def _storage(paths: list[pathlib.Path]) -> str:
    p = paths[0]
    if p.suffix == ".bag":
        return "ros1"
    files = [c.suffix for c in p.iterdir()] if p.is_dir() else [p.suffix]
    return "ros2-mcap" if ".mcap" in files else "ros2-sqlite3" if ".db3" in files else "ros2"


def _bag_digest(paths: list[pathlib.Path]) -> tuple[dict[str, str], str]:
    """sha256 of every file of the bag, and one digest over them (the single file's own for one file)."""
    from shield_data.converters.lerobot_writer import file_sha256

    files: list[tuple[str, pathlib.Path]] = []
    for p in paths:
        if p.is_dir():
            files.extend((f.relative_to(p.parent).as_posix(), f) for f in sorted(p.rglob("*")) if f.is_file())
        else:
            files.append((p.name, p))
    digests = {name: file_sha256(f) for name, f in files}
    if len(digests) == 1:
        return digests, next(iter(digests.values()))
    h = hashlib.sha256("".join(f"{n}\0{d}\n" for n, d in sorted(digests.items())).encode())
    return digests, h.hexdigest()


def _type_closure(
    name: str, sources: Mapping[str, Any], have: Mapping[str, Any], out: dict[str, Any]
) -> None:
    if name in out or name in have or name not in sources:
        return
    out[name] = sources[name]
    for _, node in sources[name][1]:
        while node[0] in (3, 4):
            node = node[1][0]
        if node[0] == 2:
            _type_closure(node[1], sources, have, out)


def _complete_types(reader: Any, topic_map: TopicMap, topics: Sequence[str]) -> None:
    """Register types the bag does not define: the map's ``[types.definitions]``, then its ``store``.

    AnyReader takes the definitions of connections that embed them (ROS 1 bags, rosbag2 MCAP, sqlite3
    since Iron); a bag where only some do would otherwise fail on the others.
    """
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    have = reader.typestore.fielddefs
    needed = {c.msgtype for c in reader.connections if c.topic in topics} - set(have)
    if not needed:
        return
    sources: dict[str, Any] = {}
    for name, file in topic_map.types.definitions.items():
        full = name if "/msg/" in name else name.replace("/", "/msg/", 1)
        p = topic_map.resolve(file)
        try:
            text = p.read_text()
            sources.update(get_types_from_idl(text) if p.suffix == ".idl" else get_types_from_msg(text, full))
        except OSError as exc:
            raise TopicMapError(
                f"types.definitions.{name}",
                str(p),
                f"cannot read: {exc.strerror or exc}",
                path=topic_map.path,
            ) from None
        except Exception as exc:  # noqa: BLE001 -- rosbags' parsers raise their own errors for a bad definition
            raise TopicMapError(
                f"types.definitions.{name}", str(p), f"not a valid definition: {exc}", path=topic_map.path
            ) from None
    store = get_typestore(Stores(topic_map.types.store)).fielddefs
    merged = {**store, **sources}
    add: dict[str, Any] = {}
    for name in needed:
        _type_closure(name, merged, have, add)
    if add:
        reader.typestore.register(add)


# ----------------------------------------------------------------------------------------- the reading
@dataclasses.dataclass(frozen=True)
class _Options:
    """Resolved alignment options: keyword arguments over the map's ``[align]`` over built-in defaults."""

    fps: float
    method: str
    staleness_s: float
    on_stale: str

    @classmethod
    def of(
        cls,
        align: AlignSpec,
        fps: float | None,
        method: str | None,
        staleness_s: float | None,
        on_stale: str | None,
    ) -> _Options:
        try:
            spec = AlignSpec(
                fps=align.fps if fps is None else fps,
                method=align.method if method is None else method,
                staleness_s=align.staleness_s if staleness_s is None else staleness_s,
                on_stale=align.on_stale if on_stale is None else on_stale,
            )
        except TopicMapError as exc:  # the map's own [align] was checked on load: a keyword argument is bad
            raise ConfigError(exc.field.removeprefix("align."), exc.value, exc.why) from None
        return cls(spec.fps, spec.method, spec.staleness_s, spec.on_stale)


class _Drop(Exception):
    """An episode is dropped (``on_stale = "drop_episode"``); carries the reason."""


class _BagEpisodes:
    """Reads one bag with one topic map; :meth:`run` returns the episodes and the report."""

    def __init__(
        self,
        path: PathLike | Sequence[PathLike],
        topic_map: TopicMap,
        opts: _Options,
        task: str | None,
        progress: ProgressFn | None,
    ) -> None:
        self.paths = _bag_paths(path)
        self.bag = str(self.paths[0]) if len(self.paths) == 1 else ",".join(str(p) for p in self.paths)
        abs_paths = [str(p.resolve()) for p in self.paths]
        self.bag_abs: str | list[str] = abs_paths[0] if len(abs_paths) == 1 else abs_paths
        self.map, self.opts, self.task, self.progress = topic_map, opts, task, progress
        self.streams: dict[str, _Stream] = {}
        self.extractors: dict[str, _Extractor] = {}

    # ---- reading
    def _open(self) -> Any:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        paths = _reader_paths(self.paths)
        ros1 = all(p.suffix == ".bag" for p in paths)
        default = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores(self.map.types.store))
        try:
            reader = AnyReader(paths, default_typestore=default)
            reader.open()
        except Exception as exc:  # noqa: BLE001 -- rosbags raises reader, typesys, sqlite, yaml, struct errors
            raise BagReadError(self.bag, f"cannot read the bag: {type(exc).__name__}: {exc}") from None
        return reader

    def _plan(self, reader: Any) -> None:
        topics = {name: (info.msgtype or "") for name, info in reader.topics.items()}
        counts = {name: info.msgcount for name, info in reader.topics.items()}
        mapped = [s.topic for s in self._specs()]
        _complete_types(reader, self.map, [t for t in mapped if t in topics])
        res = _Resolver(self.bag, reader.typestore, topics, counts)
        self.resolver = res
        for role, spec in self._numeric_specs():
            msgtype = res.msgtype(role, spec.topic)
            paths = spec.fields or _DEFAULT_FIELDS[role].get(msgtype)
            if paths is None:
                known = ", ".join(sorted(_DEFAULT_FIELDS[role]))
                raise TopicTypeError(
                    self.bag,
                    role,
                    spec.topic,
                    msgtype,
                    f"{role} reads {known} without configuration; for another type give "
                    f'{role}.fields, e.g. fields = ["..."] from its fields: {res.fields_of(msgtype)}',
                )
            ex = res.extractor(role, spec.topic, msgtype, paths, numeric=True)
            want = _WIDTH.get(role)
            if want is not None and ex.width is not None and ex.width != want:
                raise FieldPathError(
                    self.bag, role, spec.topic, msgtype,
                    ", ".join(paths),
                    f"these fields hold {ex.width} values ({', '.join(ex.names(ex.width))}); "
                    f"{role} needs {want}"
                    + (
                        " (position x,y,z then quaternion)"
                        if role == "pose"
                        else " (linear/force x,y,z then angular/torque x,y,z)"
                    ),
                )
            self._add_stream(role, spec, msgtype, ex)
        for role, spec in self._label_specs():
            msgtype = res.msgtype(role, spec.topic)
            field = spec.field or "data"
            if spec.field is None and "data" not in dict(res.ts.fielddefs[msgtype][1]):
                raise TopicTypeError(
                    self.bag,
                    role,
                    spec.topic,
                    msgtype,
                    f"{role} reads std_msgs types (field 'data') without configuration; give "
                    f"{role}.field, one of: {res.fields_of(msgtype)}",
                )
            ex = res.extractor(role, spec.topic, msgtype, [field], numeric=role != "boundary")
            if ex.width != 1:
                raise FieldPathError(
                    self.bag, role, spec.topic, msgtype, field,
                    f"must name one value, it holds {ex.width or 'a sequence of'} values",
                )
            self._add_stream(role, spec, msgtype, ex)
        for im in self.map.images:
            role = f"image:{im.name}"
            msgtype = res.msgtype(role, im.topic)
            if msgtype not in (_IMAGE, _COMPRESSED_IMAGE):
                raise TopicTypeError(
                    self.bag, role, im.topic, msgtype, f"images read {_IMAGE} or {_COMPRESSED_IMAGE}"
                )
            self._add_stream(role, im, msgtype, None)

    def _add_stream(self, role: str, spec: Any, msgtype: str, ex: _Extractor | None) -> None:
        header = self.resolver.has_header(msgtype)
        stamp = getattr(spec, "stamp", "auto")
        if stamp == "header" and not header:
            raise FieldPathError(
                self.bag, role, spec.topic, msgtype, "header.stamp",
                f"stamp = 'header' but {msgtype} has no header; its fields are: "
                f"{self.resolver.fields_of(msgtype)}",
            )
        st = _Stream(
            role,
            spec.topic,
            msgtype,
            stamp,
            header and stamp != "log",
            extract=ex.values if ex else None,
            width=ex.width if ex else None,
            kind="image" if ex is None else ("string" if ex.kind == "string" else "numeric"),
        )
        if ex is not None:
            st.names = [leaf.name for leaf in ex.leaves]
            self.extractors[role] = ex
        self.streams[role] = st

    def _numeric_specs(self) -> list[tuple[str, StreamSpec]]:
        m = self.map
        return [
            (r, s)
            for r, s in (
                ("pose", m.pose),
                ("velocity", m.velocity),
                ("wrench", m.wrench),
                ("action", m.action),
            )
            if s is not None
        ]

    def _label_specs(self) -> list[tuple[str, Any]]:
        m = self.map
        b = m.boundary
        marker = [("boundary", _BoundaryStream(b.topic, b.field))] if b.mode == "topic" else []
        return [
            (r, s)
            for r, s in (("correction", m.correction), ("reward", m.reward), ("success", m.success))
            if s is not None
        ] + marker  # type: ignore[list-item]

    def _specs(self) -> list[Any]:
        return (
            [s for _, s in self._numeric_specs()]
            + [s for _, s in self._label_specs()]
            + list(self.map.images)
        )

    def _read(self, reader: Any) -> None:
        by_topic: dict[str, list[_Stream]] = {}
        for st in self.streams.values():
            by_topic.setdefault(st.topic, []).append(st)
        conns = [c for c in reader.connections if c.topic in by_topic]
        total = sum(reader.topics[t].msgcount for t in by_topic)
        it: Iterator = reader.messages(connections=conns)
        if self.progress is not None:
            it = self.progress(it, total)
        t_log, current = 0, None
        try:
            for conn, t_log, raw in it:
                current = None
                msg = reader.deserialize(raw, conn.msgtype)
                for current in by_topic[conn.topic]:
                    current.add(t_log, msg)
        except (IndexError, AttributeError) as exc:  # a [i] past the end of a sequence in this message
            if current is None:
                raise BagReadError(
                    self.bag, f"cannot read messages (after log time {t_log} ns): {type(exc).__name__}: {exc}"
                ) from None
            raise FieldPathError(
                self.bag, current.role, current.topic, current.msgtype,
                ", ".join(current.names),
                f"message at log time {t_log} ns: {type(exc).__name__}: {exc}",
            ) from None
        except ShieldDataError:
            raise
        except Exception as exc:  # noqa: BLE001 -- corrupt chunks fail as reader, serde, struct or codec errors
            raise BagReadError(
                self.bag, f"cannot read messages (after log time {t_log} ns): {type(exc).__name__}: {exc}"
            ) from None
        for st in self.streams.values():
            st.finish(self.bag)

    # ---- episodes
    def run(self) -> tuple[list[BagEpisode], AlignmentReport]:
        reader = self._open()
        try:
            self._plan(reader)
            self.t_bag = int(reader.start_time)
            self._read(reader)
        finally:
            reader.close()
        pose = self.streams["pose"]
        if pose.t.size == 0:
            raise NoMessagesError(self.bag, f"pose topic {pose.topic!r} has no messages")
        self._prepare_pose(pose)
        report = AlignmentReport(bag=self.bag, storage=_storage(self.paths), fps=self.opts.fps)
        for role, st in self.streams.items():
            method, limit = self._method(role), self._limit(role)
            report.streams[role] = StreamReport(
                role,
                st.topic,
                st.msgtype,
                method,
                st.stamp,
                int(st.t.size),
                st.rate_hz,
                staleness_limit_s=limit,
            )
        self.digests, self.digest = _bag_digest(self.paths)
        episodes: list[BagEpisode] = []
        segments = self._segments(pose)
        for i, (a, b, ended_by) in enumerate(segments):
            summary = EpisodeSummary(
                index=i, start_s=(a - self.t_bag) / _NS, duration_s=(b - a) / _NS, steps=0, ended_by=ended_by
            )
            report.episodes.append(summary)
            stats: dict[str, dict[str, float]] = {}
            try:
                following = segments[i + 1][0] if i + 1 < len(segments) else None
                ep = self._episode(i, a, b, ended_by, stats, summary, following)
            except _Drop as drop:
                summary.dropped = str(drop)
                continue
            episodes.append(ep)
            for role, s in stats.items():
                r = report.streams[role]
                r.ticks += int(s["ticks"])
                r.max_staleness_s = max(r.max_staleness_s, s["max_age"])
                r.stale_ticks += int(s["stale"])
                r.clipped += int(s.get("clipped", 0))
        if not episodes:
            why = "; ".join(f"episode {e.index}: {e.dropped}" for e in report.dropped) or "none found"
            raise NoMessagesError(self.bag, f"no episode could be read ({why})")
        return episodes, report

    def _method(self, role: str) -> str:
        spec = self._spec(role)
        if role in ("success", "boundary"):
            return "-"
        return getattr(spec, "method", None) or self.opts.method

    def _limit(self, role: str) -> float | None:
        if role in ("correction", "reward", "success", "boundary"):
            return None
        spec = self._spec(role)
        return spec.staleness_s if spec.staleness_s is not None else self.opts.staleness_s

    def _on_stale(self, role: str) -> str:
        spec = self._spec(role)
        return getattr(spec, "on_stale", None) or self.opts.on_stale

    def _spec(self, role: str) -> Any:
        if role.startswith("image:"):
            name = role.split(":", 1)[1]
            return next(im for im in self.map.images if im.name == name)
        if role == "boundary":
            return self.map.boundary
        return getattr(self.map, role)

    def _prepare_pose(self, pose: _Stream) -> None:
        """Check the orientations, and store them as unit (w, x, y, z) quaternions in one hemisphere from
        sample to sample (so that ``average`` means something)."""
        q = pose.v[:, [6, 3, 4, 5]] if self.map.pose.quaternion_order == "xyzw" else pose.v[:, 3:7]
        norm = np.linalg.norm(q, axis=1)
        bad = np.flatnonzero(~np.isfinite(norm) | (norm < 1e-6))
        if bad.size:
            raise FieldPathError(
                self.bag, "pose", pose.topic, pose.msgtype,
                ", ".join(pose.names),
                f"message {bad[0]} has orientation {pose.v[bad[0], 3:7].tolist()}, not a "
                f"quaternion (order {self.map.pose.quaternion_order})",
            )
        pose.v = np.concatenate([pose.v[:, :3], _continuous(q / norm[:, None])], axis=1)

    def _segments(self, pose: _Stream) -> list[tuple[int, int, str]]:
        b: BoundarySpec = self.map.boundary
        t = pose.t
        if b.mode == "whole":
            return [(int(t[0]), int(t[-1]), "bag_end")]
        if b.mode == "gap":
            cuts = np.flatnonzero(np.diff(t) > b.gap_s * _NS)
            starts = np.concatenate([[0], cuts + 1])
            ends = np.concatenate([cuts, [t.size - 1]])
            return [
                (int(t[s]), int(t[e]), "gap" if k < len(starts) - 1 else "bag_end")
                for k, (s, e) in enumerate(zip(starts, ends))
            ]
        st = self.streams["boundary"]
        leaf = self.extractors["boundary"].leaves[0]
        if leaf.base in _STRING:
            start, stop = b.start or ("start",), b.stop or ("stop",)
        elif leaf.base == "bool":
            start, stop = b.start or (True,), b.stop or (False,)
        else:
            start, stop = b.start or (1,), b.stop or (0,)

        def norm(v: Any) -> Any:
            if isinstance(v, str):
                return v.strip().casefold()
            return bool(v) if leaf.base == "bool" else v

        starts, stops = {norm(v) for v in start}, {norm(v) for v in stop}
        segments: list[tuple[int, int, str]] = []
        open_at: int | None = None
        seen: dict[Any, int] = {}
        for tm, (value,) in zip(st.t.tolist(), st.v):
            key = norm(value.item() if isinstance(value, np.generic) else value)
            seen[key] = seen.get(key, 0) + 1
            if key in starts:
                if open_at is not None:
                    segments.append((open_at, tm, "next_start"))
                open_at = tm
            elif key in stops and open_at is not None:
                segments.append((open_at, tm, "stop"))
                open_at = None
        if open_at is not None:
            segments.append((open_at, max(int(t[-1]), open_at), "bag_end"))
        if not segments:
            values = ", ".join(f"{k!r} x{n}" for k, n in list(seen.items())[:10]) or "no messages"
            raise BoundaryError(
                self.bag,
                f"boundary topic {st.topic!r} ({st.msgtype}) starts no episode: "
                f"start values {list(start)}, stop values {list(stop)}; the topic has "
                f"{values}",
            )
        return segments

    def _stream_at(
        self,
        role: str,
        ticks: np.ndarray,
        i: int,
        a: int,
        b: int,
        stats: dict[str, dict[str, float]],
        *,
        required: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        st = self.streams[role]
        on_stale = self._on_stale(role) if role not in ("correction", "reward") else "hold"
        if required and st.count_in(a, b) == 0:
            msg = (
                f"{role} topic {st.topic!r} has no messages in episode {i} "
                f"({(a - self.t_bag) / _NS:.3f} s to {(b - self.t_bag) / _NS:.3f} s); {st.span(self.t_bag)}"
            )
            if on_stale == "drop_episode":
                raise _Drop(msg)
            raise NoMessagesError(self.bag, msg)
        method = self._method(role)
        if st.kind == "image":
            idx, age = _sample_index(st.t, ticks, method)
            values = idx
        else:
            values, age = _align(st.t, st.v, ticks, method, _NS / self.opts.fps)
        limit = self._limit(role)
        stale = age > limit * _NS if limit is not None else np.zeros(age.shape, bool)
        if stale.any() and on_stale != "hold":
            k = int(np.flatnonzero(stale)[0])
            old = (
                "no sample at or before it"
                if math.isinf(age[k])
                else f"the chosen sample is {age[k] / 1e6:.1f} ms old"
            )
            msg = (
                f"{role} topic {st.topic!r} is stale at tick {k} of episode {i} "
                f"({(ticks[k] - self.t_bag) / _NS:.3f} s): {old}, staleness_s is {limit:g} s "
                f"({int(stale.sum())} of {ticks.size} ticks stale; the topic runs at {st.rate_hz:.1f} Hz, "
                f"method {method}); raise {role}.staleness_s or set on_stale"
            )
            if on_stale == "drop_episode":
                raise _Drop(msg)
            raise StaleStreamError(self.bag, msg)
        finite = age[np.isfinite(age)]
        stats[role] = {
            "ticks": ticks.size,
            "max_age": float(finite.max()) / _NS if finite.size else math.inf,
            "stale": int(stale.sum()),
        }
        return values, age

    def _episode(
        self,
        i: int,
        a: int,
        b: int,
        ended_by: str,
        stats: dict[str, dict[str, float]],
        summary: EpisodeSummary,
        following: int | None,
    ) -> BagEpisode:
        m, opts = self.map, self.opts
        pose = self.streams["pose"]
        if m.boundary.mode != "topic":
            # Without markers an episode starts once every state, action and camera stream has published
            # (recorders start topics at slightly different times); with markers the user said when.
            firsts = [
                int(st.t[0])
                for role, st in self.streams.items()
                if st.t.size
                and (role in ("pose", "velocity", "wrench", "action") or role.startswith("image:"))
                and st.t[0] <= b
            ]
            a = max([a, *firsts])
        lo, hi = np.searchsorted(pose.t, a, side="left"), np.searchsorted(pose.t, b, side="right")
        if hi <= lo:
            msg = (
                f"pose topic {pose.topic!r} has no messages in episode {i} "
                f"({(a - self.t_bag) / _NS:.3f} s to {(b - self.t_bag) / _NS:.3f} s); {pose.span(self.t_bag)}"
            )
            if self._on_stale("pose") == "drop_episode":
                raise _Drop(msg)
            raise NoMessagesError(self.bag, msg)
        t0, t_end = int(pose.t[lo]), int(pose.t[hi - 1])
        ticks = _ticks(t0, t_end, opts.fps)
        T = ticks.size - 1
        summary.start_s, summary.duration_s, summary.steps = (t0 - self.t_bag) / _NS, (t_end - t0) / _NS, T
        if T < 1 or (t_end - t0) / _NS < m.boundary.min_duration_s:
            raise _Drop(
                f"{(t_end - t0) / _NS:.3f} s of pose is shorter than "
                + (
                    f"min_duration_s = {m.boundary.min_duration_s:g} s"
                    if T >= 1
                    else f"one control period ({1 / opts.fps:.3f} s)"
                )
            )

        P, _ = self._stream_at("pose", ticks, i, a, b, stats)
        pos, quat = P[:, :3], P[:, 3:7] / np.linalg.norm(P[:, 3:7], axis=1, keepdims=True)
        R0 = _quat_to_matrix(quat[0])
        q_rel = _quat_mul(_quat_conj(quat[0])[None], quat)
        pose_rel = np.concatenate([(pos - pos[0]) @ R0, _quat_to_rotvec(q_rel)], axis=1)
        pose_abs = np.concatenate([pos, quat], axis=1)
        meta_sources: dict[str, str] = {}

        if m.velocity is not None:
            V, _ = self._stream_at("velocity", ticks, i, a, b, stats)
            lin, ang = V[:, :3], V[:, 3:]
            if m.velocity.frame == "tool":  # into the base frame through each tick's orientation
                R = _quat_to_matrix(quat)
                lin, ang = np.einsum("kij,kj->ki", R, lin), np.einsum("kij,kj->ki", R, ang)
            if m.velocity.frame in ("tool", "base"):
                lin, ang = lin @ R0, ang @ R0
            velocity = np.concatenate([lin, ang], axis=1)
            meta_sources["velocity_source"] = "topic"
        else:
            dt = np.diff(ticks).astype(np.float64)[:, None] / _NS
            dq = _quat_mul(q_rel[1:], _quat_conj(q_rel[:-1]))  # spatial increments, reset frame
            velocity = np.zeros((T + 1, 6))
            velocity[1:, :3] = np.diff(pose_rel[:, :3], axis=0) / dt
            velocity[1:, 3:] = _quat_to_rotvec(dq) / dt
            meta_sources["velocity_source"] = "pose_difference"
        if m.wrench is not None:
            wrench, _ = self._stream_at("wrench", ticks, i, a, b, stats)
            meta_sources["wrench_source"] = "topic"
        else:
            wrench = np.zeros((T + 1, 6))
            meta_sources["wrench_source"] = "absent"

        raw_action, _ = self._stream_at("action", ticks[:-1], i, a, b, stats)
        action, names, scale = self._normalise_action(raw_action, stats)

        default = m.default_source
        if m.correction is not None:
            flag, age = self._stream_at("correction", ticks[:-1], i, a, b, stats, required=False)
            corrected = (flag[:, 0] != 0) & np.isfinite(age)  # before the flag's first message: not corrected
            source = np.where(corrected, ActionSource.CORRECTION, default).astype(np.int8)
        else:
            source = np.full(T, default, dtype=np.int8)

        success: bool | None = None
        success_source = "none"
        if m.success is not None:
            st = self.streams["success"]
            grace = round(m.success.grace_s * _NS)
            j0, j1 = (
                np.searchsorted(st.t, a, side="left"),
                # up to grace_s after the last tick, but never into the next episode
                np.searchsorted(
                    st.t,
                    min(int(ticks[-1]) + grace, _NEVER if following is None else following - 1),
                    side="right",
                ),
            )
            success = bool(st.v[j1 - 1, 0] != 0) if j1 > j0 else False
            success_source = "topic"
        if m.reward is not None:
            rv, age = self._stream_at("reward", ticks[1:], i, a, b, stats, required=False)
            reward = np.where(np.isfinite(age), rv[:, 0], 0.0).astype(np.float32)
            if success is None:
                success, success_source = bool(reward[-1] > 0), "reward"
        else:
            if success is None:
                success, success_source = bool(m.assume_success), "assumed" if m.assume_success else "none"
            reward = np.zeros(T, np.float32)
            reward[-1] = 1.0 if success else 0.0
        terminated = np.zeros(T, bool)
        truncated = np.zeros(T, bool)
        terminated[-1], truncated[-1] = success, not success

        meta = self._meta(
            i, a, b, ended_by, ticks, pose_abs, names, scale, success, success_source, meta_sources
        )
        cams: dict[str, tuple[str, list[Any], np.ndarray]] = {}
        for im in m.images:
            role = f"image:{im.name}"
            idx, _ = self._stream_at(role, ticks, i, a, b, stats)
            st = self.streams[role]
            cams[im.name] = (st.topic, st.v, idx)
            # decode one frame now: a bad encoding fails here, not when the frames are first used
            first = _decode_image(self.bag, st.topic, int(idx[0]), st.v[int(idx[0])])
            meta.setdefault("images", {})[im.name] = {"topic": st.topic, "shape": list(first.shape)}
        images = _LazyImages(self.bag, cams)
        episode = Episode(
            meta=meta,
            t_ns=ticks.astype(np.int64),
            pose_rel=pose_rel,
            pose_abs=pose_abs,
            velocity=velocity,
            wrench=wrench,
            action=action,
            source=source,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            images=images,
        )
        episode.validate()
        summary.success = success
        summary.corrections = int(np.sum(source == ActionSource.CORRECTION))
        return BagEpisode(episode=episode, images=images)

    def _normalise_action(
        self, raw: np.ndarray, stats: dict[str, dict[str, float]]
    ) -> tuple[np.ndarray, list[str], list[float]]:
        spec: ActionSpec = self.map.action
        st = self.streams["action"]
        width = raw.shape[1]
        ex = self.extractors["action"]
        names = list(spec.names) if spec.names is not None else ex.names(width)
        if len(names) != width:
            raise FieldPathError(
                self.bag, "action", st.topic, st.msgtype,
                ", ".join(st.names),
                f"these fields hold {width} values but action.names has {len(names)}: {names}",
            )
        scale = list(spec.scale) if isinstance(spec.scale, tuple) else [float(spec.scale)] * width
        if len(scale) != width:
            raise FieldPathError(
                self.bag, "action", st.topic, st.msgtype,
                ", ".join(st.names),
                f"these fields hold {width} values but action.scale has {len(scale)}: {scale}",
            )
        a = raw / np.asarray(scale)
        if spec.clip:
            over = np.abs(a) > 1.0
            stats["action"]["clipped"] = int(over.sum())
            a = np.clip(a, -1.0, 1.0)
        return a.astype(np.float32), names, scale

    def _meta(
        self,
        i: int,
        a: int,
        b: int,
        ended_by: str,
        ticks: np.ndarray,
        pose_abs: np.ndarray,
        names: list[str],
        scale: list[float],
        success: bool,
        success_source: str,
        sources: dict[str, str],
    ) -> dict[str, Any]:
        m, opts = self.map, self.opts
        T = ticks.size - 1
        task = self.task or m.task or "real"
        meta: dict[str, Any] = {
            "task": task,
            "source": "real",
            "bag": self.bag_abs,
            "bag_storage": _storage(self.paths),
            "bag_sha256": self.digest,
            "bag_files_sha256": self.digests,
            "episode_index": i,
            "topic_map": str(m.path) if m.path is not None else None,
            "fps": opts.fps,
            "control_hz": opts.fps,
            "alignment_method": opts.method,
            "stream_methods": {
                role: self._method(role) for role in self.streams if role not in ("success", "boundary")
            },
            "staleness_s": opts.staleness_s,
            "on_stale": opts.on_stale,
            "action_names": names,
            "action_scale": scale,
            "state_names": list(schema.STATE_NAMES),
            "default_source": m.default_source.label,
            "topics": {role: st.topic for role, st in self.streams.items()},
            "stamps": {role: st.stamp for role, st in self.streams.items()},
            "boundary": {
                "mode": m.boundary.mode,
                "start_ns": int(a),
                "stop_ns": int(b),
                "ended_by": ended_by,
            },
            "t_start_ns": int(ticks[0]),
            "steps": T,
            "duration_s": (int(ticks[-1]) - int(ticks[0])) / _NS,
            "reset_pose_abs": pose_abs[0].tolist(),
            "success": success,
            "success_source": success_source,
            "terminated": success,
            "truncated": not success,
            **sources,
        }
        if m.task_description or (self.task is None and m.task):
            meta["task_description"] = m.task_description or m.task
        return meta


@dataclasses.dataclass(frozen=True)
class _BoundaryStream:
    """The boundary topic, shaped like a label spec for the resolver."""

    topic: str | None
    field: str | None
    stamp: str = "auto"
    method: str = "hold"


# ------------------------------------------------------------------------------------------------- API
def _as_map(topic_map: TopicMap | PathLike) -> TopicMap:
    return topic_map if isinstance(topic_map, TopicMap) else load_topic_map(topic_map)


def read_bag_episodes(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap | PathLike,
    *,
    fps: float | None = None,
    method: str | None = None,
    staleness_s: float | None = None,
    on_stale: str | None = None,
    task: str | None = None,
    progress: ProgressFn | None = None,
) -> tuple[list[BagEpisode], AlignmentReport]:
    """Read a bag as episodes aligned onto a control clock.

    Args:
        path: a ROS 1 ``.bag`` file (or a list of the split files of one recording), a ROS 2 bag directory
            (sqlite3 or MCAP storage), or a bare ``.mcap`` / ``.db3`` file.
        topic_map: a :class:`TopicMap` or the path of its TOML file.
        fps: control rate (Hz); default: the map's ``align.fps``, else 20.
        method: default sampling of numeric streams (``hold`` | ``nearest`` | ``average``); a stream's own
            ``method`` in the map wins. Default: the map's ``align.method``, else ``hold``.
        staleness_s: default oldest age (s) of a chosen sample at a tick; default: the map's, else 0.1.
        on_stale: ``error`` | ``drop_episode`` | ``hold``; default: the map's, else ``error``.
        task: task name recorded in each episode's metadata (default: the map's ``task``).
        progress: wraps the message iterator, given its length (for a progress bar).

    Returns:
        The kept episodes in bag order, and the :class:`AlignmentReport` (print it).

    Raises:
        BagReadError: the path is missing or not a readable bag.
        MissingTopicError, TopicTypeError, FieldPathError: the map names what the bag does not have.
        NoMessagesError, StaleStreamError, BoundaryError: the bag's content does not make an episode.
        ImageDecodeError: a camera's first frame of an episode does not decode.
        ConfigError: an option has an invalid value.
    """
    tm = _as_map(topic_map)
    opts = _Options.of(tm.align, fps, method, staleness_s, on_stale)
    return _BagEpisodes(path, tm, opts, task, progress).run()


def _log_stem(path: PathLike | Sequence[PathLike]) -> str:
    p = _bag_paths(path)[0]
    name = p.name[: -len(p.suffix)] if p.suffix else p.name
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "bag"


def write_bag_logs(episodes: Sequence[BagEpisode], out_dir: PathLike, *, stem: str) -> list[pathlib.Path]:
    """Write episodes as MCAP episode logs ``<stem>_ep<NNN>.mcap`` in ``out_dir`` (never overwriting).

    Every target is checked before the first is written, so a name clash writes nothing.
    """
    from shield_data.logs import EpisodeWriter

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    targets = [
        out / f"{stem}_ep{be.episode.meta.get('episode_index', k):03d}.mcap" for k, be in enumerate(episodes)
    ]
    for p in targets:
        if p.exists():
            raise LogExistsError(p)
    zeros = np.zeros(6)
    for be, p in zip(episodes, targets):
        ep = be.episode
        names = list(ep.meta["action_names"])
        with EpisodeWriter(p, meta_start=ep.meta, start_time_ns=int(ep.t_ns[0])) as log:
            log.write_state(int(ep.t_ns[0]), ep.pose_rel[0], ep.pose_abs[0], ep.velocity[0], ep.wrench[0])
            for k in range(ep.num_steps):
                # the commanded twist in SI is not known from a bag's normalised action: zeros
                log.write_step(int(ep.t_ns[k]), ep.action[k], names, zeros, ActionSource(int(ep.source[k])))
                log.write_label(
                    int(ep.t_ns[k + 1]), float(ep.reward[k]), bool(ep.terminated[k]), bool(ep.truncated[k])
                )
                j = k + 1
                log.write_state(int(ep.t_ns[j]), ep.pose_rel[j], ep.pose_abs[j], ep.velocity[j], ep.wrench[j])
            log.finish({"success": ep.success, "steps": ep.num_steps})
    return targets


def bag_to_logs(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap | PathLike,
    out_dir: PathLike,
    *,
    on_report: Callable[[AlignmentReport], None] | None = None,
    **kw: Any,
) -> list[pathlib.Path]:
    """Read a bag (see :func:`read_bag_episodes`, whose keyword arguments ``kw`` are) and write one MCAP
    episode log per episode into ``out_dir`` through :class:`~shield_data.logs.EpisodeWriter`, so bags and
    sim logs share one path afterwards (``shield-data convert``, ``view``, ``check``). Episode logs have
    no camera topics: the map's cameras are not written (use :func:`convert_bag` to keep them).

    Args:
        on_report: called with the alignment report before the logs are written (the CLI prints it).

    Returns:
        The logs written, ``<bag stem>_ep<NNN>.mcap`` with the episode's index within the bag.

    Raises:
        LogExistsError: a target log exists already (nothing is written).
    """
    episodes, report = read_bag_episodes(path, topic_map, **kw)
    if on_report is not None:
        on_report(report)
    return write_bag_logs(episodes, out_dir, stem=_log_stem(path))


def convert_bag(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap | PathLike,
    *,
    repo_id: str,
    root: PathLike,
    fps: float | None = None,
    method: str | None = None,
    staleness_s: float | None = None,
    on_stale: str | None = None,
    task: str | None = None,
    append: bool = False,
    progress: ProgressFn | None = None,
    on_report: Callable[[AlignmentReport], None] | None = None,
    command: str | None = None,
    image_mode: str = "video",
) -> ConvertReport:
    """Read a bag and write its episodes as a LeRobot v3 dataset at ``root`` (through ``write_episodes``).

    The map's cameras become ``observation.images.<name>`` features. Episodes the alignment dropped are
    listed in ``report.skipped``, and so are episodes an ``append`` finds already in the dataset (same bag
    sha256 and episode index).

    Args:
        repo_id, root: the dataset (``root`` must not exist unless ``append``).
        append: add the episodes to the existing dataset at ``root``.
        on_report: called with the alignment report before the dataset is written.
        command: the command line, recorded in the dataset's provenance.
        image_mode: camera frames as ``video`` (AV1) or lossless ``image`` (PNG) features.
        Other arguments: as for :func:`read_bag_episodes`.

    Returns:
        The :class:`~shield_data.converters.ConvertReport`.
    """
    from shield_data.converters.lerobot_writer import write_episodes

    tm = _as_map(topic_map)
    opts = _Options.of(tm.align, fps, method, staleness_s, on_stale)
    if not float(opts.fps).is_integer():
        raise ConfigError("fps", opts.fps, "a LeRobot dataset needs an integer frame rate")
    episodes, report = _BagEpisodes(path, tm, opts, task, progress).run()
    if on_report is not None:
        on_report(report)
    skipped = [(f"{report.bag}#episode{e.index}", e.dropped or "") for e in report.dropped]
    known: set[tuple[str, int]] = set()
    if append:
        from shield_data.converters.lerobot_writer import read_sidecar

        known = {
            (row.get("source_sha256"), row.get("source_episode")) for row in read_sidecar(pathlib.Path(root))
        }
    from shield_data.check import CheckReport, check_episode

    pairs = []
    for be in episodes:
        ep = be.episode
        key = (ep.meta["bag_sha256"], ep.meta["episode_index"])
        verdict = CheckReport(target=str(report.bag))
        check_episode(ep, f"{report.bag}#episode{key[1]}", verdict)
        if verdict.errors:
            skipped.append((f"{report.bag}#episode{key[1]}",
                            "; ".join(f"{f.check}: {f.message}" for f in verdict.errors)))
            continue
        if key in known:
            why = (
                f"duplicate: the dataset already holds episode {key[1]} of the bag with sha256 {key[0][:12]}…"
            )
            skipped.append((f"{report.bag}#episode{key[1]}", why))
            continue
        pairs.append((ep, {"source_bag": ep.meta["bag"], "source_sha256": key[0], "source_episode": key[1]}))
    if not pairs:
        raise BagError(report.bag, "no episodes to write: " + "; ".join(f"{p}: {w}" for p, w in skipped))
    names = list(pairs[0][0].meta["action_names"])
    out = write_episodes(
        pairs,
        repo_id=repo_id,
        root=pathlib.Path(root),
        fps=int(opts.fps),
        action_names=names,
        append=append,
        provenance={"collect": [], "convert_command": command},
        image_mode=image_mode,
    )
    out.skipped = skipped + list(out.skipped)
    from shield_data.converters.card import write_card

    write_card(pathlib.Path(root), repo_id)
    return out
