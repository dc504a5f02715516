"""The results directory of ``shield-data reproduce``: its paths, and the few ways it is written and read.

``OUT/cells/CELL.json`` (a finished cell, written last), ``work/`` (logs, datasets, run directories),
``policies/`` (the selected actors), ``sweeps/``, ``plots/`` and the derived ``summary.json``, ``tables.md``,
``commands.md``. Every write goes through a temp name and a rename, and only where the content changes.
"""

from __future__ import annotations

import json
import os
import pathlib
import shutil
from collections.abc import Sequence
from typing import Any

from shield_data.files import write_atomic

CELLS_DIR, WORK_DIR, POLICIES_DIR, SWEEPS_DIR, PLOTS_DIR = "cells", "work", "policies", "sweeps", "plots"
SUMMARY, TABLES, COMMANDS = "summary.json", "tables.md", "commands.md"
POLICY_FILES = ("config.json", "actor.safetensors")
"""What ``eval --policy DIR`` reads of a run (``run_dir.is_run_dir``; a ``vae/`` is copied too where present)."""


def cell_result_path(out: pathlib.Path, name: str) -> pathlib.Path:
    return pathlib.Path(out) / CELLS_DIR / f"{name}.json"


def read_json(path: pathlib.Path) -> Any:
    return json.loads(pathlib.Path(path).read_text())


def load_cells(out: pathlib.Path) -> list[dict[str, Any]]:
    """Every finished cell's result under ``out``, by name."""
    return [read_json(p) for p in sorted((pathlib.Path(out) / CELLS_DIR).glob("*.json"))]


def write_if_changed(path: pathlib.Path, data: bytes | str) -> bool:
    """Write ``path`` through a temp name and a rename, only if its content changes; whether it was written."""
    path = pathlib.Path(path)
    raw = data.encode() if isinstance(data, str) else data
    if path.is_file() and path.read_bytes() == raw:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, raw)
    return True


def copy_dir(src: pathlib.Path, dst: pathlib.Path, names: Sequence[str]) -> None:
    """Copy ``names`` (and ``vae/`` if present) of ``src`` to ``dst`` through a temp sibling and a rename."""
    tmp = dst.with_name(f".{dst.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for n in names:
        shutil.copy2(src / n, tmp / n)
    if (src / "vae").is_dir():
        shutil.copytree(src / "vae", tmp / "vae")
    if dst.exists():  # left by a killed attempt of this unfinished cell
        shutil.rmtree(dst)
    os.replace(tmp, dst)


def copy_sweep(src: pathlib.Path, dst: pathlib.Path) -> None:
    """A sweep's JSON (and its plot, where there is one) into ``sweeps/``."""
    write_if_changed(dst, src.read_bytes())
    if src.with_suffix(".png").is_file():
        write_if_changed(dst.with_suffix(".png"), src.with_suffix(".png").read_bytes())
