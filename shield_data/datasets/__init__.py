"""LeRobot datasets -> replay tensors, in bulk (columnar), for the trainers."""

from __future__ import annotations

from shield_data.datasets.replay import ReplayTensors, load_dataset, load_replay

__all__ = ["ReplayTensors", "load_dataset", "load_replay"]
