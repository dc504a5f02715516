"""Where a running episode goes: the EpisodeSink interface, an in-memory sink and a fan-out."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Protocol, Self, runtime_checkable

import numpy as np

from shield_data.episode import Episode
from shield_data.errors import LogError
from shield_data.logs.builder import build_episode, merge_meta
from shield_data.schema import ActionSource

__all__ = ["EpisodeBuffer", "EpisodeSink", "FanOutSink", "check_time", "vector"]


@runtime_checkable
class EpisodeSink(Protocol):
    """Receives one episode as it runs, in the order a collector produces it.

    The collector writes every episode through this interface: :class:`~shield_data.logs.EpisodeWriter` is
    the MCAP sink, :class:`EpisodeBuffer` the in-memory one (it builds its episode with the builder the log
    reader uses), :class:`FanOutSink` writes to several.

    Usage::

        sink.write_state(t[0], pose_rel, pose_abs, vel, wrench)     # + write_image(t[0], rgb) per camera
        for k in range(T):
            sink.write_step(t[k], action, action_names, cmd_twist, source)
            sink.write_label(t[k + 1], reward, terminated, truncated)
            sink.write_state(t[k + 1], ...)
        sink.finish({"success": True, "steps": T})                  # {"aborted": True, ...} on failure

    ``finish`` is idempotent; after it no more messages may be written.
    """

    def write_state(self, t_ns: int, pose_rel6: Any, pose_abs7: Any, velocity6: Any, wrench6: Any) -> None:
        """The state at ``t_ns``: relative pose (m, rotvec rad), absolute pose (m, wxyz), twist, wrench."""

    def write_step(self, t_ns: int, action: Any, action_names: Sequence[str], cmd_twist6: Any,
                   source: ActionSource | str | int) -> None:
        """The action applied at ``t_ns`` (the stamp of the state it was chosen in)."""

    def write_image(self, t_ns: int, rgb: Any, camera: str = "wrist") -> None:
        """One uint8 (H, W, 3) camera frame of the state at ``t_ns``."""

    def write_label(self, t_ns: int, reward: float, terminated: bool, truncated: bool) -> None:
        """The labels of the transition that ends at ``t_ns`` (the next state's stamp)."""

    def finish(self, meta_end: Mapping[str, Any] | None = None) -> None:
        """End the episode with the metadata known at its end."""


def vector(value: Any, n: int, name: str) -> list[float]:
    """``value`` as n floats; ValueError naming ``name`` if its shape is not (n,)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr.tolist()


def check_time(t_ns: int) -> int:
    """``t_ns`` as an int; ValueError unless it is a non-negative integer number of nanoseconds."""
    if isinstance(t_ns, bool) or not isinstance(t_ns, (int, np.integer)) or t_ns < 0:
        raise ValueError(f"t_ns={t_ns!r} must be a non-negative integer number of nanoseconds")
    return int(t_ns)


def _array(value: Any, n: int, name: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)  # a copy: the caller may reuse its buffer
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    return arr


class EpisodeBuffer:
    """An in-memory :class:`EpisodeSink`: keeps the rows and builds the :class:`Episode` on ``finish``.

    The episode equals what :func:`~shield_data.logs.read_episode` builds from an MCAP log of the same
    writes, except that values are kept at full precision (the log stores the relative rotation as a
    quaternion and actions and rewards as float32, as here).

    Args:
        meta_start: episode metadata known at the start; ``finish``'s metadata is merged over it.
        where: how errors name this episode (the builder raises :class:`LogError` naming it).
    """

    def __init__(self, *, meta_start: Mapping[str, Any], where: object = "in-memory episode") -> None:
        self._meta_start = dict(meta_start)
        self._where = where
        self._t: list[int] = []
        self._pose_rel: list[np.ndarray] = []
        self._pose_abs: list[np.ndarray] = []
        self._vel: list[np.ndarray] = []
        self._wrench: list[np.ndarray] = []
        self._action: list[np.ndarray] = []
        self._names: list[str] = []
        self._source: list[int] = []
        self._reward: list[float] = []
        self._term: list[bool] = []
        self._trunc: list[bool] = []
        self._images: dict[str, list[np.ndarray]] = {}
        self._finished = False
        self.episode: Episode | None = None
        """The built episode, after a ``finish`` that did not abort."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if not self._finished:
            self.finish({} if exc is None else {"aborted": True, "error": f"{exc_type.__name__}: {exc}"})

    @property
    def finished(self) -> bool:
        return self._finished

    def _check_open(self) -> None:
        if self._finished:
            raise LogError(self._where, "sink is finished; no more messages can be written")

    def write_state(self, t_ns: int, pose_rel6: Any, pose_abs7: Any, velocity6: Any, wrench6: Any) -> None:
        self._check_open()
        t = check_time(t_ns)
        rel, ab = _array(pose_rel6, 6, "pose_rel6"), _array(pose_abs7, 7, "pose_abs7")
        vel, wr = _array(velocity6, 6, "velocity6"), _array(wrench6, 6, "wrench6")
        self._t.append(t)
        self._pose_rel.append(rel)
        self._pose_abs.append(ab)
        self._vel.append(vel)
        self._wrench.append(wr)

    def write_step(self, t_ns: int, action: Any, action_names: Sequence[str], cmd_twist6: Any,
                   source: ActionSource | str | int) -> None:
        self._check_open()
        check_time(t_ns)
        act = np.array(action, dtype=np.float32).reshape(-1)
        if len(action_names) != act.size:
            raise ValueError(
                f"action has {act.size} values but action_names has {len(action_names)}: {list(action_names)}"
            )
        vector(cmd_twist6, 6, "cmd_twist6")
        src = source if isinstance(source, ActionSource) else ActionSource.parse(source)
        self._action.append(act)
        self._names = list(action_names)
        self._source.append(int(src))

    def write_image(self, t_ns: int, rgb: Any, camera: str = "wrist") -> None:
        self._check_open()
        check_time(t_ns)
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"camera {camera!r}: frame must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        self._images.setdefault(camera, []).append(img)

    def write_label(self, t_ns: int, reward: float, terminated: bool, truncated: bool) -> None:
        self._check_open()
        check_time(t_ns)
        self._reward.append(float(reward))
        self._term.append(bool(terminated))
        self._trunc.append(bool(truncated))

    def finish(self, meta_end: Mapping[str, Any] | None = None) -> None:
        """Build :attr:`episode` from the rows (nothing is built when ``meta_end`` says ``aborted``).

        Raises:
            LogError: the rows or the metadata do not agree (see :func:`.builder.build_episode`).
        """
        if self._finished:
            return
        self._finished = True
        meta = merge_meta(self._meta_start, meta_end or {})
        if meta.get("aborted"):
            return
        n = len(self._t)
        self.episode = build_episode(
            self._where, meta, t_ns=self._t, pose_rel=self._pose_rel, pose_abs=self._pose_abs,
            velocity=self._vel, wrench=self._wrench, actions=self._action, action_names=self._names,
            source=self._source, reward=self._reward, terminated=self._term, truncated=self._trunc,
            images={cam: rows[:n] for cam, rows in self._images.items()},
        )


class FanOutSink:
    """An :class:`EpisodeSink` that passes every write to each of its sinks, in order.

    ``finish`` finishes every sink even when one of them raises, then raises the first error.
    """

    def __init__(self, *sinks: EpisodeSink) -> None:
        self.sinks = sinks

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.finish({} if exc is None else {"aborted": True, "error": f"{exc_type.__name__}: {exc}"})

    def write_state(self, t_ns: int, pose_rel6: Any, pose_abs7: Any, velocity6: Any, wrench6: Any) -> None:
        for s in self.sinks:
            s.write_state(t_ns, pose_rel6, pose_abs7, velocity6, wrench6)

    def write_step(self, t_ns: int, action: Any, action_names: Sequence[str], cmd_twist6: Any,
                   source: ActionSource | str | int) -> None:
        for s in self.sinks:
            s.write_step(t_ns, action, action_names, cmd_twist6, source)

    def write_image(self, t_ns: int, rgb: Any, camera: str = "wrist") -> None:
        for s in self.sinks:
            s.write_image(t_ns, rgb, camera)

    def write_label(self, t_ns: int, reward: float, terminated: bool, truncated: bool) -> None:
        for s in self.sinks:
            s.write_label(t_ns, reward, terminated, truncated)

    def finish(self, meta_end: Mapping[str, Any] | None = None) -> None:
        error: BaseException | None = None
        for s in self.sinks:
            try:
                s.finish(meta_end)
            except BaseException as exc:  # noqa: BLE001 -- every sink is finished, then the first error raised
                error = error or exc
        if error is not None:
            raise error


class TimedSink:
    """An :class:`EpisodeSink` that passes every write to ``sink`` and sums the CPU seconds they take
    (``cpu_s``): what logging an episode costs its process."""

    def __init__(self, sink: EpisodeSink, cpu_s: float = 0.0) -> None:
        self.sink, self.cpu_s = sink, cpu_s
        """``cpu_s``: seconds already spent on ``sink`` (opening it)"""

    def _timed(self, write: Any, *args: Any) -> None:
        t = time.process_time()
        try:
            write(*args)
        finally:
            self.cpu_s += time.process_time() - t

    def write_state(self, t_ns: int, pose_rel6: Any, pose_abs7: Any, velocity6: Any, wrench6: Any) -> None:
        self._timed(self.sink.write_state, t_ns, pose_rel6, pose_abs7, velocity6, wrench6)

    def write_step(self, t_ns: int, action: Any, action_names: Sequence[str], cmd_twist6: Any,
                   source: ActionSource | str | int) -> None:
        self._timed(self.sink.write_step, t_ns, action, action_names, cmd_twist6, source)

    def write_image(self, t_ns: int, rgb: Any, camera: str = "wrist") -> None:
        self._timed(self.sink.write_image, t_ns, rgb, camera)

    def write_label(self, t_ns: int, reward: float, terminated: bool, truncated: bool) -> None:
        self._timed(self.sink.write_label, t_ns, reward, terminated, truncated)

    def finish(self, meta_end: Mapping[str, Any] | None = None) -> None:
        self._timed(self.sink.finish, meta_end)
