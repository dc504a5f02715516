"""A training run directory: where every file of a run lives, and its ``config.json`` (light: no torch).

``RunDir`` is the one owner of the names; the learner, the loops, the actor and validator processes, the
loaders, the model card and the report all take their paths from it::

    run/
      config.json  actor.safetensors  critic.safetensors  README.md   the run (what eval and card read)
      train_log.jsonl  progress.jsonl                                 metrics rows; progress events
      checkpoint/  state.json  learner_NNNNNNNNN.safetensors          what --resume continues from
                   best_actor.safetensors  best_validated_actor.safetensors
      online_logs/ episode_NNNNNN.mcap                                every online episode
      actors/      actor_ID.jsonl  actor_ID.log  validator.jsonl  validator.log
      live/        actor_spec.json  actor.safetensors  validation.safetensors  *.alive
      vae/                                                            the frozen encoder, for image modalities
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Callable
from typing import Any

from shield_data.errors import ConfigError, PolicyError, ShieldDataError

NOT_A_RUN = "not a training run directory (needs config.json and actor.safetensors)"
TRAIN_LOG = "train_log.jsonl"
"""Metrics of a run: one JSON line per offline chunk of updates, per online episode and per validation."""
PROGRESS_LOG = "progress.jsonl"
"""Progress events of a run, one ``progress.to_dict`` JSON line each (what ``train_population`` forwards)."""


class RunDir:
    """The paths of the run directory ``root`` (see the module doc)."""

    def __init__(self, root: pathlib.Path | str) -> None:
        self.root = root = pathlib.Path(root)
        self.config = root / "config.json"
        self.actor = root / "actor.safetensors"
        self.train_log = root / TRAIN_LOG
        self.progress_log = root / PROGRESS_LOG
        self.vae = root / "vae"
        self.checkpoint = ck = root / "checkpoint"
        self.state = ck / "state.json"
        self.best_window = ck / "best_actor.safetensors"
        """the actor weights that ended the best rolling window"""
        self.best_validated = ck / "best_validated_actor.safetensors"
        """the best-scoring weights of the validations during training"""
        self.online_logs = root / "online_logs"
        self.actors = root / "actors"
        self.validator_report = self.actors / "validator.jsonl"
        self.validator_log = self.actors / "validator.log"
        self.live = live = root / "live"
        self.actor_spec = live / "actor_spec.json"
        self.weights = live / "actor.safetensors"
        """the weights and control block the learner publishes to its actors"""
        self.learner_alive = live / "learner.alive"
        self.validation_request = live / "validation.safetensors"
        self.validator_alive = live / "validator.alive"

    def __repr__(self) -> str:
        return f"RunDir({str(self.root)!r})"

    def learner_state(self, steps: int) -> pathlib.Path:
        """The learner's full state at ``steps`` updates, in the checkpoint."""
        return self.checkpoint / f"learner_{steps:09d}.safetensors"

    def online_log(self, index: int) -> pathlib.Path:
        """The MCAP log of online episode ``index``."""
        from shield_data.sim_collect.collector import episode_log_name

        return self.online_logs / episode_log_name(index)

    def online_log_paths(self) -> list[pathlib.Path]:
        """Every online log, in episode order."""
        return sorted(self.online_logs.glob("episode_*.mcap"))

    @staticmethod
    def log_index(path: pathlib.Path) -> int:
        """The episode index of an online log's name."""
        return int(pathlib.Path(path).stem.split("_")[-1])

    def actor_report(self, actor_id: int) -> pathlib.Path:
        """Actor ``actor_id``'s report file: one JSON line per episode it finished."""
        return self.actors / f"actor_{actor_id}.jsonl"

    def actor_reports(self) -> list[pathlib.Path]:
        """Every actor's report file."""
        return sorted(self.actors.glob("actor_*.jsonl"))

    def actor_log(self, actor_id: int) -> pathlib.Path:
        """Actor ``actor_id``'s stdout and stderr."""
        return self.actors / f"actor_{actor_id}.log"

    def actor_alive(self, actor_id: int) -> pathlib.Path:
        """Actor ``actor_id``'s heartbeat file."""
        return self.live / f"actor_{actor_id}.alive"

    def read_config(self, *, flag: str | None = None, missing_ok: bool = False,
                    error: Callable[[pathlib.Path, str], ShieldDataError] | None = None) -> dict[str, Any]:
        """``config.json`` as a dict (``missing_ok``: {} where there is none yet, a run killed before its
        first checkpoint). When it cannot be read or is not a JSON object: a ``PolicyError`` naming the file,
        with ``flag`` (e.g. ``--resume``) a ``ConfigError`` of that flag, or ``error(path, why)``."""
        if missing_ok and not self.config.exists():
            return {}
        why = None
        try:
            cfg = json.loads(self.config.read_text())
        except (OSError, ValueError) as exc:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
            why = f"not readable as JSON ({exc})"
        else:
            if not isinstance(cfg, dict):
                why = "not a JSON object"
        if why is None:
            return cfg
        if error is not None:
            raise error(self.config, why)
        if flag is not None:
            raise ConfigError(flag, str(self.root), f"{self.config}: {why}")
        raise PolicyError(self.root, f"{self.config}: {why}")

    def run_config(self) -> dict[str, Any]:
        """The config of the training run here: a ``PolicyError`` unless the directory holds one."""
        if not is_run_dir(self.root):
            raise PolicyError(self.root, NOT_A_RUN)
        return self.read_config()


def is_run_dir(path: pathlib.Path | str) -> bool:
    """Whether ``path`` holds a training run (what the loaders read: ``config.json`` and ``actor.safetensors``)."""
    run = RunDir(path)
    return run.config.is_file() and run.actor.is_file()
