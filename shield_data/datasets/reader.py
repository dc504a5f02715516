"""LeRobot dataset episode -> Episode (for viewing and checking), read in bulk from the Arrow table."""

from __future__ import annotations

import math
import pathlib

import numpy as np

from shield_data import geometry, schema
from shield_data.datasets.format import column, load_dataset, read_sidecar, sidecar_by_episode, table_of
from shield_data.episode import Episode
from shield_data.errors import DatasetError


def _reset_pose(reset: object, where: object, index: int) -> list[float] | None:
    if reset is None:
        return None
    if (not isinstance(reset, list | tuple) or len(reset) < 6
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in reset)):
        raise DatasetError(where, f"episode {index}: meta.reset_pose={str(reset)[:80]}: expected 6 finite numbers")
    return [float(v) for v in reset]


def read_episode_rows(root: pathlib.Path) -> dict[int, dict]:
    """The dataset's sidecar rows keyed by episode index."""
    return sidecar_by_episode(read_sidecar(root), pathlib.Path(root) / schema.SHIELD_EPISODES_FILE)


def read_reset_poses(root: pathlib.Path) -> dict[int, np.ndarray]:
    """Each episode's ``meta.reset_pose`` ``(x, y, z, rx, ry, yaw)`` from the dataset's sidecar, by episode
    index (episodes without one are left out); a malformed one is a ``DatasetError`` naming the file."""
    side_path = pathlib.Path(root) / schema.SHIELD_EPISODES_FILE
    out = {}
    for index, row in read_episode_rows(root).items():
        meta = row.get("meta", {})
        reset = _reset_pose(meta.get("reset_pose") if isinstance(meta, dict) else None, side_path, index)
        if reset is not None:
            out[index] = np.asarray(reset[:6])
    return out


def dataset_episode(root: pathlib.Path | None, index: int, repo_id: str | None = None, *, ds=None,
                    sidecar: dict[int, dict] | None = None) -> Episode:
    """Episode ``index`` of a shield-data LeRobot dataset, with its sidecar metadata.

    The absolute TCP path is rebuilt from the relative pose and the logged reset pose (rows whose
    rotation is not finite stay NaN). To read many episodes, pass an already open ``LeRobotDataset`` as
    ``ds`` and the sidecar rows by episode (:func:`read_episode_rows`) as ``sidecar``."""
    if ds is None:
        ds = load_dataset(repo_id or f"local/{pathlib.Path(root).name}", root)
    root = pathlib.Path(ds.root)  # a cached Hub dataset (root=None) lives under HF_LEROBOT_HOME
    n_ep = ds.meta.total_episodes
    if not 0 <= index < n_ep:
        raise DatasetError(root, f"--episode {index} out of range; the dataset has episodes 0..{n_ep - 1}")
    table = table_of(ds)
    ep_idx = column(table, "episode_index", root).reshape(-1)
    rows = np.flatnonzero(ep_idx == index)
    if not len(rows):
        raise DatasetError(root, f"episode {index} has no rows in the data files")
    sub = table.take(rows)
    state = column(sub, schema.OBS_STATE, root).astype(np.float64)
    if state.shape[1] != len(schema.STATE_NAMES):
        raise DatasetError(root, f"{schema.OBS_STATE} has {state.shape[1]} components, expected "
                                 f"{len(schema.STATE_NAMES)}")
    meta: dict = {"task": None}
    side_path = root / schema.SHIELD_EPISODES_FILE
    final = state[-1]
    row = (sidecar if sidecar is not None else read_episode_rows(root)).get(index)
    if row is not None:
        row_meta = row.get("meta", {})
        if not isinstance(row_meta, dict):
            raise DatasetError(side_path, f"episode {index}: meta is {type(row_meta).__name__}, not an object")
        meta = {**row_meta, "success": row.get("success"), "source_log": row.get("source_log")}
        try:
            final = np.asarray(row.get("final_state", final), np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise DatasetError(side_path, f"episode {index}: final_state is not a list of numbers") from None
        if final.shape != (len(schema.STATE_NAMES),):
            raise DatasetError(side_path, f"episode {index}: final_state has {final.size} values, expected "
                                          f"{len(schema.STATE_NAMES)}")
    states = np.concatenate([state, final[None]], axis=0)
    reset = _reset_pose(meta.get("reset_pose"), side_path, index)
    pose_abs = np.full((len(states), 7), np.nan)
    if reset is not None:
        yaw = reset[5]
        pose_abs[:, :3] = np.asarray(reset[:3]) + states[:, :3] @ geometry.rotz(yaw).T
        q_reset = np.array(geometry.yaw_quat(yaw))
        for k, rv in enumerate(states[:, 3:6]):
            if np.isfinite(rv).all():  # a corrupted rotation stays NaN; check reports it from pose_rel
                pose_abs[k, 3:] = geometry.quat_mul1(q_reset, geometry.rotvec_to_quat(rv))  # q_reset * q_rel
    fps = ds.meta.fps
    T = len(rows)
    done = column(sub, schema.DONE, root).reshape(-1).astype(bool)
    trunc = (column(sub, schema.TRUNCATED, root).reshape(-1).astype(bool)
             if schema.TRUNCATED in sub.column_names else np.zeros(T, bool))
    meta.setdefault("action_names", list(ds.meta.features[schema.ACTION].get("names") or []))
    meta["dataset"] = str(root)
    meta["dataset_episode"] = index
    return Episode(
        meta=meta,
        t_ns=(np.arange(T + 1, dtype=np.int64) * int(round(1e9 / fps))),
        pose_rel=states[:, 0:6], pose_abs=pose_abs, velocity=states[:, 6:12], wrench=states[:, 12:18],
        action=column(sub, schema.ACTION, root).astype(np.float32),
        source=column(sub, schema.ACTION_SOURCE, root).reshape(-1).astype(np.int8)
        if schema.ACTION_SOURCE in sub.column_names else np.full(T, schema.ActionSource.DEMO, np.int8),
        reward=column(sub, schema.REWARD, root).reshape(-1).astype(np.float32),
        terminated=done & ~trunc, truncated=trunc,
    )
