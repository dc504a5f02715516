"""The one convert pipeline of logs and bags: dedupe by source hash, check, one fps/action set, write, card."""

from __future__ import annotations

import dataclasses
import hashlib
import pathlib
from collections.abc import Callable, Iterable

from shield_data.check import CheckReport, check_episode
from shield_data.converters.card import write_card
from shield_data.datasets.format import ConvertReport, check_target, read_sidecar, write_dataset
from shield_data.episode import Episode
from shield_data.errors import DatasetError, ShieldDataError

DEFAULT_FPS = 20
"""Control rate assumed for an episode whose metadata has no ``control_hz``."""


@dataclasses.dataclass
class Candidate:
    """An episode offered for conversion.

    Attributes:
        episode: the episode.
        where: how reports name it: a log path, or ``f"{bag}#episode{i}"``.
        provenance: its sidecar fields: ``source_log`` or ``source_bag``, ``source_sha256``,
            ``source_episode`` (bags), ``complete_log``, ...
    """

    episode: Episode
    where: str
    provenance: dict


def file_sha256(path: pathlib.Path) -> str:
    """Hex SHA-256 of a file's bytes (the source hash a dataset dedupes by)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _source_key(prov: dict) -> tuple[object, object]:
    return prov.get("source_sha256"), prov.get("source_episode")


def _default_empty_error(root: pathlib.Path) -> Callable[[list[tuple[str, str]]], ShieldDataError]:
    def make(skipped: list[tuple[str, str]]) -> ShieldDataError:
        first = f"; first: {skipped[0][0]}: {skipped[0][1]}" if skipped else ""
        return DatasetError(root, f"no episodes to write ({len(skipped)} skipped{first})")

    return make


def convert_episodes(candidates: Iterable[Candidate], *, repo_id: str, root: pathlib.Path, append: bool = False,
                     skipped: list[tuple[str, str]] | None = None, provenance: dict | None = None,
                     image_mode: str = "video", fps: int | None = None,
                     empty_error: Callable[[list[tuple[str, str]]], ShieldDataError] | None = None) -> ConvertReport:
    """Write the acceptable ``candidates`` as a LeRobot dataset at ``root`` and its card.

    The output is checked before any candidate is drawn (an existing ``root`` is refused unless
    ``append``). A candidate is skipped, with its reason, when the dataset (or an earlier candidate)
    already holds its ``(source_sha256, source_episode)`` (reason ``"duplicate: ..."``), when it has no
    control step, or when :func:`shield_data.check.check_episode` finds errors in it. Every written
    episode must share the first one's control rate (``episode.meta["control_hz"]``, unless ``fps`` is
    given) and action names.

    Args:
        candidates: drawn lazily, so a reader behind them can show progress.
        skipped: entries skipped before the pipeline (they come first in the report); the list is
            extended in place, so a lazy source may append its own as it goes.
        provenance: dataset-level provenance (``collect`` list, ``convert_command``).
        empty_error: the error raised when nothing is left to write, given the skipped entries;
            default a ``DatasetError`` naming ``root``.

    Returns:
        The writer's :class:`ConvertReport` with ``skipped`` and ``included_incomplete`` filled in.
    """
    root = pathlib.Path(root)
    check_target(root, append=append)
    skipped = skipped if skipped is not None else []
    known = {_source_key(row) for row in read_sidecar(root)} if append else set()
    incomplete: list[str] = []
    accepted: list[tuple[Episode, dict]] = []
    rate: int | None = None
    action_names: list[str] | None = None
    for cand in candidates:
        ep, key = cand.episode, _source_key(cand.provenance)
        if key[0] is not None and key in known:
            which = "a source" if key[1] is None else f"episode {key[1]} of the source"
            skipped.append((cand.where, f"duplicate: the dataset already holds {which} with sha256 "
                                        f"{str(key[0])[:12]}…"))
            continue
        if ep.num_steps == 0:
            skipped.append((cand.where, "no complete control steps"))
            continue
        verdict = CheckReport(target=cand.where)
        check_episode(ep, cand.where, verdict)
        if verdict.errors:
            skipped.append((cand.where, "; ".join(f"{f.check}: {f.message}" for f in verdict.errors)))
            continue
        hz = fps if fps is not None else int(round(float(ep.meta.get("control_hz", DEFAULT_FPS))))
        names = list(ep.meta.get("action_names") or [f"a{i}" for i in range(ep.action.shape[1])])
        if rate is None:
            rate, action_names = hz, names
        elif hz != rate or names != action_names:
            raise DatasetError(cand.where, f"control rate {hz} Hz / actions {names} differ from the first "
                                           f"episode's {rate} Hz / {action_names}; convert them into separate "
                                           f"datasets")
        if not ep.complete:
            incomplete.append(cand.where)
        if key[0] is not None:
            known.add(key)
        accepted.append((ep, dict(cand.provenance)))
    if not accepted:
        raise (empty_error or _default_empty_error(root))(skipped)
    assert rate is not None and action_names is not None
    report = write_dataset(accepted, repo_id=repo_id, root=root, fps=rate, action_names=action_names,
                           append=append, provenance=provenance, image_mode=image_mode)
    write_card(root, repo_id)
    report.skipped, report.included_incomplete = skipped, incomplete
    return report
