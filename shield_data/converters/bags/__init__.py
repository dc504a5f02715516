"""ROS 1 ``.bag`` files and ROS 2 bags (sqlite3 or MCAP) -> Episodes on the control clock, via a TopicMap.

The flow is: open the bag with rosbags' ``AnyReader`` (``reader``; types come from the definitions the bag
embeds, else from the map's ``[types]``), resolve every mapped topic and field path against the message
types (``fields``, ``streams``; errors list what the bag has), read each mapped topic once, cut the pose
stream into episodes (``boundary``), put control ticks at ``fps`` from each episode's first pose stamp to
its last, and sample every stream at the ticks with ``numpy.searchsorted`` (``alignment``: ``hold``,
``nearest`` or ``average``); ``episodes`` builds each episode, ``api`` holds the entry points.

Usage::

    episodes, report = read_bag_episodes("run.bag", load_topic_map("ur5e.toml"), fps=20)
    print(report)                       # per stream: rate, samples, method, staleness
    bag_to_logs("run.bag", "ur5e.toml", "logs/")           # one MCAP episode log per episode
    convert_bag("run.bag", "ur5e.toml", repo_id="local/real", root="datasets/real")
"""

from __future__ import annotations

from shield_data.converters.bags.api import bag_to_logs, convert_bag, read_bag_episodes, write_bag_logs
from shield_data.converters.bags.episodes import BagEpisode
from shield_data.converters.bags.errors import (
    BagError,
    BagReadError,
    BoundaryError,
    FieldPathError,
    ImageDecodeError,
    MissingTopicError,
    NoMessagesError,
    StaleStreamError,
    TopicTypeError,
)
from shield_data.converters.bags.reader import PathLike, ProgressFn
from shield_data.converters.bags.report import AlignmentReport, EpisodeSummary, StreamReport
from shield_data.converters.topic_map import TopicMap, TopicMapError, load_topic_map

__all__ = [
    "AlignmentReport",
    "BagEpisode",
    "BagError",
    "BagReadError",
    "BoundaryError",
    "EpisodeSummary",
    "FieldPathError",
    "ImageDecodeError",
    "MissingTopicError",
    "NoMessagesError",
    "PathLike",
    "ProgressFn",
    "StaleStreamError",
    "StreamReport",
    "TopicMap",
    "TopicMapError",
    "TopicTypeError",
    "bag_to_logs",
    "convert_bag",
    "load_topic_map",
    "read_bag_episodes",
    "write_bag_logs",
]
