"""Load a LeRobot dataset in bulk into (s, a, r, s', terminated, truncated, source) tensors.

The columns are read as whole Arrow columns, never through ``__getitem__``, so loading costs one pass over
contiguous buffers: from the parquet files of a local dataset (opened and checked through LeRobot's
metadata), or from the table of a ``LeRobotDataset`` that is already open.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import torch

from shield_data import schema
from shield_data.datasets.format import (
    column,
    data_columns,
    data_table,
    final_states,
    load_dataset,
    load_metadata,
    table_of,
)
from shield_data.errors import DatasetError

__all__ = ["ReplayTensors", "load_dataset", "load_replay"]

_REQUIRED = (schema.OBS_STATE, schema.ACTION, schema.REWARD, schema.DONE, "episode_index", "frame_index")
_OPTIONAL = (schema.TRUNCATED, schema.ACTION_SOURCE)
_READ = tuple(k for k in _REQUIRED if k != "frame_index") + _OPTIONAL
"""The columns read: ``frame_index`` must be there but is not used."""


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


def load_replay(repo_id: str, root: str | pathlib.Path | None = None, *, dataset=None) -> ReplayTensors:
    """Bulk-load transitions from a dataset written by shield-data's converters.

    A local ``root`` is opened through ``LeRobotDatasetMetadata`` (info, version, episodes) and its columns
    are read from the parquet files the metadata lists (:func:`~shield_data.datasets.format.data_table`),
    which skips the ``datasets`` library's conversion into an Arrow cache. Without ``root`` the dataset is
    opened (and fetched if need be) as a ``LeRobotDataset``. Pass an already open ``LeRobotDataset`` as
    ``dataset`` to read its table instead of opening it again."""
    where = root or repo_id
    if dataset is not None or root is None:
        ds = dataset if dataset is not None else load_dataset(repo_id, root)
        meta, table = ds.meta, table_of(ds)
        have = table.column_names
    else:
        meta, table = load_metadata(repo_id, root), None
        have = data_columns(meta)
    missing = [k for k in _REQUIRED if k not in have]
    if missing:
        raise DatasetError(where, f"missing features {missing}; dataset has {sorted(have)}")
    if table is None:
        table = data_table(meta, [k for k in _READ if k in have])
    obs = column(table, schema.OBS_STATE, where).astype(np.float32)
    action = column(table, schema.ACTION, where).astype(np.float32)
    reward = column(table, schema.REWARD, where).reshape(-1).astype(np.float32)
    done = column(table, schema.DONE, where).reshape(-1).astype(bool)
    trunc = (column(table, schema.TRUNCATED, where).reshape(-1).astype(bool)
             if schema.TRUNCATED in table.column_names else np.zeros_like(done))
    source = (column(table, schema.ACTION_SOURCE, where).reshape(-1).astype(np.int64)
              if schema.ACTION_SOURCE in table.column_names else np.full(len(obs), schema.ActionSource.DEMO))
    ep_idx = column(table, "episode_index", where).reshape(-1).astype(np.int64)
    n = len(obs)
    if not (np.isfinite(obs).all() and np.isfinite(action).all()):
        raise DatasetError(where, "observation.state or action contains NaN/inf")
    last = np.ones(n, bool)
    last[:-1] = ep_idx[1:] != ep_idx[:-1]
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[last] = obs[last]
    valid = np.ones(n, bool)
    final = final_states(meta.root)
    for i in np.flatnonzero(last):
        if int(ep_idx[i]) in final:
            row = final[int(ep_idx[i])]
            if row.shape != obs.shape[1:]:
                raise DatasetError(where, f"episode {int(ep_idx[i])}: final_state of {schema.SHIELD_EPISODES_FILE} "
                                          f"has {row.size} values, observation.state {obs.shape[1]}")
            next_obs[i] = row
        elif trunc[i]:
            valid[i] = False
    terminated = done & ~trunc
    state_names = list(meta.features.get(schema.OBS_STATE, {}).get("names") or [])
    action_names = list(meta.features.get(schema.ACTION, {}).get("names") or [])
    t = torch.from_numpy
    return ReplayTensors(obs=t(obs), action=t(action), reward=t(reward), next_obs=t(next_obs),
                         terminated=t(terminated), truncated=t(trunc), source=t(source), episode_index=t(ep_idx),
                         valid=t(valid), state_names=state_names, action_names=action_names)
