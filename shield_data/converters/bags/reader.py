"""Bag I/O: the paths of a bag, rosbags' ``AnyReader`` behind one boundary, message types, digests.

Every error rosbags (or sqlite, yaml, struct, a codec) raises for a bad bag becomes a one-line
:class:`BagReadError` naming the bag here, so nothing past this module sees a foreign exception.
"""

from __future__ import annotations

import hashlib
import pathlib
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

from shield_data.converters.bags.errors import BagReadError, FieldPathError
from shield_data.converters.pipeline import file_sha256
from shield_data.converters.topic_map import TopicMap, TopicMapError
from shield_data.errors import ShieldDataError, one_line

__all__ = ["BagReader", "PathLike", "ProgressFn", "bag_digest", "bag_paths", "reader_paths", "storage_kind"]

PathLike = str | pathlib.Path
ProgressFn = Callable[[Iterator, int], Iterator]
"""Wraps the message iterator of a bag, given the number of messages it will yield (e.g. with tqdm)."""


def _foreign(exc: BaseException) -> str:
    """A foreign exception as ``Type: message`` on one line (rosbags' YAML errors span several)."""
    return one_line(f"{type(exc).__name__}: {exc}")


# ------------------------------------------------------------------------------------------- paths
def bag_paths(path: PathLike | Sequence[PathLike]) -> list[pathlib.Path]:
    if isinstance(path, (str, pathlib.Path)):
        return [pathlib.Path(path)]
    paths = [pathlib.Path(p) for p in path]
    if not paths:
        raise BagReadError("<no path>", "no bag path given")
    if len(paths) > 1 and any(p.suffix != ".bag" for p in paths):
        raise BagReadError(paths, "several paths must all be split ROS 1 .bag files of one recording")
    return paths


def describe_missing(p: pathlib.Path) -> str:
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


def reader_paths(paths: list[pathlib.Path]) -> list[pathlib.Path]:
    """Check the paths look like bags (a directory without metadata.yaml but one storage file reads it)."""
    out = []
    for p in paths:
        if not p.exists():
            raise BagReadError(p, describe_missing(p))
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


def storage_kind(paths: list[pathlib.Path]) -> str:
    p = paths[0]
    if p.suffix == ".bag":
        return "ros1"
    files = [c.suffix for c in p.iterdir()] if p.is_dir() else [p.suffix]
    return "ros2-mcap" if ".mcap" in files else "ros2-sqlite3" if ".db3" in files else "ros2"


def bag_digest(bag: str, paths: list[pathlib.Path]) -> tuple[dict[str, str], str]:
    """sha256 of every file of the bag, and one digest over them (the single file's own for one file)."""
    files: list[tuple[str, pathlib.Path]] = []
    try:
        for p in paths:
            if p.is_dir():
                files.extend(
                    (f.relative_to(p.parent).as_posix(), f) for f in sorted(p.rglob("*")) if f.is_file()
                )
            else:
                files.append((p.name, p))
        digests = {name: file_sha256(f) for name, f in files}
    except OSError as exc:
        raise BagReadError(bag, f"cannot read the bag's files: {exc.strerror or exc}") from None
    if len(digests) == 1:
        return digests, next(iter(digests.values()))
    h = hashlib.sha256("".join(f"{n}\0{d}\n" for n, d in sorted(digests.items())).encode())
    return digests, h.hexdigest()


# ------------------------------------------------------------------------------------------- types
def type_closure(name: str, sources: Mapping[str, Any], have: Mapping[str, Any], out: dict[str, Any]) -> None:
    if name in out or name in have or name not in sources:
        return
    out[name] = sources[name]
    for _, node in sources[name][1]:
        while node[0] in (3, 4):
            node = node[1][0]
        if node[0] == 2:
            type_closure(node[1], sources, have, out)


def complete_types(reader: Any, topic_map: TopicMap, topics: Sequence[str]) -> None:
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
        except Exception as exc:  # noqa: BLE001 -- rosbags' parsers raise their own errors
            raise TopicMapError(
                f"types.definitions.{name}", str(p), f"not a valid definition: {exc}", path=topic_map.path
            ) from None
    store = get_typestore(Stores(topic_map.types.store)).fielddefs
    merged = {**store, **sources}
    add: dict[str, Any] = {}
    for name in needed:
        type_closure(name, merged, have, add)
    if add:
        reader.typestore.register(add)


# ------------------------------------------------------------------------------------------ reader
class BagReader:
    """An open bag (``with BagReader(paths, bag, topic_map) as r``): topics, types, messages.

    Opening, listing and reading all go through rosbags' ``AnyReader``; whatever it raises for a bad bag
    (a truncated ``.bag``, a ``metadata.yaml`` that is not YAML, a missing ``.db3``, a corrupt chunk) is
    raised as a one-line :class:`BagReadError` naming the bag.
    """

    def __init__(self, paths: list[pathlib.Path], bag: str, topic_map: TopicMap) -> None:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.bag = bag
        try:
            checked = reader_paths(paths)
            ros1 = all(p.suffix == ".bag" for p in checked)
            default = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores(topic_map.types.store))
            self._reader = AnyReader(checked, default_typestore=default)
            self._reader.open()
            self.topics = {name: (info.msgtype or "") for name, info in self._reader.topics.items()}
            self.counts = {name: int(info.msgcount) for name, info in self._reader.topics.items()}
            self.start_time = int(self._reader.start_time) if self.topics else 0
        except ShieldDataError:
            raise
        except Exception as exc:  # noqa: BLE001 -- reader, typesys, sqlite, yaml, struct errors
            self.close()
            raise BagReadError(bag, f"cannot read the bag: {_foreign(exc)}") from None

    def __enter__(self) -> BagReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        reader = getattr(self, "_reader", None)
        if reader is not None and getattr(reader, "isopen", False):
            try:
                reader.close()
            except Exception:  # noqa: BLE001,S110 -- closing a broken bag must not hide the first error
                pass

    @property
    def typestore(self) -> Any:
        return self._reader.typestore

    def complete_types(self, topic_map: TopicMap, topics: Sequence[str]) -> None:
        """Register the types of ``topics`` that the bag does not define (see :func:`complete_types`)."""
        complete_types(self._reader, topic_map, topics)

    def read(self, streams: Mapping[str, Any], progress: ProgressFn | None = None) -> None:
        """Feed every message of the streams' topics, in log-time order, to ``stream.add(log_t, msg)``."""
        reader = self._reader
        by_topic: dict[str, list[Any]] = {}
        for st in streams.values():
            by_topic.setdefault(st.topic, []).append(st)
        t_log, current = 0, None
        try:
            conns = [c for c in reader.connections if c.topic in by_topic]
            total = sum(self.counts.get(t, 0) for t in by_topic)
            it: Iterator = reader.messages(connections=conns)
            if progress is not None:
                it = progress(it, total)
            for conn, t_log, raw in it:
                current = None
                msg = reader.deserialize(raw, conn.msgtype)
                for current in by_topic[conn.topic]:
                    current.add(t_log, msg)
        except (IndexError, AttributeError) as exc:  # a [i] past the end of a sequence in this message
            if current is None:
                raise BagReadError(
                    self.bag, f"cannot read messages (after log time {t_log} ns): {_foreign(exc)}"
                ) from None
            raise FieldPathError(
                self.bag,
                current.role,
                current.topic,
                current.msgtype,
                ", ".join(current.names),
                f"message at log time {t_log} ns: {type(exc).__name__}: {exc}",
            ) from None
        except ShieldDataError:
            raise
        except Exception as exc:  # noqa: BLE001 -- corrupt chunks: reader, serde, struct, codec errors
            raise BagReadError(
                self.bag, f"cannot read messages (after log time {t_log} ns): {_foreign(exc)}"
            ) from None
