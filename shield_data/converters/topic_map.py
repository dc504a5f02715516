"""Topic maps: which topics and fields of a user's ROS bag become an Episode's state, action and labels.

A topic map is a TOML file (see ``docs/topic-map.md`` and ``examples/topic_map_ur5e.toml``) loaded by
:func:`load_topic_map` into a frozen :class:`TopicMap`. Every section validates its own keys in
``__post_init__`` and raises :class:`TopicMapError` naming the key (``action.scale``) and its value; a key
no section knows is refused with the list of the keys it does know, so a typo never passes silently.
Whether the topics and field paths exist is checked against the bag itself (``converters.bags``).
"""

from __future__ import annotations

import dataclasses
import enum
import math
import pathlib
import re
import tomllib
import types
import typing
from collections.abc import Mapping
from typing import Any, ClassVar

from shield_data.errors import ConfigError, one_line
from shield_data.schema import ActionSource

__all__ = [
    "ALIGN_METHODS",
    "BOUNDARY_MODES",
    "ON_STALE",
    "ActionSpec",
    "AlignSpec",
    "BoundarySpec",
    "ImageSpec",
    "LabelSpec",
    "PoseSpec",
    "StreamSpec",
    "SuccessSpec",
    "TopicMap",
    "TopicMapError",
    "TypesSpec",
    "VelocitySpec",
    "load_topic_map",
    "parse_field_path",
]

ALIGN_METHODS = ("hold", "nearest", "average")
"""How a stream is sampled at a control tick: the last sample at or before it, the nearest sample, or the
mean of the samples in the control period ending at it (hold when the period has none)."""
ON_STALE = ("error", "drop_episode", "hold")
"""What a tick whose chosen sample is older than ``staleness_s`` does: raise, drop the episode, or keep
the held value (and count it in the report)."""
BOUNDARY_MODES = ("topic", "gap", "whole")
STAMP_SOURCES = ("auto", "header", "log")
"""Which time a message has: ``header.stamp`` (``auto``: when the type has a header and the stamps are
non-zero), or the time the recorder logged it."""
VELOCITY_FRAMES = ("base", "tool", "reset")
QUATERNION_ORDERS = ("xyzw", "wxyz")

DEFAULT_FPS = 20
MAX_FPS = 10_000.0
"""The highest control rate a map (or ``--fps``) may ask for; the bag's own streams bound it further."""
DEFAULT_METHOD = "hold"
DEFAULT_STALENESS_S = 0.1
DEFAULT_ON_STALE = "error"

_SEGMENT = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")


class TopicMapError(ConfigError):
    """A topic map key has an invalid value, is unknown, or the file cannot be read."""

    def __init__(self, field: str, value: object, why: str, *, path: object = None) -> None:
        self.path, self.why = path, why
        super().__init__(field, value, why)
        if path is not None:
            self.args = (f"{path}: {self.args[0]}",)


def parse_field_path(path: str) -> tuple[str | int, ...]:
    """Split a field path such as ``pose.position`` or ``status[0].values[2]`` into names and indices.

    Raises:
        ValueError: the path is empty or a segment is not ``name`` or ``name[i]...``.
    """
    if not isinstance(path, str) or not path.strip():
        raise ValueError(f"field path {path!r} is empty")
    steps: list[str | int] = []
    for segment in path.strip().split("."):
        m = _SEGMENT.match(segment)
        if m is None:
            raise ValueError(f"field path {path!r}: segment {segment!r} is not 'name' or 'name[i]'")
        steps.append(m.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    return tuple(steps)


# ------------------------------------------------------------------------------------------ helpers
def _fail(section: str, key: str, value: object, why: str) -> TopicMapError:
    return TopicMapError(f"{section}.{key}" if section else key, value, why)


def _choice(section: str, key: str, value: object, choices: tuple[str, ...], *, optional: bool) -> None:
    if value is None and optional:
        return
    if value not in choices:
        raise _fail(section, key, value, f"expected one of {list(choices)}")


def _positive(
    section: str, key: str, value: object, *, optional: bool = True, allow_inf: bool = True
) -> None:
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0 or math.isnan(value):
        raise _fail(
            section, key, value, "must be a positive number" + (" (inf for no limit)" if allow_inf else "")
        )
    if not allow_inf and math.isinf(value):
        raise _fail(section, key, value, "must be finite")


def _topic(section: str, value: object) -> None:
    if not isinstance(value, str) or not value.strip():
        raise _fail(section, "topic", value, "must be a non-empty topic name such as '/ur5e/tcp_pose'")


def _paths(section: str, key: str, value: object) -> tuple[str, ...] | None:
    """Normalise ``fields``: a list of paths, or one string of comma-separated paths."""
    if value is None:
        return None
    items = value.split(",") if isinstance(value, str) else value
    if not isinstance(items, (list, tuple)) or not items:
        raise _fail(
            section, key, value, "must be a non-empty list of field paths (or one comma-separated string)"
        )
    out = []
    for item in items:
        try:
            parse_field_path(item)
        except ValueError as exc:
            raise _fail(section, key, value, str(exc)) from None
        out.append(item.strip())
    return tuple(out)


def _path(section: str, key: str, value: object) -> str | None:
    if value is None:
        return None
    try:
        parse_field_path(value)  # type: ignore[arg-type]
    except ValueError as exc:
        raise _fail(section, key, value, str(exc)) from None
    return str(value).strip()


_ONE_OR_MANY: dict[str, tuple[tuple[type, ...], str]] = {
    "fields": ((str,), "a list of field paths or one comma-separated string"),
    "start": ((str, bool, int), "a string, boolean or integer, or a list of them"),
    "stop": ((str, bool, int), "a string, boolean or integer, or a list of them"),
}
"""Keys that take one value or a list of them: the types of the one value, and what the key takes."""


def _type_ok(value: object, hint: Any) -> bool:
    """Whether a parsed TOML value has the type a field's annotation names (sections check themselves)."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return True
    if origin is typing.Union or origin is types.UnionType:
        return any(_type_ok(value, arg) for arg in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        (item, *_) = typing.get_args(hint) or (Any,)
        return isinstance(value, (list, tuple)) and all(_type_ok(v, item) for v in value)
    if origin is Mapping or origin is dict:
        key, item = typing.get_args(hint) or (Any, Any)
        return isinstance(value, Mapping) and all(
            _type_ok(k, key) and _type_ok(v, item) for k, v in value.items()
        )
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return isinstance(value, str)  # by name in a file (``demo``); the enum itself from code
    return True


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin is typing.Union or origin is types.UnionType:
        return " or ".join(_describe(a) for a in typing.get_args(hint) if a is not type(None))
    if origin is tuple:
        (item, *_) = typing.get_args(hint) or (Any,)
        return "a list" + ("" if item is Any else f" of {_describe(item).removeprefix('a ')}s")
    if origin is Mapping or origin is dict:
        _, item = typing.get_args(hint) or (Any, Any)
        return "a table" + ("" if item is Any else f" of {_describe(item).removeprefix('a ')}s")
    if isinstance(hint, type) and issubclass(hint, enum.Enum):
        return "a string"
    return {bool: "true or false", float: "a number", str: "a string"}.get(hint, str(hint))


def _toml_kind(value: object) -> str:
    if isinstance(value, bool):
        return "a boolean"
    for kind, name in ((int, "an integer"), (float, "a float"), (str, "a string"), (Mapping, "a table")):
        if isinstance(value, kind):
            return name
    return "an array" if isinstance(value, (list, tuple)) else type(value).__name__


def _check_types(cls: type, section: str, table: Mapping[str, Any]) -> None:
    """Every key of a parsed table has its field's type: a file's values are never trusted by type (an
    integer ``default_source`` would otherwise pass as an ``ActionSource`` number)."""
    hints = typing.get_type_hints(cls)
    for key, value in table.items():
        hint = hints.get(key)
        if hint is None:
            continue
        one, want = _ONE_OR_MANY.get(key, ((), _describe(hint)))
        if isinstance(value, one) or _type_ok(value, hint):
            continue
        if isinstance(value, (list, tuple, Mapping)):
            kinds = sorted({_toml_kind(v) for v in (value.values() if isinstance(value, Mapping) else value)})
            raise _fail(section, key, value, f"must be {want}; it holds {' and '.join(kinds) or 'nothing'}")
        raise _fail(section, key, value, f"must be {want}, not {_toml_kind(value)}")


# ------------------------------------------------------------------------------------------ sections
@dataclasses.dataclass(frozen=True)
class StreamSpec:
    """A numeric stream sampled onto the control clock (the base of pose, velocity, wrench and action).

    Attributes:
        topic: the bag topic.
        fields: field paths whose values, flattened in order, make the stream's vector; ``None`` takes the
            defaults of a known message type (e.g. ``wrench.force``, ``wrench.torque`` of WrenchStamped).
        method: ``hold`` | ``nearest`` | ``average``; ``None`` uses the alignment default.
        staleness_s: the oldest a chosen sample may be at a tick; ``None`` uses the alignment default.
        on_stale: ``error`` | ``drop_episode`` | ``hold``; ``None`` uses the alignment default.
        stamp: ``auto`` | ``header`` | ``log``.
    """

    section: ClassVar[str] = "stream"

    topic: str
    fields: tuple[str, ...] | None = None
    method: str | None = None
    staleness_s: float | None = None
    on_stale: str | None = None
    stamp: str = "auto"

    def __post_init__(self) -> None:
        s = self.section
        _topic(s, self.topic)
        object.__setattr__(self, "fields", _paths(s, "fields", self.fields))
        _choice(s, "method", self.method, ALIGN_METHODS, optional=True)
        _positive(s, "staleness_s", self.staleness_s)
        _choice(s, "on_stale", self.on_stale, ON_STALE, optional=True)
        _choice(s, "stamp", self.stamp, STAMP_SOURCES, optional=False)


@dataclasses.dataclass(frozen=True)
class PoseSpec(StreamSpec):
    """The TCP pose: 7 values, position (m) then a quaternion in ``quaternion_order``, base frame.

    The episode's first aligned pose is its reset pose: ``pose_rel`` is expressed in that frame.
    """

    section: ClassVar[str] = "pose"

    quaternion_order: str = "xyzw"

    def __post_init__(self) -> None:
        super().__post_init__()
        _choice(self.section, "quaternion_order", self.quaternion_order, QUATERNION_ORDERS, optional=False)


@dataclasses.dataclass(frozen=True)
class VelocitySpec(StreamSpec):
    """The TCP twist: 6 values, linear (m/s) then angular (rad/s).

    Attributes:
        frame: the frame the twist is expressed in: ``base`` (rotated into the reset frame), ``tool``
            (the current TCP frame, rotated through the aligned pose) or ``reset`` (kept as is).
    """

    section: ClassVar[str] = "velocity"

    frame: str = "base"

    def __post_init__(self) -> None:
        super().__post_init__()
        _choice(self.section, "frame", self.frame, VELOCITY_FRAMES, optional=False)


@dataclasses.dataclass(frozen=True)
class WrenchSpec(StreamSpec):
    """The wrist wrench: 6 values, force (N) then torque (N*m), sensor frame (kept as is)."""

    section: ClassVar[str] = "wrench"


@dataclasses.dataclass(frozen=True)
class ActionSpec(StreamSpec):
    """The action applied at each control tick, normalised as ``value / scale`` (clipped to [-1, 1]).

    Attributes:
        names: one name per action value (default: the leaf field names, e.g. ``linear.x``).
        scale: the SI value that maps to 1: one number for all, or one per value.
        clip: clip the normalised action to [-1, 1] (the count of clipped values is reported).
    """

    section: ClassVar[str] = "action"

    names: tuple[str, ...] | None = None
    scale: float | tuple[float, ...] = 1.0
    clip: bool = True

    def __post_init__(self) -> None:
        super().__post_init__()
        s = self.section
        if self.names is not None:
            names = self.names
            if (
                not isinstance(names, (list, tuple))
                or not names
                or not all(isinstance(n, str) and n for n in names)
            ):
                raise _fail(s, "names", names, "must be a non-empty list of non-empty strings")
            if any("," in n for n in names) or len(set(names)) != len(names):
                raise _fail(s, "names", names, "names must be unique and must not contain ','")
            object.__setattr__(self, "names", tuple(names))
        scale = self.scale
        values = scale if isinstance(scale, (list, tuple)) else [scale]
        if not values:
            raise _fail(s, "scale", scale, "must be a positive number or a list of them")
        for v in values:
            _positive(s, "scale", v, optional=False, allow_inf=False)
        if isinstance(scale, (list, tuple)):
            object.__setattr__(self, "scale", tuple(float(v) for v in scale))
            if self.names is not None and len(self.names) != len(scale):
                raise _fail(s, "scale", scale, f"has {len(scale)} values but names has {len(self.names)}")
        else:
            object.__setattr__(self, "scale", float(scale))
        if not isinstance(self.clip, bool):
            raise _fail(s, "clip", self.clip, "must be true or false")


@dataclasses.dataclass(frozen=True)
class LabelSpec:
    """A scalar stream read at ticks: the correction flag or the reward.

    Attributes:
        topic: the bag topic.
        field: the field path of the value (default ``data``, as in std_msgs Bool/Float32/Float64/Int*).
        method: ``hold`` | ``nearest`` | ``average`` (default ``hold``); no staleness limit applies.
        stamp: ``auto`` | ``header`` | ``log``.
    """

    section: ClassVar[str] = "label"

    topic: str
    field: str | None = None
    method: str = "hold"
    stamp: str = "auto"

    def __post_init__(self) -> None:
        s = self.section
        _topic(s, self.topic)
        object.__setattr__(self, "field", _path(s, "field", self.field))
        _choice(s, "method", self.method, ALIGN_METHODS, optional=False)
        _choice(s, "stamp", self.stamp, STAMP_SOURCES, optional=False)


@dataclasses.dataclass(frozen=True)
class CorrectionSpec(LabelSpec):
    """The correction (teleop takeover) flag: a true value at tick k makes step k a CORRECTION."""

    section: ClassVar[str] = "correction"


@dataclasses.dataclass(frozen=True)
class RewardSpec(LabelSpec):
    """The reward: the value at tick k+1 labels the transition k -> k+1."""

    section: ClassVar[str] = "reward"


@dataclasses.dataclass(frozen=True)
class SuccessSpec:
    """Episode success: the last value published between the episode's start and ``grace_s`` after its end.

    Attributes:
        topic: the bag topic (std_msgs Bool or any type with ``field``).
        field: field path of the flag (default ``data``).
        grace_s: how long after the last tick a success message still counts (s).
        stamp: ``auto`` | ``header`` | ``log``.
    """

    section: ClassVar[str] = "success"

    topic: str
    field: str | None = None
    grace_s: float = 0.5
    stamp: str = "auto"

    def __post_init__(self) -> None:
        s = self.section
        _topic(s, self.topic)
        object.__setattr__(self, "field", _path(s, "field", self.field))
        if (
            isinstance(self.grace_s, bool)
            or not isinstance(self.grace_s, (int, float))
            or not 0 <= self.grace_s < math.inf
        ):
            raise _fail(s, "grace_s", self.grace_s, "must be a finite number >= 0")
        _choice(s, "stamp", self.stamp, STAMP_SOURCES, optional=False)


@dataclasses.dataclass(frozen=True)
class ImageSpec:
    """A camera stream (sensor_msgs Image or CompressedImage) sampled at the T+1 state ticks.

    Attributes:
        name: the camera's name in ``BagEpisode.images``.
        topic: the bag topic.
        method: ``hold`` | ``nearest``.
        staleness_s, on_stale: as for numeric streams; ``None`` uses the alignment default.
        stamp: ``auto`` | ``header`` | ``log``.
    """

    section: ClassVar[str] = "images"

    name: str
    topic: str
    method: str = "hold"
    staleness_s: float | None = None
    on_stale: str | None = None
    stamp: str = "auto"

    def __post_init__(self) -> None:
        s = self.section
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9_\-]+", self.name or ""):
            raise _fail(s, "name", self.name, "must be a non-empty name of letters, digits, '_' or '-'")
        _topic(s, self.topic)
        _choice(s, "method", self.method, ("hold", "nearest"), optional=False)
        _positive(s, "staleness_s", self.staleness_s)
        _choice(s, "on_stale", self.on_stale, ON_STALE, optional=True)
        _choice(s, "stamp", self.stamp, STAMP_SOURCES, optional=False)


@dataclasses.dataclass(frozen=True)
class BoundarySpec:
    """Where episodes start and stop in the bag.

    Attributes:
        mode: ``topic`` (marker messages), ``gap`` (a gap in the pose stream longer than ``gap_s``) or
            ``whole`` (the bag is one episode).
        topic: the marker topic (mode ``topic``): std_msgs String, Bool or an integer type.
        field: field path of the marker value (default ``data``).
        start, stop: marker values that start / stop an episode (defaults: ``"start"`` / ``"stop"`` for
            strings, true / false for Bool, 1 / 0 for integers). A start while an episode is open ends it
            and opens the next.
        gap_s: the pose-stream gap that splits episodes (mode ``gap``, s).
        min_duration_s: episodes shorter than this are dropped (and reported).
    """

    section: ClassVar[str] = "boundary"

    mode: str = "whole"
    topic: str | None = None
    field: str | None = None
    start: tuple[Any, ...] | None = None
    stop: tuple[Any, ...] | None = None
    gap_s: float = 0.5
    min_duration_s: float = 0.0

    def __post_init__(self) -> None:
        s = self.section
        _choice(s, "mode", self.mode, BOUNDARY_MODES, optional=False)
        if self.mode == "topic":
            _topic(s, self.topic)
        elif self.topic is not None:
            raise _fail(s, "topic", self.topic, f"is only read with mode = 'topic' (mode is {self.mode!r})")
        object.__setattr__(self, "field", _path(s, "field", self.field))
        for key in ("start", "stop"):
            value = getattr(self, key)
            if value is None:
                continue
            values = tuple(value) if isinstance(value, (list, tuple)) else (value,)
            if not values or not all(isinstance(v, (str, bool, int)) for v in values):
                raise _fail(s, key, value, "must be a string, bool or integer, or a list of them")
            object.__setattr__(self, key, values)
        if self.start is not None and self.stop is not None and set(self.start) & set(self.stop):
            raise _fail(s, "stop", self.stop, f"shares values with start={list(self.start)}")
        _positive(s, "gap_s", self.gap_s, optional=False, allow_inf=False)
        if (
            isinstance(self.min_duration_s, bool)
            or not isinstance(self.min_duration_s, (int, float))
            or not 0 <= self.min_duration_s < math.inf
        ):
            raise _fail(s, "min_duration_s", self.min_duration_s, "must be a finite number >= 0")


@dataclasses.dataclass(frozen=True)
class AlignSpec:
    """Defaults of the alignment onto the control clock (keyword arguments of the readers override them).

    Attributes:
        fps: control rate (Hz): ticks run from an episode's first pose stamp to its last.
        method: default sampling method of numeric streams and images.
        staleness_s: default oldest age of a chosen sample at a tick (s); ``inf`` for no limit.
        on_stale: default reaction to a stale tick.
    """

    section: ClassVar[str] = "align"

    fps: float = DEFAULT_FPS
    method: str = DEFAULT_METHOD
    staleness_s: float = DEFAULT_STALENESS_S
    on_stale: str = DEFAULT_ON_STALE

    def __post_init__(self) -> None:
        s = self.section
        _positive(s, "fps", self.fps, optional=False, allow_inf=False)
        if self.fps > MAX_FPS:
            raise _fail(
                s, "fps", self.fps, f"must be at most {MAX_FPS:g} Hz (a control rate, not a sensor's)"
            )
        _choice(s, "method", self.method, ALIGN_METHODS, optional=False)
        _positive(s, "staleness_s", self.staleness_s, optional=False)
        _choice(s, "on_stale", self.on_stale, ON_STALE, optional=False)

    @property
    def period_ns(self) -> float:
        return 1e9 / self.fps


@dataclasses.dataclass(frozen=True)
class TypesSpec:
    """Message types for bags that do not embed their definitions (ROS 2 sqlite3 bags before Iron).

    Attributes:
        store: the rosbags type store of the standard types (``ros2_humble``, ``ros2_jazzy``, ...).
        definitions: custom type name (``pkg/msg/Name``) -> ``.msg`` or ``.idl`` file, relative to the map.
    """

    section: ClassVar[str] = "types"

    store: str = "ros2_humble"
    definitions: Mapping[str, str] = dataclasses.field(default_factory=dict)

    def __post_init__(self) -> None:
        from rosbags.typesys import Stores

        known = [x.value for x in Stores if x.value != "empty"]
        if self.store not in known:
            raise _fail(self.section, "store", self.store, f"expected one of {known}")
        if not isinstance(self.definitions, Mapping):
            raise _fail(self.section, "definitions", self.definitions, "must be a table of type name -> file")
        for name, file in self.definitions.items():
            if not re.fullmatch(r"[A-Za-z0-9_]+/(msg/)?[A-Za-z0-9_]+", name):
                raise _fail(self.section, f"definitions.{name}", file, "type names look like 'pkg/msg/Name'")
            if not isinstance(file, str) or not file.endswith((".msg", ".idl")):
                raise _fail(
                    self.section, f"definitions.{name}", file, "must be a path to a .msg or .idl file"
                )
        object.__setattr__(self, "definitions", dict(self.definitions))


@dataclasses.dataclass(frozen=True)
class TopicMap:
    """Which bag topics and fields become an Episode (see ``docs/topic-map.md``).

    Attributes:
        pose: the TCP pose stream (required).
        action: the action stream (required).
        velocity: the TCP twist; ``None`` derives it from the aligned pose by backward differences.
        wrench: the wrist wrench; ``None`` writes zeros (and ``meta["wrench_source"] = "absent"``).
        correction: the correction flag; ``None`` gives every step ``default_source``.
        reward: the reward; ``None`` rewards the last step 1 when the episode succeeded.
        success: the success flag; ``None`` takes success as ``last reward > 0``.
        images: camera streams, returned beside the episode.
        boundary: where episodes start and stop.
        align: alignment defaults.
        types: message types for bags without embedded definitions.
        task: task name recorded in the episode metadata (a ``task=`` argument overrides it).
        task_description: the language task of a LeRobot dataset (default: ``task``).
        default_source: the source of steps without a correction (``demo`` for teleoperated bags,
            ``agent`` for policy rollouts).
        assume_success: with neither ``success`` nor ``reward`` mapped, count every episode as a success
            (teleoperated demonstrations that were only recorded when they worked).
        path: the TOML file the map was loaded from (relative ``types.definitions`` resolve against it).
    """

    pose: PoseSpec
    action: ActionSpec
    velocity: VelocitySpec | None = None
    wrench: WrenchSpec | None = None
    correction: CorrectionSpec | None = None
    reward: RewardSpec | None = None
    success: SuccessSpec | None = None
    images: tuple[ImageSpec, ...] = ()
    boundary: BoundarySpec = dataclasses.field(default_factory=BoundarySpec)
    align: AlignSpec = dataclasses.field(default_factory=AlignSpec)
    types: TypesSpec = dataclasses.field(default_factory=TypesSpec)
    task: str | None = None
    task_description: str | None = None
    default_source: ActionSource = ActionSource.DEMO
    assume_success: bool = False
    path: pathlib.Path | None = None

    def __post_init__(self) -> None:
        for key, cls in (("pose", PoseSpec), ("action", ActionSpec)):
            if not isinstance(getattr(self, key), cls):
                raise TopicMapError(key, getattr(self, key), f"a [{key}] section is required")
        try:
            object.__setattr__(self, "default_source", ActionSource.parse(self.default_source))
        except ValueError as exc:
            raise TopicMapError("default_source", self.default_source, str(exc)) from None
        if self.default_source == ActionSource.CORRECTION:
            raise TopicMapError(
                "default_source",
                "correction",
                "use 'demo' or 'agent'; corrections come from the [correction] flag",
            )
        images = tuple(self.images)
        names = [im.name for im in images]
        if len(set(names)) != len(names):
            raise TopicMapError("images.name", names, "camera names must be unique")
        object.__setattr__(self, "images", images)
        if not isinstance(self.assume_success, bool):
            raise TopicMapError("assume_success", self.assume_success, "must be true or false")
        for key in ("task", "task_description"):
            value = getattr(self, key)
            if value is not None and (not isinstance(value, str) or not value.strip()):
                raise TopicMapError(key, value, "must be a non-empty string")

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, path: str | pathlib.Path | None = None) -> TopicMap:
        """Build a map from parsed TOML; raises :class:`TopicMapError` naming the key and the file."""
        try:
            return cls._from_dict(data, path=None if path is None else pathlib.Path(path))
        except TopicMapError as exc:
            if path is None or exc.path is not None:
                raise
            raise TopicMapError(exc.field, exc.value, exc.why, path=path) from None

    @classmethod
    def _from_dict(cls, data: Mapping[str, Any], *, path: pathlib.Path | None) -> TopicMap:
        sections: dict[str, type] = {
            "pose": PoseSpec,
            "action": ActionSpec,
            "velocity": VelocitySpec,
            "wrench": WrenchSpec,
            "correction": CorrectionSpec,
            "reward": RewardSpec,
            "success": SuccessSpec,
            "boundary": BoundarySpec,
            "align": AlignSpec,
            "types": TypesSpec,
        }
        scalars = ("task", "task_description", "default_source", "assume_success")
        allowed = [*scalars, *sections, "images"]
        if not isinstance(data, Mapping):
            raise TopicMapError("<top level>", type(data).__name__, "must be a TOML table")
        for key in data:
            if key not in allowed:
                raise TopicMapError(key, data[key], f"unknown key; a topic map has {allowed}")
        kwargs: dict[str, Any] = {k: data[k] for k in scalars if k in data}
        _check_types(cls, "", kwargs)
        for key, spec_cls in sections.items():
            if key in data:
                kwargs[key] = _section(spec_cls, key, data[key])
        if "images" in data:
            images = data["images"]
            if not isinstance(images, list):
                raise TopicMapError(
                    "images", images, "must be an array of tables: [[images]] name = ... topic = ..."
                )
            kwargs["images"] = tuple(_section(ImageSpec, f"images[{i}]", im) for i, im in enumerate(images))
        for key in ("pose", "action"):
            if key not in kwargs:
                raise TopicMapError(key, None, f"a [{key}] section with a topic is required")
        return cls(**kwargs, path=path)

    def resolve(self, relative: str) -> pathlib.Path:
        """A path from the map (``types.definitions``) resolved against the map file's directory."""
        p = pathlib.Path(relative).expanduser()
        if not p.is_absolute() and self.path is not None:
            p = self.path.parent / p
        return p


def _section(cls: type, name: str, table: object) -> Any:
    if not isinstance(table, Mapping):
        raise TopicMapError(name, table, f"must be a table ([{name}] with keys)")
    names = [f.name for f in dataclasses.fields(cls)]
    for key in table:
        if key not in names:
            raise TopicMapError(
                f"{name}.{key}", table[key], f"unknown key; [{name.split('[')[0]}] has {names}"
            )
    kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in table.items()}
    try:
        _check_types(cls, name, kwargs)
        return cls(**kwargs)
    except TypeError as exc:  # a required key is missing
        missing = [
            f.name
            for f in dataclasses.fields(cls)
            if f.default is dataclasses.MISSING
            and f.default_factory is dataclasses.MISSING
            and f.name not in table
        ]
        raise TopicMapError(
            f"{name}.{missing[0] if missing else '?'}", None, f"is required ({exc})"
        ) from None
    except TopicMapError as exc:
        if name.startswith("images["):  # name the array element, not just the section
            raise TopicMapError(exc.field.replace("images.", f"{name}.", 1), exc.value, exc.why) from None
        raise


def load_topic_map(path: str | pathlib.Path) -> TopicMap:
    """Read a topic map TOML file.

    Raises:
        TopicMapError: the file is missing, is not TOML, or a key is unknown or has an invalid value; the
            message names the file and the key.
    """
    path = pathlib.Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise TopicMapError("path", str(path), f"cannot read the topic map: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise TopicMapError(
            "path", str(path), f"not valid TOML: not UTF-8 text (byte {raw[exc.start]:#04x} on line {line})"
        ) from None
    try:
        data = tomllib.loads(text)
    except (
        tomllib.TOMLDecodeError,
        ValueError,
        RecursionError,
    ) as exc:  # any decoding problem names the file
        raise TopicMapError("path", str(path), f"not valid TOML: {one_line(exc)}") from None
    return TopicMap.from_dict(data, path=path.resolve())
