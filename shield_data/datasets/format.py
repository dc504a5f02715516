"""The shield-data LeRobot dataset format: feature spec, sidecar and provenance I/O, columns, the one writer."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import re
import shutil
from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from shield_data import schema
from shield_data.episode import Episode
from shield_data.errors import DatasetError, one_line
from shield_data.files import atomic_path, write_atomic
from shield_data.schema import ActionSource

PROVENANCE_FILE = "meta/shield_provenance.json"
"""How the dataset was made: collect runs and convert commands (merged over appends)."""
INFO_FILE = "meta/info.json"
JOURNAL = ".shield-append-journal"
"""Directory inside a dataset that journals an append in progress (``meta/`` copy + file list)."""
FPS_RANGE = (1, 10_000)
"""Accepted ``fps`` of a dataset: anything outside is a corrupted ``info.json``, not a robot."""


def image_key(camera: str) -> str:
    """Feature key of a camera's frames."""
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


# ---------------------------------------------------------------- info.json and opening a dataset


def read_info(root: pathlib.Path) -> dict:
    """``meta/info.json`` of a dataset, validated enough that LeRobot can be handed it (fps, features)."""
    path = pathlib.Path(root) / INFO_FILE
    if not path.is_file():
        raise DatasetError(root, "not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise DatasetError(path, f"not UTF-8 ({exc.reason} at byte {exc.start})") from None
    except json.JSONDecodeError as exc:
        raise DatasetError(path, f"not valid JSON ({exc.msg} at line {exc.lineno} column {exc.colno})") from None
    if not isinstance(info, dict):
        raise DatasetError(path, f"expected a JSON object, got {type(info).__name__}")
    fps = info.get("fps")
    lo, hi = FPS_RANGE
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not math.isfinite(fps) or not lo <= fps <= hi:
        raise DatasetError(path, f"fps={fps!r}: must be a finite number in {lo}..{hi}")
    feats = info.get("features")
    if not isinstance(feats, dict) or not feats:
        raise DatasetError(path, f"features={one_line(feats, 80)}: must be a non-empty object")
    for key, ft in feats.items():
        if not isinstance(ft, dict) or not isinstance(ft.get("dtype"), str):
            raise DatasetError(path, f"features.{key}={one_line(ft, 80)}: needs a 'dtype' string")
        shape = ft.get("shape")
        if (not isinstance(shape, list | tuple) or not shape
                or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 1 for n in shape)):
            raise DatasetError(path, f"features.{key}.shape={shape!r}: must be a list of positive integers")
    for key in ("total_episodes", "total_frames"):
        n = info.get(key)
        if n is not None and (isinstance(n, bool) or not isinstance(n, int) or n < 0):
            raise DatasetError(path, f"{key}={n!r}: must be a non-negative integer")
    return info


def _check_local(repo_id: str, root: str | pathlib.Path | None) -> pathlib.Path | None:
    """Validate a dataset's ``info.json`` (fps, features) before LeRobot reads it: at a local ``root``, or
    ``repo_id`` in the cache when it is already there."""
    if root is not None:
        root = pathlib.Path(root)
        if not root.is_dir():
            raise DatasetError(root, "no such dataset directory")
        read_info(root)
        return root
    from lerobot.utils.constants import HF_LEROBOT_HOME

    cached = pathlib.Path(HF_LEROBOT_HOME) / repo_id
    if (cached / INFO_FILE).is_file():
        read_info(cached)
    return None


@contextlib.contextmanager
def _lerobot_errors(where: object, what: str):
    """LeRobot raises many kinds (multi-line ones too): name the dataset, keep the gist, on one line."""
    try:
        yield
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(where, f"cannot load with {what}: {type(exc).__name__}: {_gist(exc)}") from exc


def load_dataset(repo_id: str, root: str | pathlib.Path | None = None):
    """Open a LeRobot dataset (local ``root``, or ``repo_id`` in the Hugging Face cache) with clear errors.

    A local ``info.json`` is validated (fps, features) before LeRobot reads it; LeRobot's own errors come
    back as one-line ``DatasetError``s naming the dataset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = _check_local(repo_id, root)
    with _lerobot_errors(root or repo_id, "LeRobotDataset"):
        return LeRobotDataset(repo_id, root=root, video_backend="pyav")


def load_metadata(repo_id: str, root: str | pathlib.Path):
    """Open the metadata of the local dataset at ``root`` (``LeRobotDatasetMetadata``: info, codebase version,
    tasks, episodes, stats) with the same checks and one-line errors as :func:`load_dataset`, without
    loading its data (see :func:`data_table`)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = _check_local(repo_id, root)
    with _lerobot_errors(root, "LeRobotDatasetMetadata"):
        return LeRobotDatasetMetadata(repo_id, root)


_COMMAND = re.compile(r"python -m [\w.]+(?: --[\w-]+=\S+)*")


def _gist(exc: BaseException) -> str:
    """A library's (multi-line) message on one line: its first two sentences and any command it suggests."""
    parts = [p for p in one_line(exc, limit=1 << 30).split("; ") if p.strip(" `")]
    head = "; ".join(parts[:2])
    cmd = _COMMAND.search(str(exc))
    if cmd and cmd.group(0) not in head:
        head += f"; suggested: {cmd.group(0)}"
    cause = exc.__cause__ or exc.__context__
    if cause is not None and str(cause) and str(cause) not in head:  # e.g. datasets' generic wrapper error
        head += f" ({type(cause).__name__}: {one_line(cause, limit=200)})"
    return one_line(head, limit=400)


def table_of(ds) -> pa.Table:
    """The Arrow table behind an open ``LeRobotDataset``."""
    return _arrow(ds.hf_dataset)


def _arrow(hf_dataset) -> pa.Table:
    data = hf_dataset.data
    return data.table if hasattr(data, "table") else data


def data_files(meta) -> list[pathlib.Path]:
    """The data parquet files that an open ``LeRobotDatasetMetadata`` lists for its episodes, in the order
    LeRobot reads them (sorted paths)."""
    if meta.episodes is None or len(meta.episodes) == 0:
        raise DatasetError(meta.root, "no episodes in meta/episodes")
    eps = _arrow(meta.episodes)
    try:
        pairs = np.unique(np.stack([column(eps, "data/chunk_index", meta.root).reshape(-1).astype(np.int64),
                                    column(eps, "data/file_index", meta.root).reshape(-1).astype(np.int64)], 1),
                          axis=0)
    except pa.ArrowException as exc:
        raise DatasetError(meta.root, f"meta/episodes: data/chunk_index or data/file_index unreadable "
                                      f"({one_line(exc, 200)})") from None
    return sorted(pathlib.Path(meta.root) / meta.data_path.format(chunk_index=int(c), file_index=int(f))
                  for c, f in pairs)


def data_columns(meta) -> list[str]:
    """The columns of a dataset's data files according to its metadata (LeRobot's Hugging Face features:
    every feature but the videos)."""
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    return list(get_hf_features_from_features(meta.features))


def data_table(meta, columns: Iterable[str]) -> pa.Table:
    """``columns`` of a local dataset's data, read straight from the parquet files its metadata lists.

    ``meta`` is an open ``LeRobotDatasetMetadata`` (:func:`load_metadata`). The table holds the same rows,
    in the same order and of the same types as ``table_of(LeRobotDataset(...))`` (each column cast to
    LeRobot's Hugging Face feature type), but only ``columns`` (each one of :func:`data_columns`): it skips the
    ``datasets`` library's conversion of every column into an Arrow cache, which costs minutes for millions
    of rows. Files are memory-mapped. Raises ``DatasetError`` naming the file for a missing or unreadable
    file, columns that differ from ``info.json``'s features, a value that does not fit its feature's type,
    and an episode of ``meta/episodes`` that no file holds."""
    import pyarrow.parquet as pq
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    target = get_hf_features_from_features(meta.features).arrow_schema
    columns = list(columns)
    tables = []
    for path in data_files(meta):
        if not path.is_file():
            raise DatasetError(path, "data file listed in meta/episodes is missing")
        try:
            pf = pq.ParquetFile(path, memory_map=True)
            names = pf.schema_arrow.names
            if set(names) != set(target.names):
                raise DatasetError(path, f"columns differ from info.json's features: missing "
                                         f"{sorted(set(target.names) - set(names))}, not in features "
                                         f"{sorted(set(names) - set(target.names))}")
            table = pf.read(columns=[c for c in columns if c in names])
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(path, f"unreadable parquet file: {one_line(exc, 200)}") from None
        for i, key in enumerate(table.column_names):
            want = target.field(key).type
            if table.schema.field(key).type != want:
                try:
                    table = table.set_column(i, pa.field(key, want), table.column(key).cast(want))
                except (pa.ArrowException, ValueError) as exc:
                    raise DatasetError(path, f"feature {key!r}: {table.schema.field(key).type} does not cast to "
                                             f"{want} ({one_line(exc, 200)})") from None
        tables.append(table)
    table = pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    if "episode_index" in table.column_names:
        held = np.zeros(meta.total_episodes, bool)
        ep = column(table, "episode_index", meta.root).reshape(-1)
        held[ep[(ep >= 0) & (ep < len(held))]] = True
        if not held.all():
            missing = np.flatnonzero(~held)
            raise DatasetError(meta.root, f"no data rows for episodes {missing[:5].tolist()}"
                                          f"{' ...' if len(missing) > 5 else ''} of meta/episodes "
                                          f"({len(missing)} of {len(held)})")
    return table


def column(table: pa.Table, key: str, where: object) -> np.ndarray:
    """Column ``key`` of a dataset's Arrow table as numpy: (N,) for scalars, (N, D) for list features."""
    if key not in table.column_names:
        raise DatasetError(where, f"missing feature {key!r}; dataset has {sorted(table.column_names)}")
    col = table.column(key).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        if len(col) and flat.size % len(col):
            raise DatasetError(where, f"feature {key!r} has rows of different lengths")
        return flat.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


# ---------------------------------------------------------------- sidecar and provenance


def read_sidecar(root: pathlib.Path) -> list[dict]:
    """Per-episode rows of a dataset's ``meta/shield_episodes.jsonl`` (empty if absent).

    Raises ``DatasetError`` naming the file and line for a line that is not UTF-8, not JSON (e.g. cut)
    or not a JSON object."""
    path = pathlib.Path(root) / schema.SHIELD_EPISODES_FILE
    if not path.is_file():
        return []
    rows = []
    for i, raw in enumerate(path.read_bytes().split(b"\n"), 1):
        try:
            line = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise DatasetError(path, f"line {i}: not UTF-8 ({exc.reason} at byte {exc.start})") from None
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            raise DatasetError(path, f"line {i}: not valid JSON, cut or corrupted ({exc.msg} at column "
                                     f"{exc.colno})") from None
        if not isinstance(row, dict):
            raise DatasetError(path, f"line {i}: expected a JSON object, got {type(row).__name__}")
        rows.append(row)
    return rows


def write_sidecar(root: pathlib.Path, rows: Iterable[dict]) -> None:
    """Write ``meta/shield_episodes.jsonl`` through a temp file (replaced atomically)."""
    path = pathlib.Path(root) / schema.SHIELD_EPISODES_FILE
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        for row in rows:
            fh.write(json.dumps(row) + "\n")


def sidecar_by_episode(rows: list[dict], where: object) -> dict[int, dict]:
    """Sidecar rows keyed by their integer ``episode_index``."""
    out = {}
    for row in rows:
        k = row.get("episode_index")
        if isinstance(k, bool) or not isinstance(k, int):
            raise DatasetError(where, f"sidecar row has episode_index={k!r}, not an integer")
        out[k] = row
    return out


def final_states(root: pathlib.Path) -> dict[int, np.ndarray]:
    """The logged final state (s_T) of each episode, from the sidecar."""
    path = pathlib.Path(root) / schema.SHIELD_EPISODES_FILE
    fast = _final_states_arrow(path) if path.is_file() else None
    if fast is not None:
        return fast
    rows = sidecar_by_episode(read_sidecar(root), path)
    out = {}
    for k, row in rows.items():
        if "final_state" in row:
            try:
                out[k] = np.asarray(row["final_state"], np.float32).reshape(-1)
            except (TypeError, ValueError):
                raise DatasetError(path, f"episode {k}: final_state is not a list of numbers") from None
    return out


def _final_states_arrow(path: pathlib.Path) -> dict[int, np.ndarray] | None:
    """:func:`final_states` through pyarrow's JSON reader, which parses only ``episode_index`` and
    ``final_state`` (the sidecar of 3.6M steps is 160 MB: about 10x faster than ``json.loads`` line by line).

    None wherever the answer could differ from the line-by-line reading, which then gives it (or its error
    naming the line): text that is not UTF-8, a line that is not one JSON object, a missing or null
    ``episode_index`` or ``final_state``, a value of another type."""
    import pyarrow.json as pj

    raw = path.read_bytes()
    try:
        raw.decode("utf-8")
        table = pj.read_json(pa.BufferReader(raw), parse_options=pj.ParseOptions(
            explicit_schema=pa.schema([("episode_index", pa.int64()), ("final_state", pa.list_(pa.float64()))]),
            unexpected_field_behavior="ignore"))
    except (UnicodeDecodeError, pa.ArrowException):
        return None
    episodes, states = table.column("episode_index"), table.column("final_state").combine_chunks()
    if (table.num_rows != sum(1 for line in raw.split(b"\n") if line.strip()) or episodes.null_count
            or states.null_count or states.flatten().null_count):
        return None
    offsets = states.offsets.to_numpy()
    values = states.flatten().to_numpy().astype(np.float32)
    offsets = offsets - offsets[0]
    return {k: values[a:b] for k, a, b in zip(episodes.to_numpy().tolist(), offsets[:-1].tolist(),
                                               offsets[1:].tolist(), strict=True)}


def read_provenance(root: pathlib.Path) -> dict:
    """``meta/shield_provenance.json`` (empty if absent)."""
    path = pathlib.Path(root) / PROVENANCE_FILE
    if not path.is_file():
        return {}
    try:
        prov = json.loads(path.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(path, f"not valid UTF-8 JSON: {one_line(exc)}") from None
    if not isinstance(prov, dict):
        raise DatasetError(path, f"expected a JSON object, got {type(prov).__name__}")
    return prov


def merge_provenance(old: dict, new: dict) -> dict:
    """Provenance after a conversion ``new`` (``collect`` list, ``convert_command``) added to ``old``."""
    return {"collect": old.get("collect", []) + new.get("collect", []),
            "convert_commands": old.get("convert_commands", []) + [new.get("convert_command")],
            "convert_command": old.get("convert_command") or new.get("convert_command")}


def write_provenance(root: pathlib.Path, provenance: dict | None) -> None:
    """Merge ``provenance`` into the dataset's provenance file (through a temp file)."""
    if not provenance:
        return
    path = pathlib.Path(root) / PROVENANCE_FILE
    merged = merge_provenance(read_provenance(root), provenance)
    write_atomic(path, json.dumps(merged, indent=1))


# ---------------------------------------------------------------- writing


def check_target(root: pathlib.Path, *, append: bool) -> None:
    """Refuse an output before anything is read: an existing ``root`` (unless appending), or, when
    appending, a ``root`` that is not a dataset."""
    root = pathlib.Path(root)
    if append:
        if not (root / INFO_FILE).is_file():
            raise DatasetError(root, "cannot append: not an existing LeRobot dataset")
    elif root.exists():
        raise DatasetError(root, "exists already, not overwriting (use --append to add episodes)")


def recover_interrupted_append(root: pathlib.Path) -> bool:
    """Roll back an append that was killed: restore ``meta/`` and delete data files it added."""
    root = pathlib.Path(root)
    journal = root / JOURNAL
    if not journal.is_dir():
        return False
    before = set(json.loads((journal / "files.json").read_text()))
    for p in sorted(root.rglob("*"), reverse=True):
        rel = p.relative_to(root).as_posix()
        if rel.startswith(JOURNAL) or not p.is_file():
            continue
        if rel not in before:
            p.unlink()
    shutil.rmtree(root / "meta")
    shutil.copytree(journal / "meta", root / "meta")
    shutil.rmtree(journal)
    return True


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


def write_dataset(episodes_with_provenance: Iterable[tuple[Episode, dict]], *, repo_id: str, root: pathlib.Path,
                  fps: int, action_names: list[str], append: bool = False,
                  provenance: dict | None = None, image_mode: str = "video") -> ConvertReport:
    """Write (episode, sidecar-fields) pairs as a LeRobot dataset at ``root``.

    A new dataset is built in a sibling temporary directory and renamed into place when finalised; it
    refuses an existing ``root``. With ``append`` the episodes are added to the existing dataset through
    ``LeRobotDataset.resume`` (old data files are not rewritten); a journal of ``meta/`` lets a killed
    append be rolled back on the next run. Camera frames (``Episode.images``) become video features
    (AV1 through PyAV, decodable with ``video_backend="pyav"``) or, with ``image_mode="image"``,
    lossless PNG images. ``provenance`` (``collect`` list, ``convert_command``) is merged into
    ``meta/shield_provenance.json``."""
    import datasets as hf_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    hf_datasets.disable_progress_bars()
    root = pathlib.Path(root)
    check_target(root, append=append)
    report = ConvertReport(root=root, repo_id=repo_id)
    it = iter(episodes_with_provenance)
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
        recover_interrupted_append(root)
        sidecar = read_sidecar(root)
        journal = root / JOURNAL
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
        target = root.with_name(f".{root.name}.partial-{os.getpid()}")
        for stale in root.parent.glob(f".{root.name}.partial-*"):
            shutil.rmtree(stale, ignore_errors=True)  # left by a killed conversion
        root.parent.mkdir(parents=True, exist_ok=True)
        robot_type = str(first_pair[0].meta.get("robot_type")
                         or f"shield_data_{first_pair[0].meta.get('source', 'sim')}")
        ds = LeRobotDataset.create(repo_id, fps=fps, features=dataset_features(action_names, cameras, image_mode),
                                   root=target, use_videos=image_mode == "video" and bool(cameras),
                                   robot_type=robot_type, video_backend="pyav")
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
        write_sidecar(target, sidecar)
        write_provenance(target, provenance)
        if append:
            shutil.rmtree(root / JOURNAL)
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
