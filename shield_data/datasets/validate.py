"""Validation of a dataset as it is on disk: info.json, data columns, indices, stamps, episodes meta, sidecar, videos.

Reads the files directly (pyarrow, PyAV), never through ``LeRobotDataset``, so a corrupted dataset gives
findings instead of a loader's traceback. ``shield-data check DATASET_DIR`` reports them.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from shield_data import schema
from shield_data.datasets.format import INFO_FILE, column, read_info, read_sidecar
from shield_data.errors import DatasetError, one_line

TIMESTAMP_TOLERANCE_S = 1e-4
"""How far a frame's ``timestamp`` may be from ``frame_index / fps`` (LeRobot's own ``tolerance_s``)."""
INDEX_COLUMNS = ("timestamp", "frame_index", "episode_index", "index")

PARQUET_MAGIC = b"PAR1"
"""The bytes a parquet file starts with (pyarrow checks those it ends with)."""
MAX_FEATURE_DIMS = 5
"""LeRobot stores a feature of shape (1,) as a scalar, of 1 to 5 dimensions as nested lists (Array2D..5D)."""


@dataclasses.dataclass(frozen=True)
class Problem:
    """One finding of the validation.

    Attributes:
        level: "error" or "warning".
        where: the file (or dataset) it is about.
        check: short name of the check.
        message: what is wrong, with the offending value.
        blocking: the data cannot be read episode by episode (per-episode checks are skipped).
    """

    level: str
    where: str
    check: str
    message: str
    blocking: bool = False


class _Found(Exception):
    """Stops the validation at a blocking problem (already recorded)."""


class _Problems(list):
    def error(self, where: object, check: str, message: str, *, blocking: bool = False) -> None:
        self.append(Problem("error", str(where), check, message, blocking))

    def warning(self, where: object, check: str, message: str) -> None:
        self.append(Problem("warning", str(where), check, message))

    def stop(self, where: object, check: str, message: str) -> None:
        self.error(where, check, message, blocking=True)
        raise _Found


def validate_dataset(root: pathlib.Path, *, decode_videos: bool = True) -> list[Problem]:
    """Every problem found in the dataset at ``root`` (empty: the files agree with each other)."""
    root = pathlib.Path(root)
    out = _Problems()
    try:
        _validate(root, out, decode_videos)
    except _Found:
        pass
    return list(out)


def _read_parquet_dir(directory: pathlib.Path, out: _Problems, what: str, *, root: pathlib.Path | None = None,
                      files_rows: dict[str, tuple[int, int]] | None = None) -> pa.Table:
    """All parquet files under ``directory`` as one table (in path order); ``files_rows`` gets each file's
    path relative to ``root`` (the dataset) -> (first row, rows)."""
    import pyarrow.parquet as pq

    files = sorted(directory.rglob("*.parquet"))
    if not files:
        out.stop(directory, what, f"no parquet files under {directory.name}/")
    tables = []
    bad = 0
    for f in files:
        why = _parquet_head(f)
        if why is None:
            try:
                tables.append(pq.read_table(f))
            except (pa.ArrowException, OSError) as exc:
                why = one_line(exc, 200)
        if why is not None:
            out.error(f, what, f"unreadable parquet file: {why}", blocking=True)
            bad += 1
        elif files_rows is not None and root is not None:
            first = sum(t.num_rows for t in tables[:-1])
            files_rows[f.relative_to(root).as_posix()] = (first, tables[-1].num_rows)
    if bad:
        raise _Found
    try:
        return pa.concat_tables(tables) if len(tables) > 1 else tables[0]
    except pa.ArrowException as exc:
        out.stop(directory, what, f"parquet files disagree in schema: {one_line(exc, 200)}")
        raise  # unreachable


def _parquet_head(path: pathlib.Path) -> str | None:
    """Why ``path`` does not start like a parquet file (pyarrow reads only the footer, so a file with a
    broken head passes it, and stricter readers refuse it), or None."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(PARQUET_MAGIC))
    except OSError as exc:
        return f"cannot open: {one_line(exc, 200)}"
    if head != PARQUET_MAGIC:
        return f"starts with {head!r}, not the parquet magic bytes {PARQUET_MAGIC!r}"
    return None


def _list_levels(t: pa.DataType) -> tuple[pa.DataType, list[int | None]]:
    """(element type, the size of each list level: None where it is variable; [] for a scalar column)."""
    sizes: list[int | None] = []
    while pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t):
        sizes.append(t.list_size if pa.types.is_fixed_size_list(t) else None)
        t = t.value_type
    return t, sizes


def _check_stored(key: str, ft: dict, col: pa.ChunkedArray, where: pathlib.Path, out: _Problems) -> None:
    """One feature's declared ``dtype`` and ``shape`` held against its stored column, the way LeRobot's
    ``get_hf_features_from_features`` maps them: shape (1,) a scalar, (n, ...) nested lists of those sizes."""
    import datasets

    dtype, shape = ft["dtype"], tuple(ft["shape"])
    try:
        want = datasets.Value(dtype).pa_type  # what LeRobot builds the feature from
    except (ValueError, KeyError, TypeError):
        out.error(where, "features", f"{key!r} has dtype {dtype!r} in info.json, not a dtype LeRobot can "
                                     f"store (the column is {col.type})", blocking=True)
        return
    if len(shape) > MAX_FEATURE_DIMS:
        out.error(where, "features", f"{key!r} has shape {shape} in info.json: LeRobot stores at most "
                                     f"{MAX_FEATURE_DIMS} dimensions", blocking=True)
        return
    elem, sizes = _list_levels(col.type)
    if elem != want:
        out.error(where, "features", f"{key!r} is {elem} in the data, {dtype} in info.json", blocking=True)
    dims = [] if shape == (1,) else list(shape)
    if len(sizes) != len(dims):
        stored = "scalars" if not sizes else f"{len(sizes)}-level lists ({col.type})"
        out.error(where, "features", f"{key!r} has shape {shape} in info.json "
                                     f"({'a scalar' if not dims else f'{len(dims)}-level lists'} per row), "
                                     f"the data stores {stored}", blocking=True)
        return
    arr = col.combine_chunks()
    if arr.null_count:
        rows = np.flatnonzero(pc.is_null(arr).to_numpy(zero_copy_only=False))
        out.error(where, "features", f"{key!r} is null in {arr.null_count} rows (first row {int(rows[0])})",
                  blocking=True)
        return
    for level, (size, n) in enumerate(zip(sizes, dims)):
        if size is not None and size != n:
            what = "values per row" if len(dims) == 1 else f"values in dimension {level} of each row"
            out.error(where, "features", f"{key!r} has {size} {what} in the data, info.json shape {shape}",
                      blocking=True)
            return
        if size is None:
            lengths = pc.list_value_length(arr).to_numpy(zero_copy_only=False)
            wrong = np.flatnonzero(lengths != n)
            if len(wrong):
                k = int(wrong[0])
                row = k // math.prod(dims[:level])
                out.error(where, "features", f"{key!r} row {row} has {int(lengths[k])} values"
                                             f"{f' in dimension {level}' if len(dims) > 1 else ''}, "
                                             f"info.json shape {shape}", blocking=True)
                return
        arr = arr.flatten()


def _check_features(info: dict, table: pa.Table, data_dir: pathlib.Path, where: pathlib.Path,
                    out: _Problems) -> None:
    """Each declared feature's column in the data (``where``: the data file, or ``data_dir`` for several)."""
    info_path = data_dir.parent / INFO_FILE
    feats = info["features"]
    for key, ft in feats.items():
        dtype = ft["dtype"]
        if dtype == "video":
            continue
        if key not in table.column_names:
            out.error(where, "features", f"{key!r} is in info.json but not in the data", blocking=True)
            continue
        col_type = table.schema.field(key).type
        if dtype == "image":
            if not pa.types.is_struct(col_type):
                out.error(where, "features", f"{key!r} is an image feature but the column is {col_type}",
                          blocking=True)
            continue
        _check_stored(key, ft, table.column(key), where, out)
    extra = sorted(set(table.column_names) - set(feats))
    if extra:
        out.warning(info_path, "features", f"data columns {extra} are not in info.json")
    for key in INDEX_COLUMNS:
        if key not in table.column_names and key not in feats:
            out.error(where, "features", f"missing column {key!r}", blocking=True)
    if any(p.blocking for p in out):
        raise _Found


def _check_version(info: dict, info_path: pathlib.Path, out: _Problems) -> None:
    """``codebase_version`` against the format the installed lerobot reads. Its own check
    (``check_version_compatibility``) refuses older majors only: a newer major or minor loads as if it were
    its own format, so here a different major is an error and a newer minor a warning."""
    from importlib.metadata import version

    import packaging.version
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION

    v = info.get("codebase_version")
    reads = f"lerobot {version('lerobot')} reads {CODEBASE_VERSION} datasets"
    try:
        got = packaging.version.Version(v) if isinstance(v, str) else None
    except packaging.version.InvalidVersion:
        got = None
    if got is None:
        out.error(info_path, "version", f"codebase_version={v!r}: not a version; {reads}", blocking=True)
        return
    ours = packaging.version.Version(CODEBASE_VERSION)
    if got.major < ours.major:
        out.error(info_path, "version", f"codebase_version={v!r}: an older format; {reads} and refuses this "
                                        f"one (convert it with lerobot's convert_dataset scripts)")
    elif got.major > ours.major:
        out.error(info_path, "version", f"codebase_version={v!r}: a newer format; {reads} and would read "
                                        f"this one as {CODEBASE_VERSION} without knowing its layout")
    elif got > ours:
        out.warning(info_path, "version", f"codebase_version={v!r} is newer than {CODEBASE_VERSION}: {reads} "
                                          f"and cannot ensure it reads this one")


def _flat(table: pa.Table, key: str) -> np.ndarray:
    return column(table, key, key).reshape(-1)


def _episode_blocks(ep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(episode value, first row, row count) of each run of equal ``episode_index`` values."""
    if not len(ep):
        return ep, ep, ep
    starts = np.flatnonzero(np.concatenate([[True], ep[1:] != ep[:-1]]))
    counts = np.diff(np.concatenate([starts, [len(ep)]]))
    return ep[starts], starts, counts


def _check_indices(info: dict, table: pa.Table, data_dir: pathlib.Path, out: _Problems) -> dict[int, tuple[int, int]]:
    """Index and stamp columns; returns episode -> (first row, rows) of the data."""
    n = table.num_rows
    n_ep = int(info.get("total_episodes") or 0)
    total = info.get("total_frames")
    info_path = data_dir.parent / INFO_FILE
    if n_ep == 0 or n == 0:
        out.stop(info_path, "empty", f"the dataset has no episodes ({n_ep} in info.json, {n} data rows)")
    if total is not None and total != n:
        out.error(info_path, "rows", f"total_frames={total} but the data has {n} rows (rows deleted or added)")
    ep = _flat(table, "episode_index").astype(np.int64)
    values, starts, counts = _episode_blocks(ep)
    blocking = False
    uniq, seen = np.unique(values, return_counts=True)
    if len(uniq) != len(values):
        v = int(uniq[np.flatnonzero(seen > 1)[0]])
        out.error(data_dir, "episode_index", f"episode {v}'s rows are not contiguous (episode_index corrupted)")
        blocking = True
    elif not np.array_equal(values, np.arange(len(values))):
        out.error(data_dir, "episode_index", f"episodes in the data are {values[:8].tolist()}"
                                             f"{'…' if len(values) > 8 else ''}, expected 0..{len(values) - 1} "
                                             f"in order")
        blocking = True
    if len(values) != n_ep:
        out.error(info_path, "episodes", f"total_episodes={n_ep} but the data holds {len(values)} episodes")
    index = _flat(table, "index").astype(np.int64)
    if not np.array_equal(index, np.arange(n)):
        k = int(np.flatnonzero(index != np.arange(n))[0])
        out.error(data_dir, "index", f"index is {int(index[k])} at row {k}, expected {k} (rows dropped, "
                                     f"reordered or the column corrupted)")
    frame = _flat(table, "frame_index").astype(np.int64)
    expect = np.arange(n) - np.repeat(starts, counts)
    if not np.array_equal(frame, expect):
        k = int(np.flatnonzero(frame != expect)[0])
        out.error(data_dir, "frame_index", f"frame_index is {int(frame[k])} at row {k} (episode {int(ep[k])}), "
                                           f"expected {int(expect[k])} (rows dropped or the column corrupted)")
    fps = float(info["fps"])
    ts = _flat(table, "timestamp").astype(np.float64)
    bad = ~np.isfinite(ts)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        out.error(data_dir, "timestamp", f"{int(bad.sum())} non-finite timestamps (first at row {k}: {ts[k]})")
    else:
        same_ep = ep[1:] == ep[:-1]
        dt = np.diff(ts)
        back = np.flatnonzero(same_ep & (dt < 0))
        flat = np.flatnonzero(same_ep & (dt == 0))
        if len(back):
            k = int(back[0])
            out.error(data_dir, "timestamp", f"timestamps go backwards at row {k + 1} (episode {int(ep[k])}: "
                                             f"{ts[k]:.6f} s -> {ts[k + 1]:.6f} s)")
        elif len(flat):
            k = int(flat[0])
            out.error(data_dir, "timestamp", f"timestamps stand still at row {k + 1} (episode {int(ep[k])}: "
                                             f"{ts[k]:.6f} s twice)")
        else:
            off = np.abs(ts - expect / fps)
            k = int(np.argmax(off))
            if off[k] > TIMESTAMP_TOLERANCE_S:
                out.error(data_dir, "timestamp", f"timestamp {ts[k]:.6f} s at row {k} (frame {int(expect[k])} of "
                                                 f"episode {int(ep[k])}) disagrees with fps={info['fps']}: "
                                                 f"expected {expect[k] / fps:.6f} s")
    if blocking:
        raise _Found
    return {int(v): (int(s), int(c)) for v, s, c in zip(values, starts, counts)}


def _check_episodes_meta(root: pathlib.Path, info: dict, blocks: dict[int, tuple[int, int]],
                         data: pa.Table, data_files: dict[str, tuple[int, int]],
                         out: _Problems) -> pa.Table | None:
    meta_dir = root / "meta" / "episodes"
    meta_files: dict[str, tuple[int, int]] = {}
    try:
        table = _read_parquet_dir(meta_dir, out, "episodes meta", root=root, files_rows=meta_files)
    except _Found:
        return None
    need = ("episode_index", "length", "dataset_from_index", "dataset_to_index")
    missing = [k for k in need if k not in table.column_names]
    if missing:
        out.error(meta_dir, "episodes meta", f"missing columns {missing}")
        return None
    idx = _flat(table, "episode_index").astype(np.int64)
    if not np.array_equal(idx, np.arange(len(idx))):
        out.error(meta_dir, "episodes meta", f"episode_index is {idx[:8].tolist()}{'…' if len(idx) > 8 else ''}, "
                                             f"expected 0..{len(idx) - 1}")
        return None
    if len(idx) != len(blocks):
        out.error(meta_dir, "episodes meta", f"{len(idx)} episodes listed, the data holds {len(blocks)}")
    length = _flat(table, "length").astype(np.int64)
    lo = _flat(table, "dataset_from_index").astype(np.int64)
    hi = _flat(table, "dataset_to_index").astype(np.int64)
    for i in range(min(len(idx), len(blocks))):
        start, count = blocks.get(i, (-1, 0))
        if length[i] != count:
            out.error(meta_dir, "episodes meta", f"episode {i}: length {int(length[i])}, the data has {count} rows")
        elif (lo[i], hi[i]) != (start, start + count):
            out.error(meta_dir, "episodes meta", f"episode {i}: rows {int(lo[i])}..{int(hi[i])}, the data has "
                                                 f"{start}..{start + count}")
    _check_pointers(info, table, blocks, data_files, meta_files, meta_dir, out)
    _check_stats(info, table, blocks, data, meta_dir, out)
    return table


def _check_pointers(info: dict, table: pa.Table, blocks: dict[int, tuple[int, int]],
                    data_files: dict[str, tuple[int, int]], meta_files: dict[str, tuple[int, int]],
                    meta_dir: pathlib.Path, out: _Problems) -> None:
    """Each episode's ``data/*`` and ``meta/episodes/*`` chunk and file indices name the file that holds it."""
    for prefix, template_key, files, rows_of in (
            ("data", "data_path", data_files, lambda i: blocks.get(i, (-1, 0))),
            ("meta/episodes", None, meta_files, lambda i: (i, 1))):
        cols = (f"{prefix}/chunk_index", f"{prefix}/file_index")
        if not all(c in table.column_names for c in cols):
            if prefix == "data":
                out.error(meta_dir, "episodes meta", f"missing columns {list(cols)}")
            continue
        template = (info.get(template_key) if template_key else
                    "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet")
        if not isinstance(template, str):
            out.error(meta_dir.parent / INFO_FILE, "info", f"{template_key}={template!r}, not a path template")
            continue
        chunk, file = (_flat(table, c).astype(np.int64) for c in cols)
        for i in range(len(chunk)):
            try:
                rel = template.format(chunk_index=int(chunk[i]), file_index=int(file[i]))
            except (KeyError, IndexError, ValueError) as exc:
                out.error(meta_dir.parent / INFO_FILE, "info", f"{template_key}={template!r} cannot be filled: {exc}")
                break
            start, count = rows_of(i)
            span = files.get(rel)
            if span is None:
                out.error(meta_dir, "episodes meta", f"episode {i}: {prefix} chunk {int(chunk[i])} file "
                                                     f"{int(file[i])} names {rel}, which does not exist")
            elif not (span[0] <= start and start + count <= span[0] + span[1]):
                out.error(meta_dir, "episodes meta", f"episode {i}: {prefix} chunk {int(chunk[i])} file "
                                                     f"{int(file[i])} names {rel}, which does not hold it")


_STATS_RTOL = 1e-4


def _check_stats(info: dict, table: pa.Table, blocks: dict[int, tuple[int, int]], data: pa.Table,
                 meta_dir: pathlib.Path, out: _Problems) -> None:
    """Each episode's ``stats/<feature>/min`` and ``max`` agree with its rows (the numeric features)."""
    for key, ft in info["features"].items():
        if ft["dtype"] in ("video", "image", "string") or key not in data.column_names:
            continue
        cols = [f"stats/{key}/{s}" for s in ("min", "max")]
        if not all(c in table.column_names for c in cols):
            continue
        values = column(data, key, key).reshape(data.num_rows, -1).astype(np.float64)
        width = values.shape[1]
        lo, hi = (column(table, c, c).reshape(table.num_rows, -1) for c in cols)
        if lo.shape[1] != width or hi.shape[1] != width:
            out.error(meta_dir, "episodes meta", f"stats of {key!r} have {lo.shape[1]} values, the feature {width}")
            continue
        for i in range(min(table.num_rows, len(blocks))):
            start, count = blocks.get(i, (0, 0))
            if not count:
                continue
            rows = values[start:start + count]
            for name, want, got in (("min", rows.min(axis=0), lo[i]), ("max", rows.max(axis=0), hi[i])):
                got = got.astype(np.float64)
                bad = ~np.isclose(got, want, rtol=_STATS_RTOL, atol=1e-6, equal_nan=True)
                if bad.any():
                    j = int(np.flatnonzero(bad)[0])
                    out.error(meta_dir, "episodes meta", f"episode {i}: stats/{key}/{name}[{j}] = {got[j]:.6g}, "
                                                         f"its rows give {want[j]:.6g}")
                    break


def _check_sidecar(root: pathlib.Path, blocks: dict[int, tuple[int, int]], out: _Problems) -> None:
    path = root / schema.SHIELD_EPISODES_FILE
    if not path.is_file():
        out.error(path, "sidecar", "missing: a shield-data dataset records each episode's provenance here")
        return
    try:
        rows = read_sidecar(root)
    except DatasetError as exc:
        out.error(path, "sidecar", str(exc).removeprefix(f"{path}: "), blocking=True)
        return
    seen: dict[int, int] = {}
    for line, row in enumerate(rows, 1):
        k = row.get("episode_index")
        if isinstance(k, bool) or not isinstance(k, int):
            out.error(path, "sidecar", f"row {line}: episode_index={k!r}, not an integer", blocking=True)
            return
        if k in seen:
            out.error(path, "sidecar", f"episode {k} appears twice (rows {seen[k]} and {line})", blocking=True)
            return
        seen[k] = line
        if k not in blocks:
            out.error(path, "sidecar", f"row {line}: episode {k} is not in the data (episodes 0..{len(blocks) - 1})")
            continue
        steps = row.get("steps")
        if steps is not None and steps != blocks[k][1]:
            out.error(path, "sidecar", f"episode {k}: steps={steps!r}, the data has {blocks[k][1]} rows")
        success = row.get("success")
        if success is not None and not isinstance(success, bool):
            out.error(path, "sidecar", f"episode {k}: success={success!r}, not a boolean")
        final = row.get("final_state")
        if final is not None and (not isinstance(final, list) or len(final) != len(schema.STATE_NAMES)
                                  or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in final)):
            out.error(path, "sidecar", f"episode {k}: final_state is not {len(schema.STATE_NAMES)} numbers",
                      blocking=True)
        meta = row.get("meta")
        if meta is not None and not isinstance(meta, dict):
            out.error(path, "sidecar", f"episode {k}: meta is {type(meta).__name__}, not an object", blocking=True)
    absent = sorted(set(blocks) - set(seen))
    if absent:
        out.error(path, "sidecar", f"no row for episodes {absent[:8]}{'…' if len(absent) > 8 else ''}")


def _decoded_times(path: pathlib.Path, shape: tuple[int, ...]) -> list[float]:
    """Presentation times (s) of every frame of a video file that decodes; raises DatasetError."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise DatasetError(path, "has no video stream")
            stream = container.streams.video[0]
            times = []
            for frame in container.decode(stream):
                if (frame.height, frame.width) != tuple(shape[:2]):
                    raise DatasetError(path, f"frames are {frame.height}x{frame.width}, info.json says "
                                             f"{shape[0]}x{shape[1]}")
                times.append(float(frame.time) if frame.time is not None else math.nan)
            return times
    except av.FFmpegError as exc:
        raise DatasetError(path, f"cannot decode: {one_line(exc, 200)}") from None
    except OSError as exc:
        raise DatasetError(path, f"cannot open: {one_line(exc, 200)}") from None


def _video_head(path: pathlib.Path) -> str | None:
    """Why an ``.mp4`` file does not start like one (an ISO BMFF file opens with its ``ftyp`` box), or None."""
    if path.suffix.lower() != ".mp4":
        return None
    try:
        with open(path, "rb") as fh:
            head = fh.read(8)
    except OSError as exc:
        return f"cannot open: {one_line(exc, 200)}"
    if len(head) < 8 or head[4:8] != b"ftyp":
        return f"starts with {head!r}, not an MP4 'ftyp' box"
    return None


def _check_videos(root: pathlib.Path, info: dict, episodes: pa.Table, out: _Problems, decode: bool) -> None:
    """Every video file the episodes meta lists is there and opens as one; with ``decode`` each is decoded and
    must hold every frame of its episodes."""
    videos = {k: ft for k, ft in info["features"].items() if ft["dtype"] == "video"}
    if not videos:
        return
    template = info.get("video_path")
    if not isinstance(template, str):
        out.error(root / INFO_FILE, "video", f"video features {sorted(videos)} but video_path={template!r}")
        return
    fps = float(info["fps"])
    length = _flat(episodes, "length").astype(np.int64)
    for key, ft in videos.items():
        cols = [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        missing = [c for c in cols if c not in episodes.column_names]
        if missing:
            out.error(root / "meta" / "episodes", "video", f"{key}: missing columns {missing}")
            continue
        chunk, file, t0, t1 = (_flat(episodes, c) for c in cols)
        by_file: dict[pathlib.Path, list[int]] = {}
        for i in range(len(length)):
            try:
                rel = template.format(video_key=key, chunk_index=int(chunk[i]), file_index=int(file[i]))
            except (KeyError, IndexError, ValueError) as exc:
                out.error(root / INFO_FILE, "video", f"video_path={template!r} cannot be filled: {exc}")
                return
            by_file.setdefault(root / rel, []).append(i)
        for path, eps in by_file.items():
            if not path.is_file():
                out.error(path, "video", f"{key}: missing video file of episodes {eps[:8]}")
                continue
            why = _video_head(path)
            if why is not None:
                out.error(path, "video", f"{key}: unreadable video file of episodes {eps[:8]}: {why}")
                continue
            if not decode:
                continue
            try:
                times = np.asarray(_decoded_times(path, tuple(ft["shape"])))
            except DatasetError as exc:
                out.error(path, "video", f"{key}: {str(exc).removeprefix(f'{path}: ')}")
                continue
            half = 0.5 / fps
            for i in eps:
                have = int(np.sum((times >= float(t0[i]) - half) & (times < float(t1[i]) - half)))
                if have < length[i]:
                    out.error(path, "video", f"{key}: episode {i} has {have} of its {int(length[i])} frames "
                                             f"({float(t0[i]):.3f}..{float(t1[i]):.3f} s; file truncated?)")


def _validate(root: pathlib.Path, out: _Problems, decode_videos: bool) -> None:
    try:
        info = read_info(root)
    except DatasetError as exc:
        out.stop(root / INFO_FILE, "info", str(exc).removeprefix(f"{root / INFO_FILE}: "))
    _check_version(info, root / INFO_FILE, out)
    data_dir = root / "data"
    data_files: dict[str, tuple[int, int]] = {}
    table = _read_parquet_dir(data_dir, out, "data", root=root, files_rows=data_files)
    where = root / next(iter(data_files)) if len(data_files) == 1 else data_dir
    _check_features(info, table, data_dir, where, out)
    blocks = _check_indices(info, table, data_dir, out)
    episodes = _check_episodes_meta(root, info, blocks, table, data_files, out)
    _check_sidecar(root, blocks, out)
    if episodes is not None:
        _check_videos(root, info, episodes, out, decode_videos)
