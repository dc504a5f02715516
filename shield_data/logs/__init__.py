"""Episode logs on disk (one episode per MCAP file of standard ROS 2 messages) and episode sinks."""

# A log holds, per control step k, the state at ``t_ns[k]`` (schema.STATE_TOPICS), the action applied at
# ``t_ns[k]`` (schema.STEP_TOPICS) and the labels of the transition k -> k+1 stamped ``t_ns[k+1]``
# (schema.LABEL_TOPICS). Episode metadata is stored twice: as MCAP metadata records (schema.METADATA_START /
# METADATA_END, each value JSON) and as JSON std_msgs/msg/String messages on schema.TOPIC_EPISODE for
# viewers that show only messages. Every message type is a standard ROS 2 type, so Foxglove, rerun and
# ``ros2 bag`` read the files without our code. Modules: messages (ROS 2 definitions, topics), cdr (CDR
# packing), images (PNG), writer, reader, builder (rows -> Episode, metadata validation), sinks.
from shield_data.logs.messages import TOPIC_SCHEMAS, TOPIC_WRIST_IMAGE, camera_topic
from shield_data.logs.reader import EpisodeReader, IncompleteLogError, list_episode_logs, read_episode
from shield_data.logs.sinks import EpisodeBuffer, EpisodeSink, FanOutSink, TimedSink
from shield_data.logs.writer import EpisodeWriter

__all__ = [
    "TOPIC_SCHEMAS",
    "TOPIC_WRIST_IMAGE",
    "EpisodeBuffer",
    "EpisodeReader",
    "EpisodeSink",
    "EpisodeWriter",
    "FanOutSink",
    "TimedSink",
    "IncompleteLogError",
    "camera_topic",
    "list_episode_logs",
    "read_episode",
]
