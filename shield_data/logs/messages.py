"""ROS 2 message definitions of an episode log: schema texts, the schema of each topic, camera topics."""

from __future__ import annotations

from shield_data import schema as S

__all__ = [
    "BOOL",
    "COMPRESSED_IMAGE",
    "FLOAT32",
    "FLOAT32_MULTI_ARRAY",
    "MSGDEFS",
    "POSE_STAMPED",
    "READ_TOPICS",
    "STRING",
    "TOPIC_SCHEMAS",
    "TOPIC_WRIST_IMAGE",
    "TWIST_STAMPED",
    "WRENCH_STAMPED",
    "camera_topic",
    "topic_camera",
]


def _msgdef(top: str, *deps: str) -> str:
    """Concatenate a ``ros2msg`` definition: the top-level text, then each dependency after a delimiter.

    Dependencies are named ``MSG: pkg/Type`` as rosbag2 writes them, not ``pkg/msg/Type``: rerun's ROS 2
    reflection resolves ``std_msgs/Header`` fields only against the short name (mcap_ros2 accepts both).
    """
    sep = "=" * 80
    return "\n".join([top.strip(), *(f"{sep}\n{d.strip()}" for d in deps)]) + "\n"


_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z"
_QUATERNION = "MSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1"
_POSE = "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"
_VECTOR3 = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z"
_TWIST = "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular"
_WRENCH = "MSG: geometry_msgs/Wrench\ngeometry_msgs/Vector3 force\ngeometry_msgs/Vector3 torque"
_LAYOUT = "MSG: std_msgs/MultiArrayLayout\nstd_msgs/MultiArrayDimension[] dim\nuint32 data_offset"
_DIMENSION = "MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride"

COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
FLOAT32_MULTI_ARRAY = "std_msgs/msg/Float32MultiArray"
STRING = "std_msgs/msg/String"
FLOAT32 = "std_msgs/msg/Float32"
BOOL = "std_msgs/msg/Bool"

MSGDEFS: dict[str, str] = {
    POSE_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Pose pose", _HEADER, _TIME, _POSE, _POINT, _QUATERNION
    ),
    TWIST_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Twist twist", _HEADER, _TIME, _TWIST, _VECTOR3
    ),
    WRENCH_STAMPED: _msgdef(
        "std_msgs/Header header\ngeometry_msgs/Wrench wrench", _HEADER, _TIME, _WRENCH, _VECTOR3
    ),
    FLOAT32_MULTI_ARRAY: _msgdef("std_msgs/MultiArrayLayout layout\nfloat32[] data", _LAYOUT, _DIMENSION),
    STRING: _msgdef("string data"),
    FLOAT32: _msgdef("float32 data"),
    BOOL: _msgdef("bool data"),
    COMPRESSED_IMAGE: _msgdef("std_msgs/Header header\nstring format\nuint8[] data", _HEADER, _TIME),
}
"""Complete ``ros2msg`` definitions (ROS 2 field layout, comments dropped) keyed by schema name."""

TOPIC_SCHEMAS: dict[str, str] = {
    S.TOPIC_EPISODE: STRING,
    S.TOPIC_POSE_REL: POSE_STAMPED,
    S.TOPIC_POSE: POSE_STAMPED,
    S.TOPIC_TWIST: TWIST_STAMPED,
    S.TOPIC_WRENCH: WRENCH_STAMPED,
    S.TOPIC_ACTION: FLOAT32_MULTI_ARRAY,
    S.TOPIC_CMD_TWIST: TWIST_STAMPED,
    S.TOPIC_SOURCE: STRING,
    S.TOPIC_REWARD: FLOAT32,
    S.TOPIC_TERMINATED: BOOL,
    S.TOPIC_TRUNCATED: BOOL,
}
"""The schema name of every topic an episode log has."""

READ_TOPICS = frozenset(TOPIC_SCHEMAS) - {S.TOPIC_EPISODE}
"""The topics the reader decodes (``/episode`` repeats the metadata records for viewers)."""

TOPIC_WRIST_IMAGE = S.TOPIC_WRIST_IMAGE
"""sensor_msgs/msg/CompressedImage (PNG), frame ``wrist_camera``, one frame per state (T+1). Optional."""

_CAMERA_TOPIC_PREFIX, _CAMERA_TOPIC_SUFFIX = "/", "_camera/image/compressed"


def camera_topic(camera: str) -> str:
    """The image topic of a camera name (``wrist`` -> ``/wrist_camera/image/compressed``)."""
    if not camera or "/" in camera:
        raise ValueError(f"camera name {camera!r} must be a non-empty name without '/'")
    return f"{_CAMERA_TOPIC_PREFIX}{camera}{_CAMERA_TOPIC_SUFFIX}"


def topic_camera(topic: str) -> str | None:
    """The camera name of an image topic, or None for any other topic."""
    if topic.startswith(_CAMERA_TOPIC_PREFIX) and topic.endswith(_CAMERA_TOPIC_SUFFIX):
        name = topic[len(_CAMERA_TOPIC_PREFIX):-len(_CAMERA_TOPIC_SUFFIX)]
        return name if name and "/" not in name else None
    return None


assert camera_topic("wrist") == TOPIC_WRIST_IMAGE
