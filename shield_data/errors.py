"""Typed errors for shield-data: one base class, one subclass per stage, each carrying the offending value."""

from __future__ import annotations

import re

_WS = re.compile(r"\s*\n\s*")


def one_line(text: object, limit: int = 400) -> str:
    """``text`` on one line (inner line breaks become ``; ``), cut to ``limit`` characters: for wrapping a
    library's multi-line message (YAML parse errors, lerobot's compatibility notices) into ours."""
    flat = _WS.sub("; ", str(text).strip())
    return flat if len(flat) <= limit else flat[: limit - 1] + "…"


def _rebuild(cls: type, message: str, state: dict) -> ShieldDataError:
    err = cls.__new__(cls)
    Exception.__init__(err, message)
    err.__dict__.update(state)
    return err


class ShieldDataError(Exception):
    """Base of every error shield-data raises for a user's input or a file's content.

    Picklable with its message and fields (worker processes send them back to the parent). Renders on one
    line: a message that quotes a multi-line text (a topic list, a YAML error) is folded by :func:`one_line`
    (without a length cut, so nothing is lost)."""

    def __str__(self) -> str:
        return one_line(super().__str__(), limit=1 << 30)

    def __reduce__(self):
        return _rebuild, (type(self), str(self), dict(self.__dict__))


class ConfigError(ShieldDataError, ValueError):
    """A config field has an invalid value."""

    def __init__(self, field: str, value: object, why: str) -> None:
        self.field, self.value = field, value
        super().__init__(f"{field}={value!r}: {why}")


class UnknownTaskError(ConfigError):
    """The task name is not registered."""

    def __init__(self, task: str, known: list[str]) -> None:
        super().__init__("task", task, f"unknown task; known tasks: {', '.join(sorted(known))}")


class LogError(ShieldDataError):
    """An MCAP episode log is missing, unreadable, incomplete or lacks a required topic."""

    def __init__(self, path: object, why: str) -> None:
        self.path = path
        super().__init__(f"{path}: {why}")


class LogExistsError(LogError):
    """A writer refused to overwrite an existing file."""

    def __init__(self, path: object) -> None:
        super().__init__(path, "exists already, not overwriting")


class DatasetError(ShieldDataError):
    """A LeRobot dataset is missing, malformed or lacks a required feature."""

    def __init__(self, where: object, why: str) -> None:
        self.where = where
        super().__init__(f"{where}: {why}")


class PolicyError(ShieldDataError):
    """A policy spec or run directory cannot be loaded."""

    def __init__(self, spec: object, why: str) -> None:
        self.spec = spec
        super().__init__(f"policy {spec!s}: {why}")


class PhysicsError(ShieldDataError):
    """The simulation diverged (NaN, runaway velocity or deep penetration)."""
