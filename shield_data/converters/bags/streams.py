"""The mapped streams of a bag: which topic and fields each role reads, and its messages as read."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np

from shield_data.converters.bags.errors import FieldPathError, TopicTypeError
from shield_data.converters.bags.fields import DEFAULT_FIELDS, WIDTH, Extractor, Resolver
from shield_data.converters.bags.images import COMPRESSED_IMAGE, IMAGE, image_payload
from shield_data.converters.topic_map import TopicMap

__all__ = ["NS", "STATE_ROLES", "Stream", "mapped_specs", "plan_streams"]

NS = 1_000_000_000
STATE_ROLES = ("pose", "velocity", "wrench", "action")
"""The numeric streams sampled at every tick (the rest are labels, events and cameras)."""


@dataclasses.dataclass(frozen=True)
class _BoundaryStream:
    """The boundary topic, shaped like a label spec for the resolver."""

    topic: str | None
    field: str | None
    stamp: str = "auto"
    method: str = "hold"


@dataclasses.dataclass
class Stream:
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
            self.hdr_t.append(st.sec * NS + st.nanosec)
        if self.kind == "image":
            self.raw.append(image_payload(self.msgtype, msg))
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
                    bag,
                    self.role,
                    self.topic,
                    self.msgtype,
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
            self.rate_hz = NS / med if med > 0 else 0.0

    def count_in(self, a: int, b: int) -> int:
        return int(np.searchsorted(self.t, b, side="right") - np.searchsorted(self.t, a, side="left"))

    def span(self, t_ref: int) -> str:
        if not self.t.size:
            return "it has no messages"
        return (
            f"it has {self.t.size} messages from {(self.t[0] - t_ref) / NS:.3f} s to "
            f"{(self.t[-1] - t_ref) / NS:.3f} s"
        )


# ------------------------------------------------------------------------------------------- planning
def numeric_specs(m: TopicMap) -> list[tuple[str, Any]]:
    """(role, spec) of the numeric streams the map has."""
    return [(r, s) for r, s in zip(STATE_ROLES, (m.pose, m.velocity, m.wrench, m.action)) if s is not None]


def label_specs(m: TopicMap) -> list[tuple[str, Any]]:
    """(role, spec) of the label and event streams the map has (the boundary marker included)."""
    b = m.boundary
    marker = [("boundary", _BoundaryStream(b.topic, b.field))] if b.mode == "topic" else []
    labels = [(r, s) for r, s in (("correction", m.correction), ("reward", m.reward), ("success", m.success))]
    return [(r, s) for r, s in labels if s is not None] + marker


def mapped_specs(m: TopicMap) -> list[Any]:
    """Every spec with a topic the map reads: numeric streams, labels, the boundary marker, cameras."""
    return [s for _, s in numeric_specs(m)] + [s for _, s in label_specs(m)] + list(m.images)


def plan_streams(bag: str, res: Resolver, m: TopicMap) -> tuple[dict[str, Stream], dict[str, Extractor]]:
    """Resolve every mapped topic and field path against the bag's types: the empty streams to fill, by
    role, and the compiled extractors of the numeric and label streams."""
    streams: dict[str, Stream] = {}
    extractors: dict[str, Extractor] = {}

    def add(role: str, spec: Any, msgtype: str, ex: Extractor | None) -> None:
        header = res.has_header(msgtype)
        stamp = getattr(spec, "stamp", "auto")
        if stamp == "header" and not header:
            why = f"stamp = 'header' but {msgtype} has no header; its fields are: {res.fields_of(msgtype)}"
            raise FieldPathError(bag, role, spec.topic, msgtype, "header.stamp", why)
        st = Stream(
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
            extractors[role] = ex
        streams[role] = st

    for role, spec in numeric_specs(m):
        msgtype = res.msgtype(role, spec.topic)
        add(role, spec, msgtype, _numeric_extractor(bag, res, role, spec, msgtype))
    for role, spec in label_specs(m):
        msgtype = res.msgtype(role, spec.topic)
        add(role, spec, msgtype, _label_extractor(bag, res, role, spec, msgtype))
    for im in m.images:
        role = f"image:{im.name}"
        msgtype = res.msgtype(role, im.topic)
        if msgtype not in (IMAGE, COMPRESSED_IMAGE):
            raise TopicTypeError(bag, role, im.topic, msgtype, f"images read {IMAGE} or {COMPRESSED_IMAGE}")
        add(role, im, msgtype, None)
    return streams, extractors


def _numeric_extractor(bag: str, res: Resolver, role: str, spec: Any, msgtype: str) -> Extractor:
    paths = spec.fields or DEFAULT_FIELDS[role].get(msgtype)
    if paths is None:
        known = ", ".join(sorted(DEFAULT_FIELDS[role]))
        raise TopicTypeError(
            bag,
            role,
            spec.topic,
            msgtype,
            f"{role} reads {known} without configuration; for another type give "
            f'{role}.fields, e.g. fields = ["..."] from its fields: {res.fields_of(msgtype)}',
        )
    ex = res.extractor(role, spec.topic, msgtype, paths, numeric=True)
    want = WIDTH.get(role)
    if want is not None and ex.width is not None and ex.width != want:
        raise FieldPathError(
            bag,
            role,
            spec.topic,
            msgtype,
            ", ".join(paths),
            f"these fields hold {ex.width} values ({', '.join(ex.names(ex.width))}); "
            f"{role} needs {want}"
            + (
                " (position x,y,z then quaternion)"
                if role == "pose"
                else " (linear/force x,y,z then angular/torque x,y,z)"
            ),
        )
    return ex


def _label_extractor(bag: str, res: Resolver, role: str, spec: Any, msgtype: str) -> Extractor:
    field = spec.field or "data"
    if spec.field is None and "data" not in dict(res.ts.fielddefs[msgtype][1]):
        raise TopicTypeError(
            bag,
            role,
            spec.topic,
            msgtype,
            f"{role} reads std_msgs types (field 'data') without configuration; give "
            f"{role}.field, one of: {res.fields_of(msgtype)}",
        )
    ex = res.extractor(role, spec.topic, msgtype, [field], numeric=role != "boundary")
    if ex.width != 1:
        why = f"must name one value, it holds {ex.width or 'a sequence of'} values"
        raise FieldPathError(bag, role, spec.topic, msgtype, field, why)
    return ex
