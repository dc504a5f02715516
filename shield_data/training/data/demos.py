"""The demonstration source part: a LeRobot dataset, from a directory or a Hub repo id in the local cache,
as replay episodes (``training.episodes.EpisodeData``).

Demonstrations, corrections and earlier online episodes in the dataset all keep their ``action.source``
labels; the replay treats them as the agent's own data (the SHIELD variant of DDPGfD). A feature map
(``datasets.feature_map``) lets other tools' datasets in. Usage::

    demos = DemoSource.open(dataset=pathlib.Path("ds"), repo_id=None)
    add_episodes(replay, featurizer, demos.episodes())
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from shield_data import schema
from shield_data.datasets import ReplayTensors, load_dataset, load_replay
from shield_data.errors import DatasetError
from shield_data.training.data.episodes import EpisodeData, check_replay_tensors, dataset_episodes
from shield_data.training.data.features import goal_in_reset_frame


@dataclasses.dataclass
class DemoSource:
    """An opened dataset's transitions (and camera frames for image modalities)."""

    where: str
    repo_id: str
    root: pathlib.Path | None
    tensors: ReplayTensors
    frames: np.ndarray | None = None
    task: str | None = None
    """the sim task a feature map names for the online phase (None: the caller's)."""
    offline_only: bool = False
    """a feature map said the dataset has no sim task: offline training only."""

    @classmethod
    def open(cls, *, dataset: pathlib.Path | None, repo_id: str | None, feature_map: pathlib.Path | None = None,
             camera: str | None = None, modality: str | None = None) -> DemoSource:
        """A dataset directory, or with ``dataset=None`` the repo id in the Hugging Face / LeRobot cache.

        ``camera``: load that camera's frames too (image modalities). ``modality``: with a feature map, the
        observation spec whose state components the map must provide (checked before the data is read)."""
        if dataset is None and not repo_id:
            raise DatasetError("--dataset", "give a dataset directory or a --repo-id in the local cache")
        repo_id = repo_id or f"local/{pathlib.Path(dataset).name}"
        where = str(dataset or repo_id)
        fmap = None
        if feature_map is not None:  # the map is checked before the dataset is opened
            from shield_data.datasets.feature_map import FeatureMap, check_modality, load_mapped_replay

            fmap = FeatureMap.load(feature_map)
            if modality is not None:
                check_modality(fmap, modality)
        # A local dataset of ours whose frames are not needed is read from its parquet files (load_replay's
        # fast path, no Arrow-cache conversion); otherwise it is opened once as a LeRobotDataset for the
        # replay columns and the frames.
        fast = dataset is not None and fmap is None and camera is None
        ds = None if fast else load_dataset(repo_id, dataset)
        task, offline_only = None, False
        if fmap is not None:
            rt = load_mapped_replay(dataset, fmap, repo_id=repo_id, dataset=ds)
            task = fmap.task
            offline_only = task is None
        else:
            rt = load_replay(repo_id, dataset, dataset=ds)
            if rt.state_names and rt.state_names != schema.STATE_NAMES:
                raise DatasetError(where, f"observation.state names {rt.state_names} differ from "
                                          f"{schema.STATE_NAMES}; map them with --feature-map MAP.toml")
        check_replay_tensors(rt, where)
        frames = None
        if camera is not None:
            from shield_data.training.data.vae import dataset_frames

            frames = dataset_frames(dataset, camera, repo_id=repo_id, dataset=ds)
            if len(frames) != len(rt):
                raise DatasetError(where, f"camera {camera!r} has {len(frames)} frames for {len(rt)} steps")
        root = pathlib.Path(dataset) if ds is None else pathlib.Path(ds.root)
        return cls(where, repo_id, root, rt, frames, task, offline_only)

    @classmethod
    def empty(cls) -> DemoSource:
        """No demonstrations (``train --no-demos``): zero transitions in the observation and action spaces the
        sim's episodes log (``schema.STATE_NAMES``, ``schema.ACTION_NAMES_XYZRZ``)."""
        def rows(*shape: int, dtype: Any = torch.float32) -> torch.Tensor:
            return torch.zeros((0, *shape), dtype=dtype)

        s, a = len(schema.STATE_NAMES), len(schema.ACTION_NAMES_XYZRZ)
        rt = ReplayTensors(obs=rows(s), action=rows(a), reward=rows(), next_obs=rows(s),
                           terminated=rows(dtype=torch.bool), truncated=rows(dtype=torch.bool),
                           source=rows(dtype=torch.int64), episode_index=rows(dtype=torch.int64),
                           valid=rows(dtype=torch.bool), state_names=list(schema.STATE_NAMES),
                           action_names=list(schema.ACTION_NAMES_XYZRZ))
        return cls("none (train --no-demos)", "", None, rt)

    @property
    def action_dim(self) -> int:
        return int(self.tensors.action.shape[1])

    @property
    def action_names(self) -> list[str]:
        return self.tensors.action_names or schema.ACTION_NAMES_XYZRZ

    @property
    def num_episodes(self) -> int:
        return int(len(np.unique(self.tensors.episode_index.numpy())))

    def episodes(self, *, reset_poses: bool = False, goals: bool = False) -> Iterator[EpisodeData]:
        """The dataset's episodes; ``reset_poses``: with each one's reset pose from the dataset's sidecar (a
        base-frame featurizer needs them), refusing a dataset that lacks any; ``goals``: with each one's
        privileged goal from the sidecar's meta (an asymmetric critic), refusing one that lacks any."""
        poses = goal_rows = None
        if (reset_poses or goals) and len(self.tensors):
            from shield_data.datasets.reader import read_episode_rows, read_reset_poses

            needs = "base observation frame" if reset_poses else "asymmetric critic"
            if self.root is None or not (self.root / schema.SHIELD_EPISODES_FILE).is_file():
                raise DatasetError(self.where, f"no {schema.SHIELD_EPISODES_FILE}: the episodes' meta, which the "
                                               f"{needs} needs, is unknown")
            wanted = set(np.unique(self.tensors.episode_index.numpy()).tolist())
            side = self.root / schema.SHIELD_EPISODES_FILE
            if reset_poses:
                poses = read_reset_poses(self.root)
                missing = sorted(wanted - set(poses))
                if missing:
                    raise DatasetError(side, f"episodes {missing[:5]} have no meta.reset_pose, which the base "
                                             "observation frame needs")
            if goals:
                rows = read_episode_rows(self.root)
                goal_rows = {i: goal_in_reset_frame(rows.get(i, {}).get("meta") or {}, f"{side} episode {i}")
                             for i in sorted(wanted)}
        return dataset_episodes(self.tensors, self.frames, poses, goal_rows)

    def describe(self) -> dict[str, Any]:
        return {"dataset": self.where, "repo_id": self.repo_id, "transitions": len(self.tensors),
                "episodes": self.num_episodes}
