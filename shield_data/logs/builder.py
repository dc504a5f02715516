"""The one builder of an Episode from state and step rows, and the validation of its metadata."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from shield_data import schema as S
from shield_data.episode import Episode
from shield_data.errors import LogError
from shield_data.logs.messages import camera_topic

# The log reader (rows decoded from MCAP messages) and the in-memory sink (rows as the collector wrote
# them) both end here, so an episode read back from its log and the one kept in memory take the same road,
# and a log's metadata is validated at the reader boundary instead of trusted.
__all__ = ["MAX_CONTROL_HZ", "build_episode", "merge_meta", "validate_meta"]

MAX_CONTROL_HZ = 10_000.0
"""The highest ``control_hz`` a log may declare: 10 kHz is beyond any robot controller's command rate,
and a rate read from metadata sizes arrays downstream (a dataset's ``fps``)."""


def merge_meta(start: Mapping[str, Any], end: Mapping[str, Any]) -> dict[str, Any]:
    """Episode metadata: what was known at the start, overridden by what was known at the end."""
    return {**start, **end}


def build_episode(
    where: object,
    meta: dict[str, Any],
    *,
    t_ns: Sequence[int],
    pose_rel: Any,
    pose_abs: Any | None,
    velocity: Any,
    wrench: Any,
    actions: Sequence[Any],
    action_names: Sequence[str],
    source: Sequence[int],
    reward: Sequence[float],
    terminated: Sequence[bool],
    truncated: Sequence[bool],
    images: Mapping[str, Sequence[np.ndarray]],
    complete: bool = True,
) -> Episode:
    """Stack aligned rows into an Episode and check its metadata against them.

    State rows (``t_ns``, ``pose_rel`` (6), ``pose_abs`` (7, or None when not recorded: NaN), ``velocity``,
    ``wrench`` (6 each), camera frames) number T+1; step rows (``actions``, ``source``, ``reward``,
    ``terminated``, ``truncated``) number T. The action width is that of the first action, else the number
    of ``action_names``.

    Raises:
        LogError: naming ``where``: rows of different lengths or widths, frames of different shapes, or
            metadata that disagrees with the rows (see :func:`validate_meta`).
    """
    n_states = len(t_ns)
    T = max(n_states - 1, 0)
    width = len(actions[0]) if len(actions) else len(action_names)
    for k, a in enumerate(actions):
        if len(a) != width:
            raise LogError(where, f"topic {S.TOPIC_ACTION} message {k} has {len(a)} values, "
                                  f"message 0 has {width}")
    frames: dict[str, np.ndarray] = {}
    for camera, rows in images.items():
        for k, frame in enumerate(rows):
            if frame.shape != rows[0].shape:
                raise LogError(where, f"topic {camera_topic(camera)} message {k} has shape {frame.shape}, "
                                      f"message 0 has {rows[0].shape}")
        frames[camera] = np.stack(rows) if len(rows) else np.zeros((0, 0, 0, 3), np.uint8)
    episode = Episode(
        meta=meta,
        t_ns=np.array(t_ns, dtype=np.int64),
        pose_rel=np.asarray(pose_rel, dtype=np.float64).reshape(-1, 6),
        pose_abs=(np.full((n_states, 7), np.nan) if pose_abs is None
                  else np.asarray(pose_abs, dtype=np.float64).reshape(-1, 7)),
        velocity=np.asarray(velocity, dtype=np.float64).reshape(-1, 6),
        wrench=np.asarray(wrench, dtype=np.float64).reshape(-1, 6),
        action=np.array(actions, dtype=np.float32).reshape(len(actions), width),
        source=np.array(source, dtype=np.int8),
        reward=np.array(reward, dtype=np.float32),
        terminated=np.array(terminated, dtype=bool),
        truncated=np.array(truncated, dtype=bool),
        complete=complete,
        images=frames,
    )
    try:
        episode.validate()
    except ValueError as exc:
        raise LogError(where, str(exc)) from None
    for camera, stack in frames.items():
        if len(stack) != T + 1:
            raise LogError(where, f"topic {camera_topic(camera)} has {len(stack)} frames, expected {T + 1}")
    validate_meta(where, meta, num_steps=episode.num_steps, action_width=width, complete=complete)
    return episode


# ------------------------------------------------------------------------------------ metadata checks
# Metadata read back from a file is JSON (Python int, float, bool, str, list); the in-memory sink sees
# what the collector put there, which may hold numpy scalars and tuples.
def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _bool_or_none(v: Any) -> str | None:
    return None if v is None or isinstance(v, (bool, np.bool_)) else "must be true, false or null"


def _str_or_none(v: Any) -> str | None:
    return None if v is None or isinstance(v, str) else "must be a string"


def _count(v: Any) -> str | None:
    return None if _is_int(v) and v >= 0 else "must be a non-negative integer"


def _int(v: Any) -> str | None:
    return None if _is_int(v) else "must be an integer"


def _seconds_or_none(v: Any) -> str | None:
    if v is None or (_is_number(v) and math.isfinite(v) and v >= 0):
        return None
    return "must be a finite non-negative number of seconds or null"


def _positive_seconds(v: Any) -> str | None:
    if _is_number(v) and math.isfinite(v) and v > 0:
        return None
    return "must be a finite positive number of seconds"


def _control_hz(v: Any) -> str | None:
    if _is_number(v) and math.isfinite(v) and 0 < v <= MAX_CONTROL_HZ:
        return None
    return f"must be a finite rate in (0, {MAX_CONTROL_HZ:g}] Hz"


def _names(v: Any) -> str | None:
    if isinstance(v, (list, tuple)) and all(isinstance(n, str) and n and "," not in n for n in v):
        return None
    return "must be a list of non-empty names without ','"


def _state_names(v: Any) -> str | None:
    if _names(v) is not None or len(v) != len(S.STATE_NAMES):
        return f"must be a list of the {len(S.STATE_NAMES)} state component names"
    return None


def _numbers(v: Any) -> str | None:
    if isinstance(v, (list, tuple)) and all(_is_number(x) and math.isfinite(x) for x in v):
        return None
    return "must be a list of finite numbers"


def _finite_number(v: Any) -> str | None:
    return None if _is_number(v) and math.isfinite(v) else "must be a finite number"


_FIELDS: dict[str, Callable[[Any], str | None]] = {
    # outcome flags (None: unknown, as bags without a success topic have it)
    "success": _bool_or_none,
    "aborted": _bool_or_none,
    "terminated": _bool_or_none,
    "truncated": _bool_or_none,
    "sim_fault": _bool_or_none,
    "workspace_exit": _bool_or_none,
    "force_limit": _bool_or_none,
    # identity
    "task": _str_or_none,
    "task_description": _str_or_none,
    "condition": _str_or_none,
    "policy": _str_or_none,
    "source": _str_or_none,
    "robot_type": _str_or_none,
    "modality": _str_or_none,
    "error": _str_or_none,
    "episode_index": _count,
    "seed": _int,
    # rates, counts and times
    "control_hz": _control_hz,
    "physics_dt": _positive_seconds,
    "steps": _count,
    "duration_s": _seconds_or_none,
    "insertion_time_s": _seconds_or_none,
    # layout
    "action_names": _names,
    "state_names": _state_names,
    # geometry read by the viewer and the dataset reader
    "reset_pose": _numbers,
    "nominal_pose": _numbers,
    "socket_pose": _numbers,
    "hole_size": _numbers,
    "clearance": _finite_number,
}
"""Episode metadata fields that later stages read, each with its check (a reason when the value is bad)."""


def validate_meta(where: object, meta: Mapping[str, Any], *, num_steps: int, action_width: int,
                  complete: bool = True) -> None:
    """Check the metadata fields later stages read: their types and ranges, and that ``action_names`` and
    ``steps`` agree with the messages. Unknown fields pass untouched.

    Raises:
        LogError: naming ``where``, the field and its value.
    """
    for field, check in _FIELDS.items():
        if field in meta:
            why = check(meta[field])
            if why is not None:
                raise LogError(where, f"metadata {field}={meta[field]!r}: {why}")
    names = meta.get("action_names")
    if names is not None and num_steps > 0 and len(names) != action_width:
        raise LogError(where, f"metadata action_names={names!r} has {len(names)} names but the actions on "
                              f"{S.TOPIC_ACTION} have {action_width} values")
    steps = meta.get("steps")
    if steps is not None and not meta.get("aborted"):
        # a complete log holds exactly its steps; a recovered prefix cannot hold more than were written
        if (steps != num_steps) if complete else (num_steps > steps):
            raise LogError(where, f"metadata steps={steps!r} disagrees with the {num_steps} whole steps "
                                  f"in the messages")
