"""The bag importer's entry points: bag -> episodes, bag -> MCAP episode logs, bag -> LeRobot dataset."""

from __future__ import annotations

import pathlib
import re
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from shield_data.converters.bags.alignment import Options
from shield_data.converters.bags.episodes import BagEpisode, read_bag
from shield_data.converters.bags.errors import BagError
from shield_data.converters.bags.reader import PathLike, ProgressFn, bag_paths
from shield_data.converters.bags.report import AlignmentReport
from shield_data.converters.topic_map import TopicMap, load_topic_map
from shield_data.errors import ConfigError, LogError, LogExistsError
from shield_data.schema import ActionSource

if TYPE_CHECKING:
    from shield_data.datasets.format import ConvertReport

__all__ = ["as_map", "bag_to_logs", "convert_bag", "read_bag_episodes", "write_bag_logs"]


def as_map(topic_map: TopicMap | PathLike) -> TopicMap:
    """The map itself, or the map loaded from its TOML file."""
    return topic_map if isinstance(topic_map, TopicMap) else load_topic_map(topic_map)


def read_bag_episodes(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap | PathLike,
    *,
    fps: float | None = None,
    method: str | None = None,
    staleness_s: float | None = None,
    on_stale: str | None = None,
    task: str | None = None,
    progress: ProgressFn | None = None,
) -> tuple[list[BagEpisode], AlignmentReport]:
    """Read a bag as episodes aligned onto a control clock.

    Args:
        path: a ROS 1 ``.bag`` file (or a list of the split files of one recording), a ROS 2 bag directory
            (sqlite3 or MCAP storage), or a bare ``.mcap`` / ``.db3`` file.
        topic_map: a :class:`TopicMap` or the path of its TOML file.
        fps: control rate (Hz); default: the map's ``align.fps``, else 20.
        method: default sampling of numeric streams (``hold`` | ``nearest`` | ``average``); a stream's own
            ``method`` in the map wins. Default: the map's ``align.method``, else ``hold``.
        staleness_s: default oldest age (s) of a chosen sample at a tick; default: the map's, else 0.1.
        on_stale: ``error`` | ``drop_episode`` | ``hold``; default: the map's, else ``error``.
        task: task name recorded in each episode's metadata (default: the map's ``task``).
        progress: wraps the message iterator, given its length (for a progress bar).

    Returns:
        The kept episodes in bag order, and the :class:`AlignmentReport` (print it).

    Raises:
        BagReadError: the path is missing or not a readable bag.
        MissingTopicError, TopicTypeError, FieldPathError: the map names what the bag does not have.
        NoMessagesError, StaleStreamError, BoundaryError: the bag's content does not make an episode.
        ImageDecodeError: a camera's first frame of an episode does not decode.
        ConfigError: an option has an invalid value.
    """
    tm = as_map(topic_map)
    opts = Options.of(tm.align, fps, method, staleness_s, on_stale)
    return read_bag(path, tm, opts, task, progress)


def _log_stem(path: PathLike | Sequence[PathLike]) -> str:
    p = bag_paths(path)[0]
    name = p.name[: -len(p.suffix)] if p.suffix else p.name
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name) or "bag"


def write_bag_logs(episodes: Sequence[BagEpisode], out_dir: PathLike, *, stem: str) -> list[pathlib.Path]:
    """Write episodes as MCAP episode logs ``<stem>_ep<NNN>.mcap`` in ``out_dir`` (never overwriting).

    Every target is checked before the first is written, so a name clash writes nothing.
    """
    from shield_data.logs import EpisodeWriter

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    targets = [
        out / f"{stem}_ep{be.episode.meta.get('episode_index', k):03d}.mcap" for k, be in enumerate(episodes)
    ]
    for p in targets:
        if p.exists():
            raise LogExistsError(p)
    zeros = np.zeros(6)
    for be, p in zip(episodes, targets):
        ep = be.episode
        names = list(ep.meta["action_names"])
        with EpisodeWriter(p, meta_start=ep.meta, start_time_ns=int(ep.t_ns[0])) as log:
            log.write_state(int(ep.t_ns[0]), ep.pose_rel[0], ep.pose_abs[0], ep.velocity[0], ep.wrench[0])
            for k in range(ep.num_steps):
                # the commanded twist in SI is not known from a bag's normalised action: zeros
                log.write_step(int(ep.t_ns[k]), ep.action[k], names, zeros, ActionSource(int(ep.source[k])))
                log.write_label(
                    int(ep.t_ns[k + 1]), float(ep.reward[k]), bool(ep.terminated[k]), bool(ep.truncated[k])
                )
                j = k + 1
                log.write_state(int(ep.t_ns[j]), ep.pose_rel[j], ep.pose_abs[j], ep.velocity[j], ep.wrench[j])
            log.finish({"success": ep.success, "steps": ep.num_steps})
    return targets


def _existing_logs(out_dir: PathLike, stem: str) -> list[pathlib.Path]:
    """Episode logs of this bag already in ``out_dir`` (``<stem>_ep<NNN>.mcap``)."""
    out = pathlib.Path(out_dir)
    if not out.is_dir():
        return []
    pattern = re.compile(re.escape(stem) + r"_ep\d{3,}\.mcap")
    return sorted(p for p in out.iterdir() if pattern.fullmatch(p.name))


def bag_to_logs(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap | PathLike,
    out_dir: PathLike,
    *,
    on_report: Callable[[AlignmentReport], None] | None = None,
    **kw: Any,
) -> list[pathlib.Path]:
    """Read a bag (see :func:`read_bag_episodes`, whose keyword arguments ``kw`` are) and write one MCAP
    episode log per episode into ``out_dir`` through :class:`~shield_data.logs.EpisodeWriter`, so bags and
    sim logs share one path afterwards (``shield-data convert``, ``view``, ``check``). Episode logs have
    no camera topics: the map's cameras are not written (use :func:`convert_bag` to keep them).

    Args:
        on_report: called with the alignment report before the logs are written (the CLI prints it).

    Returns:
        The logs written, ``<bag stem>_ep<NNN>.mcap`` with the episode's index within the bag.

    Raises:
        LogExistsError: ``out_dir`` holds episode logs of this bag already (refused before the bag is
            read), or a target log exists (nothing is written).
        LogError: ``out_dir`` exists and is not a directory.
    """
    out = pathlib.Path(out_dir)
    if out.exists() and not out.is_dir():
        raise LogError(out, "is not a directory (the episode logs of a bag go into a directory)")
    stem = _log_stem(path)
    existing = _existing_logs(out, stem)
    if existing:  # refuse before reading (and reporting) the whole bag
        raise LogExistsError(existing[0])
    episodes, report = read_bag_episodes(path, topic_map, **kw)
    if on_report is not None:
        on_report(report)
    return write_bag_logs(episodes, out, stem=stem)


def convert_bag(
    path: PathLike | Sequence[PathLike],
    topic_map: TopicMap | PathLike,
    *,
    repo_id: str,
    root: PathLike,
    fps: float | None = None,
    method: str | None = None,
    staleness_s: float | None = None,
    on_stale: str | None = None,
    task: str | None = None,
    append: bool = False,
    progress: ProgressFn | None = None,
    on_report: Callable[[AlignmentReport], None] | None = None,
    command: str | None = None,
    image_mode: str = "video",
) -> ConvertReport:
    """Read a bag and write its episodes as a LeRobot v3 dataset at ``root`` (through the shared convert
    pipeline, :func:`shield_data.converters.pipeline.convert_episodes`).

    The output is checked before the bag is read. The map's cameras become ``observation.images.<name>``
    features. Episodes the alignment dropped are listed in ``report.skipped``, and so are episodes an
    ``append`` finds already in the dataset (same bag sha256 and episode index) and episodes the checker
    rejects.

    Args:
        repo_id, root: the dataset (``root`` must not exist unless ``append``).
        append: add the episodes to the existing dataset at ``root``.
        on_report: called with the alignment report before the dataset is written.
        command: the command line, recorded in the dataset's provenance.
        image_mode: camera frames as ``video`` (AV1) or lossless ``image`` (PNG) features.
        Other arguments: as for :func:`read_bag_episodes`.

    Returns:
        The :class:`~shield_data.datasets.format.ConvertReport`.

    Raises:
        DatasetError: ``root`` exists (without ``append``) or is not a dataset (with it).
        BagError: no episode is left to write (the message lists why each was skipped).
    """
    from shield_data.converters.pipeline import Candidate, convert_episodes
    from shield_data.datasets.format import check_target

    root = pathlib.Path(root)
    tm = as_map(topic_map)
    opts = Options.of(tm.align, fps, method, staleness_s, on_stale)
    if not float(opts.fps).is_integer():
        raise ConfigError("fps", opts.fps, "a LeRobot dataset needs an integer frame rate")
    check_target(root, append=append)  # before the bag is read and reported
    episodes, report = read_bag(path, tm, opts, task, progress)
    if on_report is not None:
        on_report(report)
    bag = report.bag
    skipped = [(f"{bag}#episode{e.index}", e.dropped or "") for e in report.dropped]
    candidates = (
        Candidate(
            episode=be.episode,
            where=f"{bag}#episode{be.episode.meta['episode_index']}",
            provenance={
                "source_bag": be.episode.meta["bag"],
                "source_sha256": be.episode.meta["bag_sha256"],
                "source_episode": be.episode.meta["episode_index"],
            },
        )
        for be in episodes
    )
    return convert_episodes(
        candidates,
        repo_id=repo_id,
        root=root,
        append=append,
        skipped=skipped,
        provenance={"collect": [], "convert_command": command},
        image_mode=image_mode,
        fps=int(opts.fps),
        empty_error=lambda skipped: BagError(
            bag, "no episodes to write: " + "; ".join(f"{p}: {w}" for p, w in skipped)
        ),
    )
