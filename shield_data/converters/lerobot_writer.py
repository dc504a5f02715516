"""MCAP episode logs -> LeRobot v3 dataset: ``convert_logs``, a thin caller of the shared convert pipeline.

The dataset format itself (features, sidecar, the temp-dir swap-in and append journal) is owned by
:mod:`shield_data.datasets.format`; the names below it re-exports are kept for old imports.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from collections.abc import Iterator
from typing import Any

import numpy as np

from shield_data.converters.pipeline import Candidate, convert_episodes, file_sha256
from shield_data.datasets.format import (
    ConvertReport,
    check_target,
    dataset_features,
    image_key,
    read_sidecar,
    recover_interrupted_append,
)
from shield_data.datasets.format import write_dataset as write_episodes
from shield_data.episode import Episode
from shield_data.errors import LogError
from shield_data.executors import Executor, in_process
from shield_data.progress import ProgressSink, StageAdvanced, StageFinished, StageStarted, emit, tracked

__all__ = ["ConvertReport", "convert_logs", "dataset_features", "file_sha256", "image_key", "read_collect_records",
           "read_sidecar", "recover_interrupted_append", "write_episodes"]


def read_collect_records(log_dir: pathlib.Path) -> list[dict]:
    """The collector's ``collect_*.json`` records of a log directory; a malformed one is a ``LogError``."""
    out = []
    for path in sorted(pathlib.Path(log_dir).glob("collect_*.json")):
        try:
            rec = json.loads(path.read_bytes().decode("utf-8"))
        except UnicodeDecodeError as exc:
            raise LogError(path, f"collect record is not UTF-8 ({exc.reason} at byte {exc.start})") from None
        except json.JSONDecodeError as exc:
            raise LogError(path, f"collect record is not valid JSON ({exc.msg} at line {exc.lineno} column "
                                 f"{exc.colno})") from None
        except OSError as exc:
            raise LogError(path, f"cannot read the collect record: {exc.strerror or exc}") from None
        if not isinstance(rec, dict):
            raise LogError(path, f"collect record must be a JSON object, got {type(rec).__name__}")
        out.append(rec)
    return out


def convert_logs(log_dir: pathlib.Path, *, repo_id: str, root: pathlib.Path, include_incomplete: bool = False,
                 append: bool = False, progress: ProgressSink | None = None,
                 command: str | None = None, image_mode: str = "video",
                 executor: Executor | None = None) -> ConvertReport:
    """Convert every ``*.mcap`` episode log under ``log_dir`` into one LeRobot dataset at ``root``.

    The output is refused first (an existing ``root`` unless ``append``). Each log is then read (lazily,
    so ``progress`` gets the ``read logs`` stage's events as they are read) and checked by the pipeline: logs with errors (a physics fault,
    NaN, broken flags) and, unless ``include_incomplete``, logs without a footer are skipped and reported.
    Logs whose hash the dataset already holds are skipped as duplicates.

    With a worker ``executor`` the logs are hashed, read and decoded in parallel (each worker returns the
    episode's arrays), and this process's one writer takes them in log order: the dataset is the same as a
    single-process conversion's, with the same dedupe, sidecar and provenance."""
    from shield_data.logs import list_episode_logs

    log_dir, root = pathlib.Path(log_dir), pathlib.Path(root)
    check_target(root, append=append)
    paths = list_episode_logs(log_dir)
    collects = read_collect_records(log_dir)
    skipped: list[tuple[str, str]] = []

    def read_all() -> Iterator[tuple[pathlib.Path, dict[str, Any]]]:
        jobs = [{"path": str(p), "include_incomplete": include_incomplete} for p in paths]
        if in_process(executor):
            yield from ((p, _read_log(job)) for p, job in zip(tracked(paths, progress, "read logs", len(paths),
                                                                       unit="log"), jobs, strict=True))
            return
        assert executor is not None
        emit(progress, StageStarted("read logs", total=len(paths), unit="log"))
        for i, r in executor.map(_no_state, _read_log_job, jobs, ordered=True, progress=progress):
            yield paths[i], {**r, "episode": _episode_from_plain(r["episode"]) if "episode" in r else None}
            emit(progress, StageAdvanced("read logs", done=i + 1, total=len(paths)))
        emit(progress, StageFinished("read logs"))

    def candidates() -> Iterator[Candidate]:
        for p, r in read_all():
            if r["episode"] is None:  # a crash's footer-less log: skipped unless included
                skipped.append((str(p), r["incomplete"]))
                continue
            ep = r["episode"]
            yield Candidate(episode=ep, where=str(p),
                            provenance={"source_log": str(p.resolve()), "source_sha256": r["sha256"],
                                        "complete_log": ep.complete})

    def empty(skipped: list[tuple[str, str]]) -> LogError:
        return LogError(log_dir, f"no convertible episode logs ({len(skipped)} skipped: "
                                 f"{skipped[0][1] if skipped else 'none found'})")

    return convert_episodes(candidates(), repo_id=repo_id, root=root, append=append, skipped=skipped,
                            provenance={"collect": collects, "convert_command": command}, image_mode=image_mode,
                            empty_error=empty)


def _read_log(job: dict[str, Any]) -> dict[str, Any]:
    """Hash and read one log: ``{"sha256", "episode"}``, the episode None (with ``"incomplete"``, the reason)
    for a footer-less log that is not included."""
    from shield_data.logs import IncompleteLogError, read_episode

    p = pathlib.Path(job["path"])
    digest = file_sha256(p)
    try:
        ep = read_episode(p, allow_incomplete=job["include_incomplete"])
    except IncompleteLogError as exc:
        return {"sha256": digest, "episode": None, "incomplete": str(exc)}
    return {"sha256": digest, "episode": ep}


def _no_state() -> None:
    """A log reader's worker needs no state."""


def _read_log_job(state: None, job: dict[str, Any]) -> dict[str, Any]:
    """:func:`_read_log` in a worker: the episode as plain values (its metadata as JSON, its arrays)."""
    r = _read_log(job)
    if r["episode"] is None:
        del r["episode"]
    else:
        r["episode"] = _episode_to_plain(r["episode"])
    return r


def _episode_to_plain(ep: Episode) -> dict[str, Any]:
    out: dict[str, Any] = {f.name: getattr(ep, f.name) for f in dataclasses.fields(ep)
                           if f.name not in ("meta", "images", "complete")}
    out["meta_json"] = json.dumps(ep.meta)
    out["complete"] = bool(ep.complete)
    out["images"] = {name: np.asarray(frames) for name, frames in ep.images.items()}
    return out


def _episode_from_plain(d: dict[str, Any]) -> Episode:
    kw = {k: v for k, v in d.items() if k != "meta_json"}
    return Episode(meta=json.loads(d["meta_json"]), **kw)
