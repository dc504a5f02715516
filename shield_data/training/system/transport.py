"""What moves between the learner and its actors, with no pickle anywhere (paper Fig. 1).

* **Weights and control** go learner -> actors as one safetensors file, written to a temp name and swapped
  in by rename (``WeightStore``): the actor's tensors plus, in its metadata, the weight version, the
  learner's step count and a JSON control block (the curriculum's reset options, the corrections left,
  a stop flag). An actor never sees a half-written file.
* **Transitions** go actors -> learner through the MCAP episode logs that every online episode is written
  to anyway; each actor appends one JSON line per finished episode to its own report file
  (``ReportWriter``), which the learner follows (``ReportTail``) to know which logs are complete.
* **Liveness**: each process touches a heartbeat file (``Heartbeat``); a stale heartbeat past a deadline
  means a stalled or dead process.
"""

from __future__ import annotations

import json
import os
import pathlib
import time
from typing import Any

import torch
from safetensors.torch import load, save

from shield_data.errors import ShieldDataError
from shield_data.files import write_atomic


class TransportError(ShieldDataError):
    """A transport file that cannot be read: names the file and the fault."""

    def __init__(self, path: pathlib.Path, why: str) -> None:
        self.path, self.why = path, why
        super().__init__(f"{path}: {why}")


class WeightStore:
    """The published actor weights of a run (``live/actor.safetensors``): ``publish`` on the learner side,
    ``poll`` on the actor side (None until the file changes)."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = pathlib.Path(path)
        self._seen: tuple[int, int] | None = None

    def publish(self, state: dict[str, torch.Tensor], *, version: int, learner_steps: int,
                control: dict[str, Any]) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        data = save({k: v.detach().contiguous() for k, v in state.items()},
                    metadata={"version": str(version), "learner_steps": str(learner_steps),
                              "control": json.dumps(control)})
        write_atomic(self.path, data)

    def publish_control(self, control: dict[str, Any]) -> None:
        """Re-publish the current weights with a new control block (e.g. the stop flag)."""
        got = self.read()
        if got is None:
            return
        state, meta = got
        self.publish(state, version=meta["version"], learner_steps=meta["learner_steps"],
                     control={**meta["control"], **control})

    def read(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
        """The current weights and their metadata (version, learner_steps, control); None if none yet."""
        try:
            data = self.path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            header_len = int.from_bytes(data[:8], "little")
            meta = json.loads(data[8:8 + header_len]).get("__metadata__", {})
            state = load(data)
            return state, {"version": int(meta["version"]), "learner_steps": int(meta["learner_steps"]),
                           "control": json.loads(meta["control"])}
        except (ValueError, KeyError, json.JSONDecodeError) as exc:
            raise TransportError(self.path, f"not a published weight file: {type(exc).__name__}: {exc}") from exc

    def poll(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]] | None:
        """The weights if the file changed since the last poll, else None."""
        try:
            st = os.stat(self.path)
        except FileNotFoundError:
            return None
        key = (st.st_ino, st.st_mtime_ns)
        if key == self._seen:
            return None
        got = self.read()
        self._seen = key
        return got


class ReportWriter:
    """An actor's report file: one JSON line per finished episode, flushed and fsynced per line."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "a", encoding="utf-8")

    def write(self, row: dict[str, Any]) -> None:
        self._fh.write(json.dumps(row) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        self._fh.close()


class LineTail:
    """Follows a JSON-lines file that another process appends to: each ``lines`` call returns the complete
    lines added since the last (a line still being written waits for the next call; no file yet: none)."""

    def __init__(self, path: pathlib.Path) -> None:
        self.path, self.offset = pathlib.Path(path), 0

    def lines(self) -> list[bytes]:
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.offset)
                data = fh.read()
        except FileNotFoundError:
            return []
        end = data.rfind(b"\n") + 1
        self.offset += end
        return data[:end].splitlines()


class ReportTail(LineTail):
    """Follows a report file: each ``read`` returns the rows of the complete lines added since the last."""

    def read(self) -> list[dict[str, Any]]:
        rows = []
        for i, line in enumerate(self.lines()):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError as exc:
                raise TransportError(self.path, f"report line {i + 1} after offset is not JSON: {exc}") from exc
        return rows


def read_reports(path: pathlib.Path) -> list[dict[str, Any]]:
    """Every complete row of a report file (a torn last line, from a kill, is ignored)."""
    return ReportTail(path).read()


class Heartbeat:
    """A file whose modification time says a process is alive; ``beat`` at most every ``period_s``."""

    def __init__(self, path: pathlib.Path, period_s: float = 0.5) -> None:
        self.path, self.period_s = pathlib.Path(path), period_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._last = 0.0
        self.beat(force=True)

    def beat(self, force: bool = False) -> None:
        now = time.monotonic()
        if force or now - self._last >= self.period_s:
            self.path.touch()
            self._last = now

    @staticmethod
    def age(path: pathlib.Path) -> float:
        """Seconds since ``path`` was last touched (inf if it does not exist)."""
        try:
            return max(0.0, time.time() - os.stat(path).st_mtime)
        except FileNotFoundError:
            return float("inf")
