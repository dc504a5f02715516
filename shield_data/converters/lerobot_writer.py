"""MCAP episode logs -> LeRobot v3 dataset: ``convert_logs``, a thin caller of the shared convert pipeline.

The dataset format itself (features, sidecar, the temp-dir swap-in and append journal) is owned by
:mod:`shield_data.datasets.format`; the names below it re-exports are kept for old imports.
"""

from __future__ import annotations

import json
import pathlib
from collections.abc import Iterator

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
from shield_data.errors import LogError
from shield_data.progress import ProgressSink, tracked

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
                 command: str | None = None, image_mode: str = "video") -> ConvertReport:
    """Convert every ``*.mcap`` episode log under ``log_dir`` into one LeRobot dataset at ``root``.

    The output is refused first (an existing ``root`` unless ``append``). Each log is then read (lazily,
    so ``progress`` gets the ``read logs`` stage's events as they are read) and checked by the pipeline: logs with errors (a physics fault,
    NaN, broken flags) and, unless ``include_incomplete``, logs without a footer are skipped and reported.
    Logs whose hash the dataset already holds are skipped as duplicates."""
    from shield_data.logs import IncompleteLogError, list_episode_logs, read_episode

    log_dir, root = pathlib.Path(log_dir), pathlib.Path(root)
    check_target(root, append=append)
    paths = list_episode_logs(log_dir)
    collects = read_collect_records(log_dir)
    skipped: list[tuple[str, str]] = []

    def candidates() -> Iterator[Candidate]:
        for p in tracked(paths, progress, "read logs", len(paths), unit="log"):
            digest = file_sha256(p)
            try:
                ep = read_episode(p, allow_incomplete=include_incomplete)
            except IncompleteLogError as exc:  # a crash's footer-less log: skipped unless included
                skipped.append((str(p), str(exc)))
                continue
            yield Candidate(episode=ep, where=str(p),
                            provenance={"source_log": str(p.resolve()), "source_sha256": digest,
                                        "complete_log": ep.complete})

    def empty(skipped: list[tuple[str, str]]) -> LogError:
        return LogError(log_dir, f"no convertible episode logs ({len(skipped)} skipped: "
                                 f"{skipped[0][1] if skipped else 'none found'})")

    return convert_episodes(candidates(), repo_id=repo_id, root=root, append=append, skipped=skipped,
                            provenance={"collect": collects, "convert_command": command}, image_mode=image_mode,
                            empty_error=empty)
