"""Typed errors of the bag importer: each names the bag, and one line says what the bag has instead."""

from __future__ import annotations

import difflib
from collections.abc import Mapping

from shield_data.errors import ShieldDataError

__all__ = [
    "BagError",
    "BagReadError",
    "BoundaryError",
    "FieldPathError",
    "ImageDecodeError",
    "MissingTopicError",
    "NoMessagesError",
    "StaleStreamError",
    "TopicTypeError",
]

LISTED_TOPICS = 16
"""At most this many of a bag's topics are named in one error message (the rest are counted)."""


class BagError(ShieldDataError):
    """A bag cannot be read as episodes with the given topic map; the message names the bag."""

    def __init__(self, bag: object, why: str) -> None:
        self.bag = bag
        super().__init__(f"{bag}: {why}")


class BagReadError(BagError):
    """The path is missing, is not a bag, or the bag is corrupt or lacks a message definition."""


class MissingTopicError(BagError):
    """A mapped topic is not in the bag; the message lists (the first of) the bag's topics with their types.

    ``available`` holds every topic of the bag with its type.
    """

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
            f"{len(available)} topics: {list_topics(available, counts)}",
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


def list_topics(
    available: Mapping[str, str], counts: Mapping[str, int] | None = None, limit: int = LISTED_TOPICS
) -> str:
    """``/a (pkg/msg/A, 10 msgs), /b (...)`` on one line: the first ``limit`` topics, then a count."""
    if not available:
        return "(none)"
    names = sorted(available)
    items = [
        f"{t} ({available[t] or '<several types>'}"
        + (f", {counts[t]} msgs)" if counts and t in counts else ")")
        for t in names[:limit]
    ]
    more = f", and {len(names) - limit} more" if len(names) > limit else ""
    return ", ".join(items) + more
