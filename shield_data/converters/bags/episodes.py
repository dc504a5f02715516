"""Episodes of a bag: the streams read once, cut at the boundaries, and each episode built on its ticks.

:func:`read_bag` is the whole road: open the bag (``reader``), resolve the map against its types
(``streams``), read every mapped topic once, cut the pose stream into episodes (``boundary``), and build
each one (:class:`EpisodeBuilder`): ticks, pose relative to the reset pose, velocity, wrench, action,
action source, success and reward, cameras and metadata.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from shield_data import geometry, schema
from shield_data.converters.bags.alignment import (
    Drop,
    Options,
    Sampler,
    Segment,
    check_rate,
    continuous,
    ticks,
)
from shield_data.converters.bags.boundary import segments
from shield_data.converters.bags.errors import BagError, FieldPathError, NoMessagesError
from shield_data.converters.bags.fields import Extractor, Resolver
from shield_data.converters.bags.images import LazyImages, decode_image
from shield_data.converters.bags.reader import (
    BagReader,
    PathLike,
    ProgressFn,
    bag_digest,
    bag_paths,
    storage_kind,
)
from shield_data.converters.bags.report import AlignmentReport, EpisodeSummary, StreamReport
from shield_data.converters.bags.streams import NS, Stream, mapped_specs, plan_streams
from shield_data.converters.topic_map import ActionSpec, TopicMap
from shield_data.episode import Episode
from shield_data.schema import ActionSource

__all__ = ["BagEpisode", "BagSource", "EpisodeBuilder", "read_bag"]

_NEVER = 2**63 - 1


@dataclasses.dataclass
class BagEpisode:
    """An episode read from a bag, and its camera frames at the T+1 state ticks.

    Attributes:
        episode: the aligned episode (``meta["source"] == "real"``).
        images: camera name -> uint8 (T+1, H, W, 3) RGB frames, decoded on first access.
    """

    episode: Episode
    images: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass
class BagSource:
    """Which bag the episodes come from: its paths, its name in messages, its digests."""

    paths: list[pathlib.Path]
    bag: str
    bag_abs: str | list[str]
    digests: dict[str, str] = dataclasses.field(default_factory=dict)
    digest: str = ""

    @classmethod
    def of(cls, path: PathLike | Sequence[PathLike]) -> BagSource:
        paths = bag_paths(path)
        bag = str(paths[0]) if len(paths) == 1 else ",".join(str(p) for p in paths)
        abs_paths = [str(p.resolve()) for p in paths]
        return cls(paths, bag, abs_paths[0] if len(abs_paths) == 1 else abs_paths)


def _quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors the short way round (angles in [0, pi]): the sign flipped to w >= 0 first."""
    return geometry.quat_to_rotvec(np.where(q[..., :1] < 0, -q, q))


def _prepare_pose(bag: str, topic_map: TopicMap, pose: Stream) -> None:
    """Check the orientations, and store them as unit (w, x, y, z) quaternions in one hemisphere from
    sample to sample (so that ``average`` means something)."""
    order = topic_map.pose.quaternion_order
    q = pose.v[:, [6, 3, 4, 5]] if order == "xyzw" else pose.v[:, 3:7]
    norm = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(~np.isfinite(norm) | (norm < 1e-6))
    if bad.size:
        raise FieldPathError(
            bag,
            "pose",
            pose.topic,
            pose.msgtype,
            ", ".join(pose.names),
            f"message {bad[0]} has orientation {pose.v[bad[0], 3:7].tolist()}, not a quaternion "
            f"(order {order})",
        )
    pose.v = np.concatenate([pose.v[:, :3], continuous(q / norm[:, None])], axis=1)


# ------------------------------------------------------------------------------------------- the road
def read_bag(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap,
    opts: Options,
    task: str | None = None,
    progress: ProgressFn | None = None,
) -> tuple[list[BagEpisode], AlignmentReport]:
    """Read one bag with one map: the kept episodes and the report (see ``read_bag_episodes``)."""
    src = BagSource.of(path)
    bag = src.bag
    with BagReader(src.paths, bag, topic_map) as reader:
        reader.complete_types(
            topic_map, [s.topic for s in mapped_specs(topic_map) if s.topic in reader.topics]
        )
        resolver = Resolver(bag, reader.typestore, reader.topics, reader.counts)
        streams, extractors = plan_streams(bag, resolver, topic_map)
        t_bag = reader.start_time
        reader.read(streams, progress)
    for st in streams.values():
        st.finish(bag)
    pose = streams["pose"]
    if pose.t.size == 0:
        raise NoMessagesError(bag, f"pose topic {pose.topic!r} has no messages")
    _prepare_pose(bag, topic_map, pose)
    check_rate(bag, opts.fps, streams)
    sampler = Sampler(bag, topic_map, opts, streams, t_bag)
    report = AlignmentReport(bag=bag, storage=storage_kind(src.paths), fps=opts.fps)
    for role, st in streams.items():
        report.streams[role] = StreamReport(
            role,
            st.topic,
            st.msgtype,
            sampler.method(role),
            st.stamp,
            int(st.t.size),
            st.rate_hz,
            staleness_limit_s=sampler.limit(role),
        )
    src.digests, src.digest = bag_digest(bag, src.paths)
    builder = EpisodeBuilder(src, topic_map, opts, task, sampler, extractors)
    cuts = segments(bag, topic_map, pose, streams.get("boundary"), extractors.get("boundary"))
    episodes: list[BagEpisode] = []
    for i, (a, b, ended_by) in enumerate(cuts):
        summary = EpisodeSummary(
            index=i, start_s=(a - t_bag) / NS, duration_s=(b - a) / NS, steps=0, ended_by=ended_by
        )
        report.episodes.append(summary)
        stats: dict[str, dict[str, float]] = {}
        following = cuts[i + 1][0] if i + 1 < len(cuts) else None
        try:
            episodes.append(builder.build(Segment(i, a, b, ended_by), stats, summary, following))
        except Drop as drop:
            summary.dropped = str(drop)
            continue
        for role, s in stats.items():
            r = report.streams[role]
            r.ticks += int(s["ticks"])
            r.max_staleness_s = max(r.max_staleness_s, s["max_age"])
            r.stale_ticks += int(s["stale"])
            r.clipped += int(s.get("clipped", 0))
    if not episodes:
        why = "; ".join(f"episode {e.index}: {e.dropped}" for e in report.dropped) or "none found"
        raise NoMessagesError(bag, f"no episode could be read ({why})")
    return episodes, report


# --------------------------------------------------------------------------------------- one episode
class EpisodeBuilder:
    """Builds each episode of one bag from the read streams: one method per part of the episode."""

    def __init__(
        self,
        src: BagSource,
        topic_map: TopicMap,
        opts: Options,
        task: str | None,
        sampler: Sampler,
        extractors: Mapping[str, Extractor],
    ) -> None:
        self.src, self.bag, self.map, self.opts, self.task = src, src.bag, topic_map, opts, task
        self.sampler, self.streams, self.extractors = sampler, sampler.streams, extractors

    def build(
        self, seg: Segment, stats: dict[str, dict[str, float]], summary: EpisodeSummary, following: int | None
    ) -> BagEpisode:
        """The episode of ``seg``; ``following`` is the next episode's start (success stops before it).

        Raises:
            Drop: the episode is dropped (too short, or a stream is stale with ``drop_episode``).
        """
        seg = self._start(seg)
        tk = self._ticks(seg, summary)
        at = self.sampler.at
        P, _ = at("pose", tk, seg, stats)
        pos, quat = P[:, :3], P[:, 3:7] / np.linalg.norm(P[:, 3:7], axis=1, keepdims=True)
        R0 = geometry.quat_to_matrix(quat[0])
        q_rel = geometry.quat_mul(geometry.quat_conj(quat[0])[None], quat)
        pose_rel = np.concatenate([(pos - pos[0]) @ R0, _quat_to_rotvec(q_rel)], axis=1)
        pose_abs = np.concatenate([pos, quat], axis=1)
        sources: dict[str, str] = {}
        velocity = self._velocity(seg, tk, quat, R0, q_rel, pose_rel, stats, sources)
        if self.map.wrench is not None:
            wrench, _ = at("wrench", tk, seg, stats)
            sources["wrench_source"] = "topic"
        else:
            wrench = np.zeros((tk.size, 6))
            sources["wrench_source"] = "absent"
        raw_action, _ = at("action", tk[:-1], seg, stats)
        action, names, scale = self._normalise_action(raw_action, stats)
        source = self._source(seg, tk, stats)
        success, success_source, reward = self._labels(seg, tk, stats, following)
        T = tk.size - 1
        terminated = np.zeros(T, bool)
        truncated = np.zeros(T, bool)
        terminated[-1], truncated[-1] = success, not success
        meta = self._meta(seg, tk, pose_abs, names, scale, success, success_source, sources)
        images = self._cameras(seg, tk, stats, meta)
        episode = Episode(
            meta=meta,
            t_ns=tk.astype(np.int64),
            pose_rel=pose_rel,
            pose_abs=pose_abs,
            velocity=velocity,
            wrench=wrench,
            action=action,
            source=source,
            reward=reward,
            terminated=terminated,
            truncated=truncated,
            images=images,
        )
        episode.validate()
        summary.success = success
        summary.corrections = int(np.sum(source == ActionSource.CORRECTION))
        return BagEpisode(episode=episode, images=images)

    # ---- the clock
    def _start(self, seg: Segment) -> Segment:
        """Without markers an episode starts once every state, action and camera stream has published
        (recorders start topics at slightly different times); with markers the user said when."""
        if self.map.boundary.mode == "topic":
            return seg
        firsts = [
            int(st.t[0])
            for role, st in self.streams.items()
            if st.t.size
            and (role in ("pose", "velocity", "wrench", "action") or role.startswith("image:"))
            and st.t[0] <= seg.stop
        ]
        return seg._replace(start=max([seg.start, *firsts]))

    def _ticks(self, seg: Segment, summary: EpisodeSummary) -> np.ndarray:
        """The episode's control ticks: from its first pose stamp to its last, every 1/fps."""
        pose, fps = self.streams["pose"], self.opts.fps
        lo = np.searchsorted(pose.t, seg.start, side="left")
        hi = np.searchsorted(pose.t, seg.stop, side="right")
        if hi <= lo:
            msg = (
                f"pose topic {pose.topic!r} has no messages in {self.sampler.window(seg)}; "
                f"{pose.span(self.sampler.t_bag)}"
            )
            if self.sampler.on_stale("pose") == "drop_episode":
                raise Drop(msg)
            raise NoMessagesError(self.bag, msg)
        t0, t_end = int(pose.t[lo]), int(pose.t[hi - 1])
        try:
            tk = ticks(t0, t_end, fps)
        except ValueError as exc:
            raise BagError(self.bag, f"episode {seg.index}: fps={fps:g}: {exc}") from None
        T = tk.size - 1
        summary.start_s, summary.duration_s, summary.steps = (
            (t0 - self.sampler.t_bag) / NS,
            (t_end - t0) / NS,
            T,
        )
        min_s = self.map.boundary.min_duration_s
        if T < 1 or (t_end - t0) / NS < min_s:
            raise Drop(
                f"{(t_end - t0) / NS:.3f} s of pose is shorter than "
                + (f"min_duration_s = {min_s:g} s" if T >= 1 else f"one control period ({1 / fps:.3f} s)")
            )
        return tk

    # ---- state
    def _velocity(
        self,
        seg: Segment,
        tk: np.ndarray,
        quat: np.ndarray,
        R0: np.ndarray,
        q_rel: np.ndarray,
        pose_rel: np.ndarray,
        stats: dict[str, dict[str, float]],
        sources: dict[str, str],
    ) -> np.ndarray:
        """The twist in the reset frame: the mapped topic rotated per its frame, else pose differences."""
        spec = self.map.velocity
        if spec is not None:
            V, _ = self.sampler.at("velocity", tk, seg, stats)
            lin, ang = V[:, :3], V[:, 3:]
            if spec.frame == "tool":  # into the base frame through each tick's orientation
                R = geometry.quat_to_matrix(quat)
                lin, ang = np.einsum("kij,kj->ki", R, lin), np.einsum("kij,kj->ki", R, ang)
            if spec.frame in ("tool", "base"):
                lin, ang = lin @ R0, ang @ R0
            sources["velocity_source"] = "topic"
            return np.concatenate([lin, ang], axis=1)
        dt = np.diff(tk).astype(np.float64)[:, None] / NS
        dq = geometry.quat_mul(q_rel[1:], geometry.quat_conj(q_rel[:-1]))  # spatial increments, reset frame
        velocity = np.zeros((tk.size, 6))
        velocity[1:, :3] = np.diff(pose_rel[:, :3], axis=0) / dt
        velocity[1:, 3:] = _quat_to_rotvec(dq) / dt
        sources["velocity_source"] = "pose_difference"
        return velocity

    # ---- action
    def _normalise_action(
        self, raw: np.ndarray, stats: dict[str, dict[str, float]]
    ) -> tuple[np.ndarray, list[str], list[float]]:
        spec: ActionSpec = self.map.action
        st = self.streams["action"]
        width = raw.shape[1]
        names = list(spec.names) if spec.names is not None else self.extractors["action"].names(width)
        scale = list(spec.scale) if isinstance(spec.scale, tuple) else [float(spec.scale)] * width
        for key, got in (("names", names), ("scale", scale)):
            if len(got) != width:
                why = f"these fields hold {width} values but action.{key} has {len(got)}: {got}"
                raise FieldPathError(self.bag, "action", st.topic, st.msgtype, ", ".join(st.names), why)
        a = raw / np.asarray(scale)
        if spec.clip:
            over = np.abs(a) > 1.0
            stats["action"]["clipped"] = int(over.sum())
            a = np.clip(a, -1.0, 1.0)
        return a.astype(np.float32), names, scale

    def _source(self, seg: Segment, tk: np.ndarray, stats: dict[str, dict[str, float]]) -> np.ndarray:
        """Each step's ActionSource: CORRECTION while the correction flag is set, else the default."""
        default = self.map.default_source
        if self.map.correction is None:
            return np.full(tk.size - 1, default, dtype=np.int8)
        flag, age = self.sampler.at("correction", tk[:-1], seg, stats, required=False)
        corrected = (flag[:, 0] != 0) & np.isfinite(age)  # before the flag's first message: not corrected
        return np.where(corrected, ActionSource.CORRECTION, default).astype(np.int8)

    # ---- labels
    def _labels(
        self, seg: Segment, tk: np.ndarray, stats: dict[str, dict[str, float]], following: int | None
    ) -> tuple[bool, str, np.ndarray]:
        """(success, where it came from, the reward of each step)."""
        m = self.map
        success: bool | None = None
        success_source = "none"
        if m.success is not None:
            st = self.streams["success"]
            grace = round(m.success.grace_s * NS)
            # up to grace_s after the last tick, but never into the next episode
            until = min(int(tk[-1]) + grace, _NEVER if following is None else following - 1)
            j0 = np.searchsorted(st.t, seg.start, side="left")
            j1 = np.searchsorted(st.t, until, side="right")
            success = bool(st.v[j1 - 1, 0] != 0) if j1 > j0 else False
            success_source = "topic"
        if m.reward is not None:
            rv, age = self.sampler.at("reward", tk[1:], seg, stats, required=False)
            reward = np.where(np.isfinite(age), rv[:, 0], 0.0).astype(np.float32)
            if success is None:
                success, success_source = bool(reward[-1] > 0), "reward"
            return success, success_source, reward
        if success is None:
            success, success_source = bool(m.assume_success), "assumed" if m.assume_success else "none"
        reward = np.zeros(tk.size - 1, np.float32)
        reward[-1] = 1.0 if success else 0.0
        return success, success_source, reward

    # ---- cameras
    def _cameras(
        self, seg: Segment, tk: np.ndarray, stats: dict[str, dict[str, float]], meta: dict[str, Any]
    ) -> LazyImages:
        cams: dict[str, tuple[str, list[Any], np.ndarray]] = {}
        for im in self.map.images:
            role = f"image:{im.name}"
            idx, _ = self.sampler.at(role, tk, seg, stats)
            st = self.streams[role]
            cams[im.name] = (st.topic, st.v, idx)
            # decode one frame now: a bad encoding fails here, not when the frames are first used
            first = decode_image(self.bag, st.topic, int(idx[0]), st.v[int(idx[0])])
            meta.setdefault("images", {})[im.name] = {"topic": st.topic, "shape": list(first.shape)}
        return LazyImages(self.bag, cams)

    # ---- metadata
    def _meta(
        self,
        seg: Segment,
        tk: np.ndarray,
        pose_abs: np.ndarray,
        names: list[str],
        scale: list[float],
        success: bool,
        success_source: str,
        sources: dict[str, str],
    ) -> dict[str, Any]:
        m, opts, src = self.map, self.opts, self.src
        task = self.task or m.task or "real"
        meta: dict[str, Any] = {
            "task": task,
            "source": "real",
            "bag": src.bag_abs,
            "bag_storage": storage_kind(src.paths),
            "bag_sha256": src.digest,
            "bag_files_sha256": src.digests,
            "episode_index": seg.index,
            "topic_map": str(m.path) if m.path is not None else None,
            "fps": opts.fps,
            "control_hz": opts.fps,
            "alignment_method": opts.method,
            "stream_methods": {
                role: self.sampler.method(role)
                for role in self.streams
                if role not in ("success", "boundary")
            },
            "staleness_s": opts.staleness_s,
            "on_stale": opts.on_stale,
            "action_names": names,
            "action_scale": scale,
            "state_names": list(schema.STATE_NAMES),
            "default_source": m.default_source.label,
            "topics": {role: st.topic for role, st in self.streams.items()},
            "stamps": {role: st.stamp for role, st in self.streams.items()},
            "boundary": {
                "mode": m.boundary.mode,
                "start_ns": int(seg.start),
                "stop_ns": int(seg.stop),
                "ended_by": seg.ended_by,
            },
            "t_start_ns": int(tk[0]),
            "steps": tk.size - 1,
            "duration_s": (int(tk[-1]) - int(tk[0])) / NS,
            "reset_pose_abs": pose_abs[0].tolist(),
            "success": success,
            "success_source": success_source,
            "terminated": success,
            "truncated": not success,
            **sources,
        }
        if m.task_description or (self.task is None and m.task):
            meta["task_description"] = m.task_description or m.task
        return meta
