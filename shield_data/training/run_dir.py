"""What makes a directory a training run (light: no torch), for the loaders and the model card."""

from __future__ import annotations

import pathlib

NOT_A_RUN = "not a training run directory (needs config.json and actor.safetensors)"


def is_run_dir(path: pathlib.Path) -> bool:
    """Whether ``path`` holds a training run (what ``ddpg.load_actor`` reads)."""
    path = pathlib.Path(path)
    return (path / "config.json").is_file() and (path / "actor.safetensors").is_file()
