"""Converters: MCAP episode logs (and later bags) -> LeRobot v3 datasets written with lerobot's own API."""

from __future__ import annotations

from shield_data.converters.lerobot_writer import (
    ConvertReport,
    convert_logs,
    dataset_features,
    write_episodes,
)

__all__ = ["ConvertReport", "convert_logs", "dataset_features", "write_episodes"]
