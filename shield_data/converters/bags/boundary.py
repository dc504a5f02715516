"""Episode boundaries in a bag: marker messages, gaps in the pose stream, or the whole bag."""

from __future__ import annotations

from typing import Any

import numpy as np

from shield_data.converters.bags.errors import BoundaryError
from shield_data.converters.bags.fields import STRING, Extractor
from shield_data.converters.bags.streams import NS, Stream
from shield_data.converters.topic_map import BoundarySpec, TopicMap

__all__ = ["segments"]


def segments(
    bag: str, topic_map: TopicMap, pose: Stream, boundary: Stream | None, extractor: Extractor | None
) -> list[tuple[int, int, str]]:
    """(start ns, stop ns, ended by) of every episode: ``boundary`` and its ``extractor`` are the marker
    stream (mode ``topic``), else ``None``.

    Raises:
        BoundaryError: the markers start no episode (the message lists the values the topic has).
    """
    b: BoundarySpec = topic_map.boundary
    t = pose.t
    if b.mode == "whole":
        return [(int(t[0]), int(t[-1]), "bag_end")]
    if b.mode == "gap":
        cuts = np.flatnonzero(np.diff(t) > b.gap_s * NS)
        starts = np.concatenate([[0], cuts + 1])
        ends = np.concatenate([cuts, [t.size - 1]])
        return [
            (int(t[s]), int(t[e]), "gap" if k < len(starts) - 1 else "bag_end")
            for k, (s, e) in enumerate(zip(starts, ends))
        ]
    assert boundary is not None and extractor is not None  # mode "topic" maps a marker stream
    st = boundary
    leaf = extractor.leaves[0]
    if leaf.base in STRING:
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
    found: list[tuple[int, int, str]] = []
    open_at: int | None = None
    seen: dict[Any, int] = {}
    for tm, (value,) in zip(st.t.tolist(), st.v):
        key = norm(value.item() if isinstance(value, np.generic) else value)
        seen[key] = seen.get(key, 0) + 1
        if key in starts:
            if open_at is not None:
                found.append((open_at, tm, "next_start"))
            open_at = tm
        elif key in stops and open_at is not None:
            found.append((open_at, tm, "stop"))
            open_at = None
    if open_at is not None:
        found.append((open_at, max(int(t[-1]), open_at), "bag_end"))
    if not found:
        values = ", ".join(f"{k!r} x{n}" for k, n in list(seen.items())[:10]) or "no messages"
        raise BoundaryError(
            bag,
            f"boundary topic {st.topic!r} ({st.msgtype}) starts no episode: "
            f"start values {list(start)}, stop values {list(stop)}; the topic has "
            f"{values}",
        )
    return found
