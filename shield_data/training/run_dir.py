"""What makes a directory a training run (light: no torch), for the loaders and the model card."""

from __future__ import annotations

import json
import pathlib
from typing import Any

from shield_data.errors import ConfigError, PolicyError

NOT_A_RUN = "not a training run directory (needs config.json and actor.safetensors)"


def is_run_dir(path: pathlib.Path) -> bool:
    """Whether ``path`` holds a training run (what ``ddpg.load_actor`` reads)."""
    path = pathlib.Path(path)
    return (path / "config.json").is_file() and (path / "actor.safetensors").is_file()


def read_run_config(run_dir: pathlib.Path, *, flag: str | None = None) -> dict[str, Any]:
    """A run's ``config.json`` as a dict. When it cannot be read or is not a JSON object: a ``PolicyError``
    naming the file, or with ``flag`` (e.g. ``--resume``) a ``ConfigError`` of that flag."""
    path = pathlib.Path(run_dir) / "config.json"
    why = None
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        why = f"{path}: not readable as JSON ({exc})"
    else:
        if not isinstance(cfg, dict):
            why = f"{path}: not a JSON object"
    if why is not None:
        raise PolicyError(run_dir, why) if flag is None else ConfigError(flag, str(run_dir), why)
    return cfg
