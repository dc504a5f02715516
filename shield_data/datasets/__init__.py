"""LeRobot datasets: the format (``format``), dataset -> Episode (``reader``), ``validate``, replay tensors."""

from __future__ import annotations

from shield_data.datasets.format import (
    ConvertReport,
    column,
    dataset_features,
    load_dataset,
    read_sidecar,
    write_dataset,
)
from shield_data.datasets.reader import dataset_episode

__all__ = ["ConvertReport", "FeatureMap", "ReplayTensors", "column", "dataset_episode", "dataset_features",
           "load_dataset", "load_mapped_replay", "load_replay", "read_sidecar", "write_dataset"]


def __getattr__(name: str):
    if name in ("ReplayTensors", "load_replay"):
        from shield_data.datasets import replay

        return getattr(replay, name)
    if name in ("FeatureMap", "load_mapped_replay"):
        from shield_data.datasets import feature_map

        return getattr(feature_map, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
