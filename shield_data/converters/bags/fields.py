"""Field paths of ROS messages: checked against the bag's type definitions, compiled into extractors."""

from __future__ import annotations

import dataclasses
import operator
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from shield_data.converters.bags.errors import BagReadError, FieldPathError, MissingTopicError, TopicTypeError
from shield_data.converters.topic_map import parse_field_path

__all__ = ["DEFAULT_FIELDS", "NUMERIC", "STRING", "WIDTH", "Extractor", "Leaf", "Resolver", "node_name"]

NUMERIC = frozenset(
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
STRING = frozenset({"string", "wstring"})

_POSE = "geometry_msgs/msg/Pose"
_TWIST = "geometry_msgs/msg/Twist"
DEFAULT_FIELDS: dict[str, dict[str, tuple[str, ...]]] = {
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
WIDTH = {"pose": 7, "velocity": 6, "wrench": 6}


def node_name(node: tuple) -> str:
    kind, arg = node
    if kind == 1:  # Nodetype.BASE: (type, string bound)
        return arg[0]
    if kind == 2:  # Nodetype.NAME: message type
        return arg
    sub, n = arg
    return f"{node_name(sub)}[{n if kind == 3 else ''}]"  # ARRAY (fixed) / SEQUENCE


@dataclasses.dataclass(frozen=True)
class Leaf:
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


class Extractor:
    """Compiled field paths of one stream: ``values(msg)`` returns its flat tuple or array."""

    def __init__(self, leaves: list[Leaf]) -> None:
        self.leaves = leaves
        widths = [leaf.width for leaf in leaves]
        self.width = None if any(w is None for w in widths) else sum(widths)  # type: ignore[misc]
        self.kind = "string" if any(leaf.base in STRING for leaf in leaves) else "numeric"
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


class Resolver:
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
        return ", ".join(f"{n} ({node_name(node)})" for n, node in self.ts.fielddefs[msgtype][1])

    def leaves(self, role: str, topic: str, msgtype: str, path: str) -> list[Leaf]:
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
                    why = (f"{steps_name(done)!r} is {node_name(node)}, which has no field {step!r}"
                           + ("; index it first, e.g. [0]" if kind in (3, 4) else ""))
                    raise FieldPathError(self.bag, role, topic, msgtype, path, why)
                fields = dict(self.ts.fielddefs[arg][1])
                if step not in fields:
                    where = f"{steps_name(done)!r} ({arg})" if done else arg
                    why = f"{where} has no field {step!r}; its fields are: {self.fields_of(arg)}"
                    raise FieldPathError(self.bag, role, topic, msgtype, path, why)
                node = fields[step]
            else:
                if kind not in (3, 4):
                    why = (f"{steps_name(done)!r} is {node_name(node)}, not an array; it cannot "
                           f"be indexed with [{step}]")
                    raise FieldPathError(self.bag, role, topic, msgtype, path, why)
                sub, n = arg
                if kind == 3 and step >= n:
                    why = f"index [{step}] is out of range: {steps_name(done)!r} has {n} elements"
                    raise FieldPathError(self.bag, role, topic, msgtype, path, why)
                node = sub
            done.append(step)
        return self._expand(role, topic, msgtype, path, tuple(done), node)

    def _expand(
        self, role: str, topic: str, msgtype: str, path: str, steps: tuple, node: tuple
    ) -> list[Leaf]:
        kind, arg = node
        if kind == 1:
            return [Leaf(steps, arg[0], False, 1)]
        if kind == 2:
            out: list[Leaf] = []
            for name, sub in self.ts.fielddefs[arg][1]:
                out.extend(self._expand(role, topic, msgtype, path, (*steps, name), sub))
            return out
        sub, n = arg
        if sub[0] == 1:
            return [Leaf(steps, sub[1][0], True, n if kind == 3 else None)]
        if kind == 3:
            out = []
            for i in range(n):
                out.extend(self._expand(role, topic, msgtype, path, (*steps, i), sub))
            return out
        why = (f"{steps_name(steps)!r} is a sequence of {node_name(sub)} messages of varying "
               f"length; pick one element, e.g. {steps_name(steps)}[0]")
        raise FieldPathError(self.bag, role, topic, msgtype, path, why)

    def extractor(
        self, role: str, topic: str, msgtype: str, paths: Sequence[str], *, numeric: bool
    ) -> Extractor:
        leaves: list[Leaf] = []
        for path in paths:
            got = self.leaves(role, topic, msgtype, path)
            bad = [leaf for leaf in got if leaf.base not in NUMERIC and (numeric or leaf.vector)]
            if bad:
                why = (f"{bad[0].name!r} is {bad[0].base}{'[]' if bad[0].vector else ''}, not a "
                       f"number{'' if numeric else ' or a string'}; the fields of {msgtype} are: "
                       f"{self.fields_of(msgtype)}")
                raise FieldPathError(self.bag, role, topic, msgtype, path, why)
            leaves.extend(got)
        return Extractor(leaves)

    def has_header(self, msgtype: str) -> bool:
        fields = dict(self.ts.fielddefs[msgtype][1])
        node = fields.get("header")
        return node is not None and node[0] == 2 and "stamp" in dict(self.ts.fielddefs[node[1]][1])


def steps_name(steps: Sequence[str | int]) -> str:
    return Leaf(tuple(steps), "", False, 1).name or "<message>"
