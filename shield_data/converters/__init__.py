"""Converters: MCAP episode logs and ROS bags -> LeRobot v3 datasets, through one pipeline (``pipeline``)."""

from __future__ import annotations

from shield_data.converters.lerobot_writer import convert_logs
from shield_data.converters.pipeline import Candidate, convert_episodes, file_sha256
from shield_data.datasets.format import ConvertReport, dataset_features, write_dataset

write_episodes = write_dataset  # the old name of the writer

__all__ = ["Candidate", "ConvertReport", "convert_episodes", "convert_logs", "dataset_features", "file_sha256",
           "write_dataset", "write_episodes"]
