"""Load a LeRobot dataset in bulk into (s, a, r, s', terminated, truncated, source) tensors.

The columns are read straight from the dataset's Arrow table (``LeRobotDataset.hf_dataset``), never through
``__getitem__``, so loading costs one pass over contiguous buffers.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import numpy as np
import pyarrow as pa
import torch

from shield_data import schema
from shield_data.errors import DatasetError

_REQUIRED = (schema.OBS_STATE, schema.ACTION, schema.REWARD, schema.DONE, "episode_index", "frame_index")


@dataclasses.dataclass
class ReplayTensors:
    """Transitions of a dataset, one row per control step.

    ``next_obs`` of an episode's last step is the logged final state when the dataset has it, else the
    step's own state; ``valid`` is False only where a truncated step has no next state to bootstrap from.
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor
    truncated: torch.Tensor
    source: torch.Tensor
    episode_index: torch.Tensor
    valid: torch.Tensor
    state_names: list[str]
    action_names: list[str]

    def __len__(self) -> int:
        return int(self.obs.shape[0])


def _column(table: pa.Table, key: str, where: object) -> np.ndarray:
    if key not in table.column_names:
        raise DatasetError(where, f"missing feature {key!r}; dataset has {sorted(table.column_names)}")
    col = table.column(key).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


def load_dataset(repo_id: str, root: str | pathlib.Path | None = None):
    """Open a LeRobot dataset (local ``root``, or ``repo_id`` in the Hugging Face cache) with clear errors."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if root is not None:
        root = pathlib.Path(root)
        if not root.is_dir():
            raise DatasetError(root, "no such dataset directory")
        if not (root / "meta" / "info.json").is_file():
            raise DatasetError(root, "not a LeRobot dataset (no meta/info.json)")
    try:
        return LeRobotDataset(repo_id, root=root, video_backend="pyav")
    except DatasetError:
        raise
    except Exception as exc:  # lerobot raises many kinds; name the dataset and keep its message
        raise DatasetError(root or repo_id, f"cannot load with LeRobotDataset: {type(exc).__name__}: {exc}") from exc


def load_replay(repo_id: str, root: str | pathlib.Path | None = None, *, dataset=None) -> ReplayTensors:
    """Bulk-load transitions from a dataset written by shield-data's converters.

    Pass an already open ``LeRobotDataset`` as ``dataset`` to skip opening it again."""
    ds = dataset if dataset is not None else load_dataset(repo_id, root)
    where = root or repo_id
    table = ds.hf_dataset.data.table if hasattr(ds.hf_dataset.data, "table") else ds.hf_dataset.data
    missing = [k for k in _REQUIRED if k not in table.column_names]
    if missing:
        raise DatasetError(where, f"missing features {missing}; dataset has {sorted(table.column_names)}")
    obs = _column(table, schema.OBS_STATE, where).astype(np.float32)
    action = _column(table, schema.ACTION, where).astype(np.float32)
    reward = _column(table, schema.REWARD, where).reshape(-1).astype(np.float32)
    done = _column(table, schema.DONE, where).reshape(-1).astype(bool)
    trunc = (_column(table, schema.TRUNCATED, where).reshape(-1).astype(bool)
             if schema.TRUNCATED in table.column_names else np.zeros_like(done))
    source = (_column(table, schema.ACTION_SOURCE, where).reshape(-1).astype(np.int64)
              if schema.ACTION_SOURCE in table.column_names else np.full(len(obs), schema.ActionSource.DEMO))
    ep_idx = _column(table, "episode_index", where).reshape(-1).astype(np.int64)
    n = len(obs)
    if not (np.isfinite(obs).all() and np.isfinite(action).all()):
        raise DatasetError(where, "observation.state or action contains NaN/inf")
    last = np.ones(n, bool)
    last[:-1] = ep_idx[1:] != ep_idx[:-1]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = obs[last]
    valid = np.ones(n, bool)
    final = _final_states(ds.root)
    for i in np.flatnonzero(last):
        if int(ep_idx[i]) in final:
            next_obs[i] = final[int(ep_idx[i])]
        elif trunc[i]:
            valid[i] = False
    terminated = done & ~trunc
    state_names = list(ds.meta.features[schema.OBS_STATE].get("names") or [])
    action_names = list(ds.meta.features[schema.ACTION].get("names") or [])
    t = torch.from_numpy
    return ReplayTensors(obs=t(obs), action=t(action), reward=t(reward), next_obs=t(next_obs),
                         terminated=t(terminated), truncated=t(trunc), source=t(source), episode_index=t(ep_idx),
                         valid=t(valid), state_names=state_names, action_names=action_names)


def _final_states(root: pathlib.Path) -> dict[int, np.ndarray]:
    path = pathlib.Path(root) / schema.SHIELD_EPISODES_FILE
    if not path.is_file():
        return {}
    out = {}
    for line in path.read_text().splitlines():
        if line.strip():
            row = json.loads(line)
            if "final_state" in row:
                out[int(row["episode_index"])] = np.asarray(row["final_state"], np.float32)
    return out
