"""The single source of names: MCAP topics, LeRobot feature keys, state layout, units, frames, action sources.

Units are SI throughout (m, rad, m/s, rad/s, N, N*m, s). Frames:
  * ``base``   -- the robot base (world) frame.
  * ``reset``  -- the TCP frame at the episode's reset pose (the paper's Algorithm 2 origin). Relative
                  poses, velocities and actions are expressed in it.
  * ``ft``     -- the force/torque sensor frame, rigidly attached to the plug.
"""

from __future__ import annotations

import enum


# ----------------------------------------------------------------------------------------------- sources
class ActionSource(enum.IntEnum):
    """Who produced the action of a step. Stored as this integer in datasets and as its name in logs."""

    AGENT = 0
    DEMO = 1
    CORRECTION = 2

    @classmethod
    def parse(cls, value: str | int) -> ActionSource:
        if isinstance(value, str):
            try:
                return cls[value.upper()]
            except KeyError:
                raise ValueError(f"unknown action source {value!r}; expected one of "
                                 f"{[s.name.lower() for s in cls]}") from None
        return cls(int(value))

    @property
    def label(self) -> str:
        return self.name.lower()


# ------------------------------------------------------------------------------------------------ state
POSE_NAMES = ["rel_x", "rel_y", "rel_z", "rel_rx", "rel_ry", "rel_rz"]
VEL_NAMES = ["vel_x", "vel_y", "vel_z", "vel_rx", "vel_ry", "vel_rz"]
WRENCH_NAMES = ["force_x", "force_y", "force_z", "torque_x", "torque_y", "torque_z"]
STATE_NAMES = POSE_NAMES + VEL_NAMES + WRENCH_NAMES
"""``observation.state`` layout: relative TCP pose (position m, rotation vector rad, reset frame),
TCP twist (m/s, rad/s, reset frame), and wrist wrench (N, N*m, ft frame, averaged over the control period)."""

STATE_SLICES = {
    "pose": slice(0, 6),
    "velocity": slice(6, 12),
    "wrench": slice(12, 18),
}

# Fixed scales that bring each state component to O(1) for networks (SI value / scale).
STATE_SCALE = [0.01] * 3 + [0.1] * 3 + [0.02] * 3 + [0.5] * 3 + [10.0] * 3 + [0.5] * 3

ACTION_NAMES_XYZRZ = ["vx", "vy", "vz", "wz"]
"""Normalised action: Cartesian TCP velocity in the reset frame, in [-1, 1] of the maximum speed."""

# ----------------------------------------------------------------------------------------------- topics
TOPIC_POSE_REL = "/tcp/pose_rel"  # geometry_msgs/msg/PoseStamped, frame "reset"
TOPIC_POSE = "/tcp/pose"  # geometry_msgs/msg/PoseStamped, frame "base"
TOPIC_TWIST = "/tcp/twist"  # geometry_msgs/msg/TwistStamped, frame "reset"
TOPIC_WRENCH = "/ft/wrench"  # geometry_msgs/msg/WrenchStamped, frame "ft"
TOPIC_ACTION = "/action"  # std_msgs/msg/Float32MultiArray, normalised [-1, 1]
TOPIC_CMD_TWIST = "/action/twist"  # geometry_msgs/msg/TwistStamped, commanded velocity in SI, frame "reset"
TOPIC_SOURCE = "/action/source"  # std_msgs/msg/String: agent | demo | correction
TOPIC_REWARD = "/reward"  # std_msgs/msg/Float32
TOPIC_TERMINATED = "/terminated"  # std_msgs/msg/Bool
TOPIC_TRUNCATED = "/truncated"  # std_msgs/msg/Bool
TOPIC_EPISODE = "/episode"  # std_msgs/msg/String, JSON metadata (start and end)
TOPIC_WRIST_IMAGE = "/wrist_camera/image/compressed"  # sensor_msgs/msg/CompressedImage (PNG), one per state

STATE_TOPICS = (TOPIC_POSE_REL, TOPIC_POSE, TOPIC_TWIST, TOPIC_WRENCH)
STEP_TOPICS = (TOPIC_ACTION, TOPIC_CMD_TWIST, TOPIC_SOURCE)
LABEL_TOPICS = (TOPIC_REWARD, TOPIC_TERMINATED, TOPIC_TRUNCATED)
REQUIRED_TOPICS = (TOPIC_POSE_REL, TOPIC_TWIST, TOPIC_WRENCH, TOPIC_ACTION, TOPIC_SOURCE,
                   TOPIC_REWARD, TOPIC_TERMINATED, TOPIC_TRUNCATED)

FRAME_BASE, FRAME_RESET, FRAME_FT = "base", "reset", "ft"

METADATA_START = "shield_data.episode_start"
METADATA_END = "shield_data.episode_end"
LOG_FORMAT_VERSION = "1"

# ---------------------------------------------------------------------------------------- dataset keys
OBS_STATE = "observation.state"
ACTION = "action"
REWARD = "next.reward"
DONE = "next.done"
TRUNCATED = "next.truncated"
IS_INTERVENTION = "complementary_info.is_intervention"
ACTION_SOURCE = "complementary_info.action_source"
SIM_FAULT = "complementary_info.sim_fault"
OBS_IMAGES = "observation.images"  # + "." + camera name: video (or lossless image) feature

SHIELD_EPISODES_FILE = "meta/shield_episodes.jsonl"
"""Per-episode sidecar in a dataset: source log, its hash, success, counts of steps per action source."""
