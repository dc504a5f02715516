"""Build a rerun recording (``.rrd`` file and/or live viewer) of one ``Episode``, with a default blueprint.

Usage::

    from shield_data.viz import record_episode

    record_episode(episode, pathlib.Path("episode_000003.rrd"))  # then: rerun episode_000003.rrd
    record_episode(episode, None, spawn=True)  # straight into a local viewer

Layout of the recording (entity paths are the constants below):

* ``plots/wrench/<force_x..torque_z>``, ``plots/velocity/<vel_x..vel_rz>``, ``plots/pose/<rel_x..rel_rz>``
  -- one scalar series per state component, T+1 points (steps 0..T).
* ``plots/action/<name>``, ``plots/reward``, ``plots/action_source`` (0 agent, 1 demo, 2 correction) and
  ``plots/correction`` (1 during correction steps, else 0) -- T points (steps 0..T-1).
* ``episode/action_source`` -- a ``StateChange`` lane (agent / demo / correction) at every source change.
* ``episode/events`` -- ``TextLog`` lines: episode start/end, source changes, correction starts/ends,
  terminated/truncated.
* ``episode/metadata`` -- static ``TextDocument`` (markdown summary plus the metadata as JSON).
* ``world`` (base frame, z up): ``world/tcp_path`` (line strips coloured by action source),
  ``world/tcp`` (per-step transform, axes and a point), ``world/socket`` (hole outline at
  ``meta["socket_pose"]``), ``world/reset_pose`` and ``world/nominal_pose`` points when given.

Two timelines: ``step`` (sequence; state k and action k share step k) and ``time`` (duration since the
episode's first state, from ``Episode.t_ns``). Step labels (reward, terminated, truncated) describe the
transition k -> k+1 and sit at step k, as in the LeRobot dataset.
"""

from __future__ import annotations

import json
import os
import pathlib
import uuid
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from shield_data.episode import Episode
from shield_data.errors import ConfigError, ShieldDataError
from shield_data.schema import (
    ACTION_NAMES_XYZRZ,
    POSE_NAMES,
    VEL_NAMES,
    WRENCH_NAMES,
    ActionSource,
)

# ------------------------------------------------------------------------------------------ names
TIMELINE_STEP = "step"
TIMELINE_TIME = "time"

PLOTS = "plots"
PLOTS_WRENCH = "plots/wrench"
PLOTS_VELOCITY = "plots/velocity"
PLOTS_POSE = "plots/pose"
PLOTS_ACTION = "plots/action"
PLOT_REWARD = "plots/reward"
PLOT_SOURCE = "plots/action_source"
PLOT_CORRECTION = "plots/correction"

WORLD = "world"
WORLD_TCP = "world/tcp"
WORLD_TCP_PATH = "world/tcp_path"
WORLD_SOCKET = "world/socket"
WORLD_RESET = "world/reset_pose"
WORLD_NOMINAL = "world/nominal_pose"

EPISODE_METADATA = "episode/metadata"
EPISODE_EVENTS = "episode/events"
EPISODE_SOURCE = "episode/action_source"

# Units of the state components, index-aligned with the schema name lists.
WRENCH_UNITS = ["N"] * 3 + ["N·m"] * 3
VEL_UNITS = ["m/s"] * 3 + ["rad/s"] * 3
POSE_UNITS = ["m"] * 3 + ["rad"] * 3

# Away from red/green/blue, which the 3-D view uses for the x/y/z axes.
SOURCE_COLORS = {
    ActionSource.AGENT: (220, 220, 220),
    ActionSource.DEMO: (255, 193, 7),
    ActionSource.CORRECTION: (255, 0, 170),
}
_OTHER_COLOR = (150, 150, 150)
# Markers and the path are sized in screen points: a spiral search's pitch is below the 0.2 mm clearance,
# so any radius in metres either hides the spiral or vanishes when zoomed out.
_TCP_MARKER_RADIUS = rr.Radius.ui_points(6.0)
_POSE_MARKER_RADIUS = rr.Radius.ui_points(4.0)
_PATH_RADIUS = rr.Radius.ui_points(1.5)
_AXIS_LENGTH = 0.01  # m
_VIEWER_FLUSH_TIMEOUT_S = 15.0


class ViewError(ShieldDataError):
    """A recording cannot be written: the file exists, rerun is disabled, or the episode is malformed."""


# -------------------------------------------------------------------------------------------- API
def record_episode(
    episode: Episode,
    out: pathlib.Path | None,
    *,
    spawn: bool = False,
    recording_name: str = "shield-data",
) -> pathlib.Path | None:
    """Build a rerun recording of one episode, save it to ``out`` and/or stream it to a spawned viewer.

    The file is written to a hidden temporary file beside ``out`` and renamed into place only once the
    recording is complete, so a crash never leaves a partial ``.rrd`` under the final name. Each call
    uses its own ``rr.RecordingStream``; the global rerun recording is neither used nor changed.

    Args:
        episode: The episode to show. Missing optional metadata (socket pose, hole size, action names,
            task, policy, ...) only drops the corresponding content.
        out: Destination ``.rrd`` path, or None to only stream to a viewer. Refused if it exists.
            Missing parent folders are created.
        spawn: Also start a local rerun viewer (``rerun`` on PATH, port 9876) and stream to it.
        recording_name: The rerun application id; recordings sharing it share the viewer's blueprint.

    Returns:
        ``out`` once it is written, or None when ``out`` is None.

    Raises:
        ViewError: ``out`` exists already, rerun is disabled (``RERUN=off``), the episode's arrays or
            its ``socket_pose``/``hole_size`` metadata are malformed, or the viewer cannot be spawned.
        ConfigError: Neither ``out`` nor ``spawn`` is given.
    """
    if out is None and not spawn:
        raise ConfigError("out", out, "nothing to do: give an output path or spawn=True")
    out = pathlib.Path(out) if out is not None else None
    if out is not None and out.exists():
        raise ViewError(f"{out}: exists already, not overwriting")
    where = out if out is not None else "viewer"
    _check_episode(episode, where)
    socket = _socket_geometry(episode.meta, where)

    rec = rr.RecordingStream(recording_name, make_default=False, make_thread_default=False)
    if not rec.is_enabled():
        raise ViewError(f"{where}: rerun logging is disabled (RERUN=off in the environment?)")
    blueprint = episode_blueprint(list(episode.images))

    tmp: pathlib.Path | None = None
    sinks: list[Any] = []
    try:
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.tmp")
            sinks.append(rr.FileSink(tmp))
        if spawn:
            try:
                rr.spawn(connect=False, hide_welcome_screen=True, recording=rec)
            except Exception as exc:  # the viewer binary is missing or cannot start (no display, ...)
                raise ViewError(f"{where}: cannot spawn the rerun viewer: {exc}") from exc
            sinks.append(rr.GrpcSink())
        # Wall-clock log time says when this file was built, not when the episode ran: leave it out.
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        rec.set_sinks(*sinks, default_blueprint=blueprint)
        rec.send_recording_name(_recording_label(episode))
        _log_episode(rec, episode, socket)
        _flush(rec, spawn=spawn, keep_file=out is not None, where=where)
        rec.disconnect()
        if tmp is not None and out is not None:
            if not tmp.exists() or tmp.stat().st_size == 0:
                raise ViewError(f"{out}: rerun wrote no data to {tmp}")
            _publish(tmp, out)
    except BaseException:
        rec.disconnect()  # closes the temporary file before it is removed
        if tmp is not None:
            tmp.unlink(missing_ok=True)
        raise
    return out


CAMERAS = "cameras"


def episode_blueprint(cameras: Sequence[str] = ()) -> rrb.Blueprint:
    """The default layout: 3-D world and metadata on the left, time series on the right."""
    wrench = [f"{PLOTS_WRENCH}/{n}" for n in WRENCH_NAMES]
    vel = [f"{PLOTS_VELOCITY}/{n}" for n in VEL_NAMES]
    pose = [f"{PLOTS_POSE}/{n}" for n in POSE_NAMES]
    cams = [rrb.Spatial2DView(origin=f"{CAMERAS}/{c}", name=f"camera {c}") for c in cameras]
    left = rrb.Vertical(
        *([rrb.Horizontal(rrb.Spatial3DView(origin=WORLD, name="world (base frame, m)"), *cams)]
          if cams else [rrb.Spatial3DView(origin=WORLD, name="world (base frame, m)")]),
        rrb.Tabs(
            rrb.TextDocumentView(origin=EPISODE_METADATA, name="metadata"),
            rrb.TextLogView(origin=EPISODE_EVENTS, name="events"),
        ),
        row_shares=[3, 2],
    )
    right = rrb.Vertical(
        rrb.Tabs(
            rrb.TimeSeriesView(origin=PLOTS_WRENCH, contents=wrench[:3], name="force (N)"),
            rrb.TimeSeriesView(origin=PLOTS_WRENCH, contents=wrench[3:], name="torque (N·m)"),
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(origin=PLOTS_VELOCITY, contents=vel[:3], name="linear velocity (m/s)"),
            rrb.TimeSeriesView(origin=PLOTS_VELOCITY, contents=vel[3:], name="angular velocity (rad/s)"),
            rrb.TimeSeriesView(origin=PLOTS_POSE, contents=pose[:3], name="relative position (m)"),
            rrb.TimeSeriesView(origin=PLOTS_POSE, contents=pose[3:], name="relative rotation (rad)"),
        ),
        rrb.TimeSeriesView(origin=PLOTS_ACTION, name="action (normalised, [-1, 1])"),
        rrb.TimeSeriesView(
            origin=PLOTS,
            contents=[PLOT_REWARD, PLOT_SOURCE, PLOT_CORRECTION],
            name="reward, action source (0 agent, 1 demo, 2 correction), correction",
        ),
        rrb.StateTimelineView(origin=EPISODE_SOURCE, name="action source"),
        row_shares=[3, 3, 2, 2, 1],
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, right, column_shares=[2, 3]),
        rrb.TimePanel(timeline=TIMELINE_TIME),
        collapse_panels=False,
    )


# ------------------------------------------------------------------------------------------ checks
def _check_episode(ep: Episode, where: object) -> None:
    try:
        ep.validate()
    except ValueError as exc:
        raise ViewError(f"{where}: {exc}") from exc
    widths = {"pose_abs": 7, "pose_rel": 6, "velocity": 6, "wrench": 6}
    for name, width in widths.items():
        shape = np.shape(getattr(ep, name))
        if len(shape) != 2 or shape[1] != width:
            raise ViewError(f"{where}: episode field {name} has shape {shape}, expected (T+1, {width})")
    if np.ndim(ep.action) != 2:
        raise ViewError(f"{where}: episode field action has shape {np.shape(ep.action)}, expected (T, A)")


def _socket_geometry(meta: dict[str, Any], where: object) -> tuple[np.ndarray, np.ndarray | None] | None:
    """(pose (7,), hole (2,) or None) from the metadata, or None when there is no socket pose."""
    pose = meta.get("socket_pose")
    if pose is None:
        return None
    pose_arr = np.asarray(pose, dtype=np.float64)
    if pose_arr.shape != (7,) or not np.all(np.isfinite(pose_arr)):
        raise ViewError(f"{where}: meta socket_pose={pose!r} is not a finite [x, y, z, qw, qx, qy, qz]")
    hole = meta.get("hole_size")
    if hole is None:
        return pose_arr, None
    hole_arr = np.asarray(hole, dtype=np.float64)
    if hole_arr.shape != (2,) or not np.all(hole_arr > 0):
        raise ViewError(f"{where}: meta hole_size={hole!r} is not a positive [sx, sy] in m")
    return pose_arr, hole_arr


# ---------------------------------------------------------------------------------------- logging
def _log_episode(
    rec: rr.RecordingStream, ep: Episode, socket: tuple[np.ndarray, np.ndarray | None] | None
) -> None:
    t = ep.num_steps
    t_ns = np.asarray(ep.t_ns, dtype=np.int64)
    elapsed = (t_ns - t_ns[0]).astype("timedelta64[ns]")
    state_idx = [
        rr.TimeColumn(TIMELINE_STEP, sequence=np.arange(t + 1)),
        rr.TimeColumn(TIMELINE_TIME, duration=elapsed),
    ]
    step_idx = [
        rr.TimeColumn(TIMELINE_STEP, sequence=np.arange(t)),
        rr.TimeColumn(TIMELINE_TIME, duration=elapsed[:t]),
    ]
    source = np.asarray(ep.source, dtype=np.int64)

    # Camera frames, T+1 each, one entity per camera.
    for name, frames in ep.images.items():
        arr = np.asarray(frames, dtype=np.uint8)
        if arr.ndim != 4 or arr.shape[0] != t + 1 or arr.shape[-1] != 3:
            raise ViewError(f"camera {name!r}: frames have shape {arr.shape}, expected ({t + 1}, H, W, 3)")
        fmt = rr.components.ImageFormat(width=arr.shape[2], height=arr.shape[1], color_model="RGB",
                                        channel_datatype="U8")
        rec.send_columns(f"{CAMERAS}/{name}", indexes=state_idx,
                         columns=rr.Image.columns(buffer=arr.reshape(t + 1, -1), format=[fmt] * (t + 1)))

    # State series, T+1 points each.
    for base, names, units, data in (
        (PLOTS_WRENCH, WRENCH_NAMES, WRENCH_UNITS, ep.wrench),
        (PLOTS_VELOCITY, VEL_NAMES, VEL_UNITS, ep.velocity),
        (PLOTS_POSE, POSE_NAMES, POSE_UNITS, ep.pose_rel),
    ):
        values = np.asarray(data, dtype=np.float64)
        for i, (name, unit) in enumerate(zip(names, units, strict=True)):
            _scalar_series(rec, f"{base}/{name}", f"{name} ({unit})", state_idx, values[:, i])

    # Step series, T points each.
    if t > 0:
        action = np.asarray(ep.action, dtype=np.float64)
        for name, column in zip(_action_names(ep), action.T, strict=True):
            _scalar_series(
                rec,
                f"{PLOTS_ACTION}/{rr.escape_entity_path_part(name)}",
                f"{name} (normalised)",
                step_idx,
                column,
            )
        _scalar_series(
            rec,
            PLOT_REWARD,
            "reward",
            step_idx,
            np.asarray(ep.reward, dtype=np.float64),
            color=(80, 200, 120),
        )
        _scalar_series(
            rec,
            PLOT_SOURCE,
            "action source (0 agent, 1 demo, 2 correction)",
            step_idx,
            source.astype(np.float64),
            color=(120, 120, 120),
            steps=True,
        )
        correction = (source == ActionSource.CORRECTION).astype(np.float64)
        _scalar_series(
            rec,
            PLOT_CORRECTION,
            "correction (1 = corrector acting)",
            step_idx,
            correction,
            color=SOURCE_COLORS[ActionSource.CORRECTION],
            steps=True,
        )
        _log_source_lane(rec, source, elapsed)
    _log_events(rec, ep, source, elapsed)
    _log_world(rec, ep, source, state_idx, socket)
    rec.log(
        EPISODE_METADATA,
        rr.TextDocument(_metadata_markdown(ep), media_type=rr.MediaType.MARKDOWN),
        static=True,
    )


def _scalar_series(
    rec: rr.RecordingStream,
    path: str,
    label: str,
    index: Sequence[rr.TimeColumn],
    values: np.ndarray,
    *,
    color: tuple[int, int, int] | None = None,
    steps: bool = False,
) -> None:
    style: dict[str, Any] = {"names": label}
    if color is not None:
        style["colors"] = [color]
    if steps:  # discrete signals hold their value until the next step
        style["interpolation_mode"] = rr.components.InterpolationMode.StepAfter
    rec.log(path, rr.SeriesLines(**style), static=True)
    rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))


def _log_source_lane(rec: rr.RecordingStream, source: np.ndarray, elapsed: np.ndarray) -> None:
    rec.log(
        EPISODE_SOURCE,
        rr.StateConfiguration(
            values=[s.label for s in ActionSource],
            labels=[s.label for s in ActionSource],
            colors=[SOURCE_COLORS[s] for s in ActionSource],
        ),
        static=True,
    )
    starts = _change_points(source)
    rec.send_columns(
        EPISODE_SOURCE,
        indexes=[
            rr.TimeColumn(TIMELINE_STEP, sequence=starts),
            rr.TimeColumn(TIMELINE_TIME, duration=elapsed[starts]),
        ],
        columns=rr.StateChange.columns(state=[_source_label(source[k]) for k in starts]),
    )


def _log_events(rec: rr.RecordingStream, ep: Episode, source: np.ndarray, elapsed: np.ndarray) -> None:
    """Text log lines at the start/end of the episode, at source changes and at correction spans."""
    t, meta = ep.num_steps, ep.meta
    events: list[tuple[int, str, str]] = []  # (step, level, text)
    who = ", ".join(f"{k}={meta[k]}" for k in ("task", "policy", "seed", "episode_index") if k in meta)
    events.append((0, rr.TextLogLevel.INFO, f"episode starts ({who})" if who else "episode starts"))
    if not ep.complete:
        events.append((0, rr.TextLogLevel.WARN, "log ended without a footer; episode recovered in part"))
    prev: int | None = None
    for k in _change_points(source):
        cur = int(source[k])
        text = f"action source: {_source_label(cur)}"
        if prev is not None:
            text = f"action source: {_source_label(prev)} -> {_source_label(cur)}"
        events.append((int(k), rr.TextLogLevel.INFO, text))
        prev = cur
    for a, b in _spans(source == ActionSource.CORRECTION):
        events.append((a, rr.TextLogLevel.WARN, f"correction starts (step {a})"))
        events.append((b, rr.TextLogLevel.WARN, f"correction ends (step {b}, after {b - a} steps)"))
    for name, flags in (("terminated", ep.terminated), ("truncated", ep.truncated)):
        for k in np.flatnonzero(np.asarray(flags, dtype=bool)):
            events.append((int(k) + 1, rr.TextLogLevel.INFO, f"{name} (after step {int(k)})"))
    success = meta.get("success")
    outcome = f", success={bool(success)}" if success is not None else ""
    events.append((t, rr.TextLogLevel.INFO, f"episode ends ({t} steps{outcome})"))
    events.sort(key=lambda e: e[0])  # stable: same-step events keep their order above
    steps = np.array([e[0] for e in events], dtype=np.int64)
    rec.send_columns(
        EPISODE_EVENTS,
        indexes=[
            rr.TimeColumn(TIMELINE_STEP, sequence=steps),
            rr.TimeColumn(TIMELINE_TIME, duration=elapsed[steps]),
        ],
        columns=rr.TextLog.columns(text=[e[2] for e in events], level=[e[1] for e in events]),
    )


def _log_world(
    rec: rr.RecordingStream,
    ep: Episode,
    source: np.ndarray,
    state_idx: Sequence[rr.TimeColumn],
    socket: tuple[np.ndarray, np.ndarray | None] | None,
) -> None:
    rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    pose = np.asarray(ep.pose_abs, dtype=np.float64)
    xyz = pose[:, :3]

    # The path as one strip per run of equal action source, so corrections stand out in 3-D too.
    runs = _runs(source)
    if runs:
        strips = [xyz[a : b + 1] for a, b, _ in runs]
        colors = [_source_color(s) for _, _, s in runs]
        labels = [_source_label(s) for _, _, s in runs]
        rec.log(
            WORLD_TCP_PATH,
            rr.LineStrips3D(strips, colors=colors, labels=labels, radii=_PATH_RADIUS, show_labels=False),
            static=True,
        )

    rec.log(
        WORLD_TCP,
        rr.TransformAxes3D(_AXIS_LENGTH),
        rr.Points3D([[0.0, 0.0, 0.0]], radii=_TCP_MARKER_RADIUS, colors=[(255, 255, 255)], labels=["tcp"]),
        static=True,
    )
    rec.send_columns(
        WORLD_TCP,
        indexes=state_idx,
        columns=rr.Transform3D.columns(translation=xyz, quaternion=_xyzw(pose[:, 3:7])),
    )

    if socket is not None:
        sock_pose, hole = socket
        rec.log(
            WORLD_SOCKET,
            rr.Transform3D(translation=sock_pose[:3], quaternion=_xyzw(sock_pose[None, 3:7])[0]),
            rr.TransformAxes3D(_AXIS_LENGTH),
            static=True,
        )
        if hole is not None:
            clearance = ep.meta.get("clearance")
            label = f"hole {hole[0] * 1e3:.2f} x {hole[1] * 1e3:.2f} mm"
            if isinstance(clearance, (int, float)):
                label += f", clearance {clearance * 1e3:.2f} mm"
            rec.log(
                WORLD_SOCKET,
                rr.Boxes3D(
                    half_sizes=[[hole[0] / 2, hole[1] / 2, 0.0]],
                    labels=[label],
                    colors=[(0, 200, 200)],
                    fill_mode=rr.components.FillMode.MajorWireframe,
                ),
                static=True,
            )

    for path, key in ((WORLD_RESET, "reset_pose"), (WORLD_NOMINAL, "nominal_pose")):
        p = _position(ep.meta.get(key))
        if p is not None:  # these poses are (x, y, z, angles...): only the position is drawn
            rec.log(
                path, rr.Points3D([p], radii=_POSE_MARKER_RADIUS, labels=[key.replace("_", " ")]), static=True
            )


# ---------------------------------------------------------------------------------------- helpers
def _action_names(ep: Episode) -> list[str]:
    width = int(np.shape(ep.action)[1])
    names = ep.meta.get("action_names")
    if (
        isinstance(names, (list, tuple))
        and len(names) == width
        and all(isinstance(n, str) and n for n in names)
    ):
        return list(names)
    if width == len(ACTION_NAMES_XYZRZ):
        return list(ACTION_NAMES_XYZRZ)
    return [f"a{i}" for i in range(width)]


def _source_label(value: int) -> str:
    try:
        return ActionSource(int(value)).label
    except ValueError:
        return f"source_{int(value)}"


def _source_color(value: int) -> tuple[int, int, int]:
    try:
        return SOURCE_COLORS[ActionSource(int(value))]
    except ValueError:
        return _OTHER_COLOR


def _change_points(values: np.ndarray) -> np.ndarray:
    """Indices where a 1-D array takes a new value (0 included when non-empty)."""
    if len(values) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.r_[True, values[1:] != values[:-1]]).astype(np.int64)


def _runs(values: np.ndarray) -> list[tuple[int, int, int]]:
    """(start, stop, value) of each run of equal values; stop is exclusive."""
    starts = _change_points(values)
    if len(starts) == 0:
        return []
    stops = np.r_[starts[1:], len(values)]
    return [(int(a), int(b), int(values[a])) for a, b in zip(starts, stops, strict=True)]


def _spans(mask: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of True in a boolean array; stop is exclusive."""
    return [(a, b) for a, b, v in _runs(np.asarray(mask, dtype=np.int64)) if v]


def _xyzw(wxyz: np.ndarray) -> np.ndarray:
    """(N, 4) w, x, y, z quaternions as rerun's x, y, z, w; zero or non-finite rows become identity."""
    q = np.asarray(wxyz, dtype=np.float64)[:, [1, 2, 3, 0]]
    bad = ~np.all(np.isfinite(q), axis=1) | (np.linalg.norm(np.nan_to_num(q), axis=1) < 1e-12)
    q[bad] = (0.0, 0.0, 0.0, 1.0)
    return q


def _position(value: Any) -> list[float] | None:
    try:
        p = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return None
    if value is None or p.size < 3 or not np.all(np.isfinite(p[:3])):
        return None
    return p[:3].tolist()


def _recording_label(ep: Episode) -> str:
    meta = ep.meta
    parts = [str(meta[k]) for k in ("task", "policy") if meta.get(k) is not None]
    if meta.get("episode_index") is not None:
        parts.append(f"episode {meta['episode_index']}")
    if meta.get("seed") is not None:
        parts.append(f"seed {meta['seed']}")
    if meta.get("success") is not None:
        parts.append("success" if meta["success"] else "failure")
    return " · ".join(parts) if parts else "episode"


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return str(value)


def _metadata_markdown(ep: Episode) -> str:
    meta = ep.meta
    t_ns = np.asarray(ep.t_ns, dtype=np.int64)
    duration = float(t_ns[-1] - t_ns[0]) / 1e9
    rows: list[tuple[str, Any]] = [
        (k, meta[k]) for k in ("task", "policy", "seed", "episode_index", "epsilon") if k in meta
    ]
    rows += [
        ("steps", ep.num_steps),
        ("duration", f"{duration:.3f} s"),
        ("success", ep.success),
        ("complete log", ep.complete),
        ("steps per source", ", ".join(f"{k} {v}" for k, v in ep.source_counts().items())),
        ("correction spans", len(_spans(np.asarray(ep.source) == ActionSource.CORRECTION))),
    ]
    table = "\n".join(
        f"| {k} | {json.dumps(v, default=_jsonable) if not isinstance(v, str) else v} |" for k, v in rows
    )
    body = json.dumps(meta, indent=2, sort_keys=True, default=_jsonable)
    return f"# Episode\n\n| field | value |\n|---|---|\n{table}\n\n## Metadata\n\n```json\n{body}\n```\n"


def _flush(rec: rr.RecordingStream, *, spawn: bool, keep_file: bool, where: object) -> None:
    """Flush all sinks. An unreachable viewer blocks an unbounded flush forever, so streaming is bounded;
    the file sink is complete regardless, so a viewer failure only warns when a file is being written."""
    if not spawn:
        rec.flush()
        return
    try:
        rec.flush(timeout_sec=_VIEWER_FLUSH_TIMEOUT_S)
    except RuntimeError as exc:
        if not keep_file:
            raise ViewError(f"{where}: cannot stream to the rerun viewer: {exc}") from exc
        warnings.warn(
            f"rerun viewer did not take the recording ({exc}); writing the file only",
            RuntimeWarning,
            stacklevel=3,
        )


def _publish(tmp: pathlib.Path, out: pathlib.Path) -> None:
    """Move the finished file into place without overwriting a file that appeared meanwhile."""
    try:
        os.link(tmp, out)  # atomic and refuses an existing target
    except FileExistsError:
        raise ViewError(f"{out}: exists already, not overwriting") from None
    except OSError:  # no hard links on this filesystem: check, then rename
        if out.exists():
            raise ViewError(f"{out}: exists already, not overwriting") from None
        os.replace(tmp, out)
        return
    tmp.unlink()
