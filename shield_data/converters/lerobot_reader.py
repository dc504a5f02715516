"""LeRobot dataset episode -> Episode (for viewing and checking), read in bulk from the Arrow table."""

from __future__ import annotations

import json
import pathlib

import numpy as np

from shield_data import schema
from shield_data.episode import Episode
from shield_data.errors import DatasetError


def _rotz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def dataset_episode(root: pathlib.Path | None, index: int, repo_id: str | None = None, *, ds=None) -> Episode:
    """Episode ``index`` of a shield-data LeRobot dataset, with its sidecar metadata.

    The absolute TCP path is rebuilt from the relative pose and the logged reset pose. Pass an already
    open ``LeRobotDataset`` as ``ds`` to read many episodes with one load."""
    from shield_data.datasets.replay import _column, load_dataset

    if ds is None:
        ds = load_dataset(repo_id or f"local/{pathlib.Path(root).name}", root)
    root = pathlib.Path(ds.root)  # a cached Hub dataset (root=None) lives under HF_LEROBOT_HOME
    n_ep = ds.meta.total_episodes
    if not 0 <= index < n_ep:
        raise DatasetError(root, f"--episode {index} out of range; the dataset has episodes 0..{n_ep - 1}")
    table = ds.hf_dataset.data.table if hasattr(ds.hf_dataset.data, "table") else ds.hf_dataset.data
    ep_idx = _column(table, "episode_index", root).reshape(-1)
    rows = np.flatnonzero(ep_idx == index)
    sub = table.take(rows)
    state = _column(sub, schema.OBS_STATE, root).astype(np.float64)
    meta: dict = {"task": None}
    side = root / schema.SHIELD_EPISODES_FILE
    final = state[-1]
    if side.is_file():
        for line in side.read_text().splitlines():
            row = json.loads(line) if line.strip() else {}
            if row.get("episode_index") == index:
                meta = {**row.get("meta", {}), "success": row.get("success"), "source_log": row.get("source_log")}
                final = np.asarray(row.get("final_state", final), np.float64)
    states = np.concatenate([state, final[None]], axis=0)
    reset = meta.get("reset_pose")
    pose_abs = np.full((len(states), 7), np.nan)
    if reset is not None:
        r0 = _rotz(float(reset[5]))
        pose_abs[:, :3] = np.asarray(reset[:3]) + states[:, :3] @ r0.T
        import mujoco

        from shield_data.logs.mcap_log import rotvec_to_quat

        yaw = float(reset[5])
        q_reset = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        for k, rv in enumerate(states[:, 3:6]):
            mujoco.mju_mulQuat(pose_abs[k, 3:], q_reset, np.asarray(rotvec_to_quat(rv)))  # q_abs = q_reset * q_rel
    fps = ds.meta.fps
    T = len(rows)
    done = _column(sub, schema.DONE, root).reshape(-1).astype(bool)
    trunc = (_column(sub, schema.TRUNCATED, root).reshape(-1).astype(bool)
             if schema.TRUNCATED in sub.column_names else np.zeros(T, bool))
    meta.setdefault("action_names", list(ds.meta.features[schema.ACTION].get("names") or []))
    meta["dataset"] = str(root)
    meta["dataset_episode"] = index
    return Episode(
        meta=meta,
        t_ns=(np.arange(T + 1, dtype=np.int64) * int(round(1e9 / fps))),
        pose_rel=states[:, 0:6], pose_abs=pose_abs, velocity=states[:, 6:12], wrench=states[:, 12:18],
        action=_column(sub, schema.ACTION, root).astype(np.float32),
        source=_column(sub, schema.ACTION_SOURCE, root).reshape(-1).astype(np.int8)
        if schema.ACTION_SOURCE in sub.column_names else np.full(T, schema.ActionSource.DEMO, np.int8),
        reward=_column(sub, schema.REWARD, root).reshape(-1).astype(np.float32),
        terminated=done & ~trunc, truncated=trunc,
    )
