"""Moved: dataset -> Episode now lives in :mod:`shield_data.datasets.reader` (this name is kept for old imports)."""

from __future__ import annotations

from shield_data.datasets.reader import dataset_episode

__all__ = ["dataset_episode"]
