"""Files written whole or not at all: through a hidden temp sibling and an atomic rename, so a crash or a
``kill -9`` leaves the previous version of a file (or none), never a torn one.

    write_atomic(run / "config.json", json.dumps(cfg))
    with atomic_path(run / "actor.safetensors") as tmp:   # for writers that take a path
        save_file(tensors, str(tmp))
"""

from __future__ import annotations

import contextlib
import os
import pathlib
from collections.abc import Iterator

__all__ = ["atomic_path", "write_atomic"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """A temp sibling of ``path`` (``.NAME.PID.tmp``) for the block to write; renamed over ``path`` when the
    block ends, removed if it raises. The process id keeps two writers of one file apart."""
    path = pathlib.Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_atomic(path: str | os.PathLike, data: bytes | str) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` through :func:`atomic_path`."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
