"""A run's checkpoint: the learner's full state, the run state (``RunState`` as ``checkpoint/state.json``),
the curricula and the candidate weights, written so that ``shield-data train --resume RUN_DIR`` continues
after a kill -9; and the run's files (``actor.safetensors``, ``config.json``) beside it, so that the run
directory is always evaluable."""

from __future__ import annotations

import dataclasses
import json
import time
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from shield_data.errors import ConfigError, one_line
from shield_data.files import atomic_path, write_atomic
from shield_data.training.run_dir import RunDir
from shield_data.training.system.books import Books
from shield_data.training.system.budget import Budget
from shield_data.training.system.parts import Parts
from shield_data.training.system.state import RunState
from shield_data.training.system.validation import Selection


def check_resumable(run: RunDir) -> None:
    """Refuse ``--resume`` of a directory that holds no checkpoint of a run."""
    if not run.state.is_file() or not run.config.is_file():
        raise ConfigError("--resume", str(run.root), "holds no checkpoint of a training run (checkpoint/state.json "
                                                     "and config.json)")


class Checkpoints:
    """Saving and loading the checkpoint of one run."""

    def __init__(self, run: RunDir, parts: Parts, state: RunState, books: Books, selection: Selection,
                 budget: Budget) -> None:
        self.run, self.parts, self.state = run, parts, state
        self.books, self.selection, self.budget = books, selection, budget

    def save(self, extra: dict[str, Any]) -> None:
        """Learner state + run state (+ the current actor and ``config.json`` with ``extra``)."""
        t = time.process_time()
        ck = self.run.checkpoint
        ck.mkdir(parents=True, exist_ok=True)
        learner, st = self.parts.learner, self.state
        st.curriculum = self.parts.curriculum.state_dict()
        st.recent = list(self.books.recent)
        self.budget.fold()
        path = self.run.learner_state(learner.steps)
        learner.save_state(path)
        for state, file in ((self.selection.best_state, self.run.best_window),
                            (self.selection.validated_state, self.run.best_validated)):
            if state is not None:
                with atomic_path(file) as tmp:
                    save_file({k: v.contiguous() for k, v in state.items()}, str(tmp))
        write_atomic(self.run.state, json.dumps({"learner": path.name, **dataclasses.asdict(st)}))
        for old in ck.glob("learner_*.safetensors"):
            if old.name != path.name:
                old.unlink(missing_ok=True)
        learner.save(self.run.root, extra)
        self.budget.save_s = time.process_time() - t

    def load(self) -> None:
        """The last checkpoint into the run state, the learner, the curricula, the window and the candidates."""
        run = self.run
        try:
            data = json.loads(run.state.read_text())
            name = data.pop("learner")
            self.state.load(data)
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ConfigError("--resume", str(run.root), f"{run.state}: not a checkpoint state this "
                                                         f"version reads ({type(exc).__name__}: {exc})") from None
        try:
            self.parts.learner.restore_state(run.checkpoint / name)
        except (OSError, SafetensorError, KeyError, ValueError, RuntimeError) as exc:
            raise ConfigError("--resume", str(run.root), f"{run.checkpoint / name}: not a learner state this run "
                                                         f"can restore ({type(exc).__name__}: {one_line(exc, 300)})") from None
        self.parts.curriculum.load_state_dict(self.state.curriculum)
        self.books.recent.extend(self.state.recent)
        if run.best_window.is_file():
            self.selection.best_state = load_file(str(run.best_window))
        if run.best_validated.is_file():
            self.selection.validated_state = load_file(str(run.best_validated))
