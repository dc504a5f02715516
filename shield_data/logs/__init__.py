"""Episode logs on disk: one episode per MCAP file of standard ROS 2 messages."""

from shield_data.logs.mcap_log import (
    EpisodeReader,
    EpisodeWriter,
    IncompleteLogError,
    list_episode_logs,
    read_episode,
)

__all__ = ["EpisodeReader", "EpisodeWriter", "IncompleteLogError", "list_episode_logs", "read_episode"]
