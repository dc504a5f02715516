"""Episode -> LeRobot v3 dataset, through ``LeRobotDataset.create / add_frame / save_episode / finalize``.

Each dataset row is one control step: ``observation.state`` (s_t), ``action`` (a_t), ``next.reward``
(r_t), ``next.done`` (terminated or truncated after a_t), ``next.truncated``, and the HIL-SERL flags
``complementary_info.is_intervention`` (a human -- demonstrator or corrector -- chose a_t) and
``complementary_info.action_source`` (schema.ActionSource). The dataset is built in a sibling temporary
directory and renamed into place only when finalised, so a killed conversion leaves no half dataset.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import shutil
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from shield_data import schema
from shield_data.episode import Episode
from shield_data.errors import DatasetError, LogError
from shield_data.schema import ActionSource


def image_key(camera: str) -> str:
    return f"{schema.OBS_IMAGES}.{camera}"


def dataset_features(action_names: list[str], cameras: dict[str, tuple[int, int, int]] | None = None,
                     image_mode: str = "video") -> dict[str, dict]:
    """LeRobot feature spec of a shield-data dataset; ``cameras`` maps names to (H, W, 3) shapes."""
    if image_mode not in ("video", "image"):
        raise DatasetError("image_mode", f"{image_mode!r}: expected 'video' or 'image' (lossless)")
    feats = {image_key(name): {"dtype": image_mode, "shape": tuple(shape), "names": ["height", "width", "channels"]}
             for name, shape in (cameras or {}).items()}
    return feats | {
        schema.OBS_STATE: {"dtype": "float32", "shape": (len(schema.STATE_NAMES),), "names": schema.STATE_NAMES},
        schema.ACTION: {"dtype": "float32", "shape": (len(action_names),), "names": list(action_names)},
        schema.REWARD: {"dtype": "float32", "shape": (1,), "names": None},
        schema.DONE: {"dtype": "bool", "shape": (1,), "names": None},
        schema.TRUNCATED: {"dtype": "bool", "shape": (1,), "names": None},
        schema.IS_INTERVENTION: {"dtype": "bool", "shape": (1,), "names": None},
        schema.ACTION_SOURCE: {"dtype": "int64", "shape": (1,), "names": None},
    }


@dataclasses.dataclass
class ConvertReport:
    """What a conversion did: episodes and frames written, logs skipped and why."""

    root: pathlib.Path
    repo_id: str
    episodes: int = 0
    frames: int = 0
    successes: int = 0
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)
    included_incomplete: list[str] = dataclasses.field(default_factory=list)


def file_sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _task_string(ep: Episode) -> str:
    return str(ep.meta.get("task_description") or ep.meta.get("task") or "insertion")


def _cameras(ep: Episode) -> dict[str, tuple[int, int, int]]:
    return {name: tuple(int(x) for x in np.shape(frames)[1:]) for name, frames in ep.images.items()}


def _add_episode(ds, ep: Episode, info: dict, episode_index: int,
                 cameras: dict[str, tuple[int, int, int]]) -> dict:
    state = ep.state()
    task = _task_string(ep)
    done = ep.terminated | ep.truncated
    if _cameras(ep) != cameras:
        raise DatasetError(info.get("source_log", f"episode {episode_index}"),
                           f"cameras {_cameras(ep)} differ from the dataset's {cameras}")
    frames = {name: ep.images[name] for name in cameras}
    for k in range(ep.num_steps):
        src = int(ep.source[k])
        imgs = {image_key(name): np.asarray(f[k], np.uint8) for name, f in frames.items()}
        ds.add_frame(imgs | {
            schema.OBS_STATE: state[k],
            schema.ACTION: np.asarray(ep.action[k], np.float32),
            schema.REWARD: np.array([ep.reward[k]], np.float32),
            schema.DONE: np.array([done[k]], bool),
            schema.TRUNCATED: np.array([ep.truncated[k]], bool),
            schema.IS_INTERVENTION: np.array([src != ActionSource.AGENT], bool),
            schema.ACTION_SOURCE: np.array([src], np.int64),
            "task": task,
        })
    ds.save_episode()
    return {
        "episode_index": episode_index,
        "task": ep.meta.get("task"),
        "success": ep.success,
        "sim_fault": bool(ep.meta.get("sim_fault", False)),
        "steps": ep.num_steps,
        "source": ep.meta.get("source", "sim"),
        "source_counts": ep.source_counts(),
        "final_state": state[-1].tolist(),
        "meta": ep.meta,
        **info,
    }


def _chain(first, rest):
    yield first
    yield from rest


def read_sidecar(root: pathlib.Path) -> list[dict]:
    """Per-episode rows of a dataset's ``meta/shield_episodes.jsonl`` (empty if absent)."""
    path = pathlib.Path(root) / schema.SHIELD_EPISODES_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


_JOURNAL = ".shield-append-journal"


def recover_interrupted_append(root: pathlib.Path) -> bool:
    """Roll back an append that was killed: restore ``meta/`` and delete data files it added."""
    root = pathlib.Path(root)
    journal = root / _JOURNAL
    if not journal.is_dir():
        return False
    before = set(json.loads((journal / "files.json").read_text()))
    for p in sorted(root.rglob("*"), reverse=True):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(_JOURNAL) or not p.is_file():
            continue
        if rel not in before:
            p.unlink()
    shutil.rmtree(root / "meta")
    shutil.copytree(journal / "meta", root / "meta")
    shutil.rmtree(journal)
    return True


def _write_provenance(root: pathlib.Path, provenance: dict | None) -> None:
    from shield_data.converters.card import PROVENANCE_FILE

    if not provenance:
        return
    path = root / PROVENANCE_FILE
    old = json.loads(path.read_text()) if path.is_file() else {}
    merged = {"collect": old.get("collect", []) + provenance.get("collect", []),
              "convert_commands": old.get("convert_commands", []) + [provenance.get("convert_command")],
              "convert_command": old.get("convert_command") or provenance.get("convert_command")}
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(merged, indent=1))
    tmp.replace(path)


def write_episodes(episodes: Iterable[tuple[Episode, dict]], *, repo_id: str, root: pathlib.Path,
                   fps: int, action_names: list[str], append: bool = False,
                   provenance: dict | None = None, image_mode: str = "video") -> ConvertReport:
    """Write (episode, sidecar-info) pairs as a LeRobot dataset at ``root``.

    A new dataset is built in a sibling temporary directory and renamed into place when finalised; it
    refuses an existing ``root``. With ``append`` the episodes are added to the existing dataset through
    ``LeRobotDataset.resume`` (old data files are not rewritten); a journal of ``meta/`` lets a killed
    append be rolled back on the next run. Camera frames (``Episode.images``) become video features
    (AV1 through PyAV, decodable with ``video_backend="pyav"``) or, with ``image_mode="image"``,
    lossless PNG images."""
    import datasets as hf_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf_datasets.disable_progress_bars()
    root = pathlib.Path(root)
    report = ConvertReport(root=root, repo_id=repo_id)
    it = iter(episodes)
    first_pair = next(it, None)
    if first_pair is None:
        raise DatasetError(root, "no episodes to write")
    cameras = _cameras(first_pair[0])
    small = {n: c for n, c in cameras.items() if min(c[:2]) < 32}
    if image_mode == "video" and small:
        raise DatasetError(root, f"cameras {small} are smaller than 32 px, which the AV1 video encoder cannot "
                                 f"encode; convert them as lossless images (--images image)")
    pairs = _chain(first_pair, it)
    if append:
        if not (root / "meta" / "info.json").is_file():
            raise DatasetError(root, "cannot append: not an existing LeRobot dataset")
        recover_interrupted_append(root)
        sidecar = read_sidecar(root)
        journal = root / _JOURNAL
        files = [p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()]
        shutil.copytree(root / "meta", journal / "meta")
        (journal / "files.json").write_text(json.dumps(files))
        ds = LeRobotDataset.resume(repo_id, root=root, video_backend="pyav")
        have = {k[len(schema.OBS_IMAGES) + 1:]: tuple(v["shape"]) for k, v in ds.meta.features.items()
                if k.startswith(schema.OBS_IMAGES + ".")}
        if have != cameras:
            recover_interrupted_append(root)
            raise DatasetError(root, f"cannot append episodes with cameras {cameras} to a dataset with {have}")
        first = ds.meta.total_episodes
        target = root
    else:
        if root.exists():
            raise DatasetError(root, "exists already, not overwriting (use --append to add episodes)")
        target = root.with_name(f".{root.name}.partial-{os.getpid()}")
        for stale in root.parent.glob(f".{root.name}.partial-*"):
            shutil.rmtree(stale, ignore_errors=True)  # left by a killed conversion
        root.parent.mkdir(parents=True, exist_ok=True)
        ds = LeRobotDataset.create(repo_id, fps=fps, features=dataset_features(action_names, cameras, image_mode),
                                   root=target, use_videos=image_mode == "video" and bool(cameras),
                                   robot_type=str(first_pair[0].meta.get("robot_type") or f"shield_data_{first_pair[0].meta.get('source', 'sim')}"),
                                   video_backend="pyav")
        sidecar, first = [], 0
    try:
        if append and ds.meta.fps != fps:
            raise DatasetError(root, f"cannot append {fps} Hz episodes to a {ds.meta.fps} Hz dataset")
        for ep, info in pairs:
            sidecar.append(_add_episode(ds, ep, info, first + report.episodes, cameras))
            report.episodes += 1
            report.frames += ep.num_steps
            report.successes += int(ep.success)
        if report.episodes == 0:
            raise DatasetError(root, "no episodes to write")
        ds.finalize()
        tmp_side = target / (schema.SHIELD_EPISODES_FILE + ".tmp")
        with open(tmp_side, "w") as fh:
            for row in sidecar:
                fh.write(json.dumps(row) + "\n")
        tmp_side.replace(target / schema.SHIELD_EPISODES_FILE)
        _write_provenance(target, provenance)
        if append:
            shutil.rmtree(root / _JOURNAL)
        else:
            os.replace(target, root)
    except BaseException:
        try:
            ds.finalize()
        finally:
            if append:
                recover_interrupted_append(root)
            else:
                shutil.rmtree(target, ignore_errors=True)
        raise
    return report


def convert_logs(log_dir: pathlib.Path, *, repo_id: str, root: pathlib.Path, include_incomplete: bool = False,
                 append: bool = False, progress: Callable[[Iterator], Iterator] | None = None,
                 command: str | None = None, image_mode: str = "video") -> ConvertReport:
    """Convert every ``*.mcap`` episode log under ``log_dir`` into one LeRobot dataset at ``root``.

    Each log is checked first (``shield_data.check``); logs with errors (a physics fault, NaN, broken
    flags) and, unless ``include_incomplete``, logs without a footer are skipped and reported. With
    ``append``, logs whose hash the dataset already holds are refused as duplicates."""
    from shield_data.check import CheckReport, check_episode
    from shield_data.logs import list_episode_logs, read_episode
    from shield_data.logs.mcap_log import IncompleteLogError

    log_dir = pathlib.Path(log_dir)
    paths = list_episode_logs(log_dir)
    skipped: list[tuple[str, str]] = []
    incomplete: list[str] = []
    loaded: list[tuple[Episode, dict]] = []
    it: Iterator = iter(paths)
    if progress is not None:
        it = progress(it)
    fps: int | None = None
    action_names: list[str] | None = None
    known = {row.get("source_sha256") for row in read_sidecar(root)} if append else set()
    for p in it:
        digest = file_sha256(p)
        if digest in known:
            skipped.append((str(p), f"duplicate: the dataset already holds a log with sha256 {digest[:12]}…"))
            continue
        try:
            ep = read_episode(p, allow_incomplete=include_incomplete)
        except IncompleteLogError as exc:  # a crash's footer-less log: skipped unless included
            skipped.append((str(p), str(exc)))
            continue
        if ep.num_steps == 0:
            skipped.append((str(p), "no complete control steps"))
            continue
        verdict = CheckReport(target=str(p))
        check_episode(ep, str(p), verdict)
        if verdict.errors:
            skipped.append((str(p), "; ".join(f"{f.check}: {f.message}" for f in verdict.errors)))
            continue
        if not ep.complete:
            incomplete.append(str(p))
        hz = int(round(float(ep.meta.get("control_hz", 20))))
        names = list(ep.meta.get("action_names") or [f"a{i}" for i in range(ep.action.shape[1])])
        if fps is None:
            fps, action_names = hz, names
        elif hz != fps or names != action_names:
            raise LogError(p, f"control rate {hz} Hz / actions {names} differ from the first log's "
                              f"{fps} Hz / {action_names}; convert them into separate datasets")
        known.add(digest)
        loaded.append((ep, {"source_log": str(p.resolve()), "source_sha256": digest, "complete_log": ep.complete}))
    if not loaded:
        raise LogError(log_dir, f"no convertible episode logs ({len(skipped)} skipped: "
                                f"{skipped[0][1] if skipped else 'none found'})")
    assert fps is not None and action_names is not None
    collects = [json.loads(p.read_text()) for p in sorted(log_dir.glob("collect_*.json"))]
    report = write_episodes(loaded, repo_id=repo_id, root=root, fps=fps, action_names=action_names, append=append,
                            provenance={"collect": collects, "convert_command": command}, image_mode=image_mode)
    from shield_data.converters.card import write_card

    write_card(root, repo_id)
    report.skipped, report.included_incomplete = skipped, incomplete
    return report
