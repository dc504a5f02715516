"""Realistic ROS 1 / ROS 2 bags written with rosbags' own writers, and the ground truth they came from.

A bag holds a UR5e-like teleoperated insertion session: two episodes marked by ``start`` / ``stop``
strings, the TCP pose and twist at 100 Hz, a 500 Hz F/T sensor, a 30 Hz compressed (PNG) wrist camera,
a 15 Hz raw ``bgr8`` scene camera with padded rows, 20 Hz teleop velocity commands, a teleop-active flag
published on change (or a custom ``shield_msgs/msg/Intervention`` at 10 Hz), success flags, a 20 Hz
reward and a 125 Hz ``JointState``. Header stamps are the sample times; the recorder's log times lag
them by 2-3 ms, so a reader that aligns by log time is caught by the tests.
"""

from __future__ import annotations

import dataclasses
import io
import math
import pathlib
import sqlite3

import numpy as np

NS = 1_000_000_000
T_BAG_NS = 1_700_000_000 * NS + 123_000_000
EPISODES_S = ((0.5, 3.5), (4.5, 7.5))
"""(start, stop) marker times of the two episodes, seconds after T_BAG_NS."""
SUCCESS = (True, False)
CORRECTION_WINDOWS_S = ((1.5, 2.0), (5.2, 5.5))
"""Intervals (s) in which the teleop operator took over (the correction flag is true)."""
DURATION_S = 8.0

INTERVENTION_MSG = "std_msgs/Header header\nbool active\nstring who\n"
INTERVENTION = "shield_msgs/msg/Intervention"

TOPICS = {
    "/ur5e/tcp_pose": "geometry_msgs/msg/PoseStamped",
    "/ur5e/tcp_twist": "geometry_msgs/msg/TwistStamped",
    "/ft_sensor/wrench": "geometry_msgs/msg/WrenchStamped",
    "/wrist_camera/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
    "/scene_camera/image_raw": "sensor_msgs/msg/Image",
    "/teleop/cmd_vel": "geometry_msgs/msg/TwistStamped",
    "/teleop/active": "std_msgs/msg/Bool",
    "/task/success": "std_msgs/msg/Bool",
    "/task/reward": "std_msgs/msg/Float32",
    "/episode/event": "std_msgs/msg/String",
    "/joint_states": "sensor_msgs/msg/JointState",
}
CUSTOM_TOPIC = "/shield/intervention"
SCENE_H, SCENE_W, SCENE_PAD = 6, 8, 4
WRIST_HW = 16

P0 = np.array([0.40, -0.10, 0.30])
YAW0 = 0.5


# ------------------------------------------------------------------------------------ ground truth
def quat_xyzw(t: np.ndarray) -> np.ndarray:
    """Orientation (x, y, z, w): yaw about base z, the tool flipped about x, a small wobble about y."""
    yaw = YAW0 + 0.05 * t
    tilt = 0.02 * np.sin(2 * t)
    qz = np.stack([np.zeros_like(t), np.zeros_like(t), np.sin(yaw / 2), np.cos(yaw / 2)], -1)
    qx = np.array([1.0, 0.0, 0.0, 0.0])  # pi about x
    qy = np.stack([np.zeros_like(t), np.sin(tilt / 2), np.zeros_like(t), np.cos(tilt / 2)], -1)
    return _mul_xyzw(_mul_xyzw(qz, np.broadcast_to(qx, qz.shape)), qy)


def _mul_xyzw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def position(t: np.ndarray) -> np.ndarray:
    return P0 + np.stack([0.001 * np.sin(t), 0.002 * t, -0.003 * t + 0.0005 * np.sin(3 * t)], -1)


def linear_velocity(t: np.ndarray) -> np.ndarray:
    return np.stack([0.001 * np.cos(t), np.full_like(t, 0.002), -0.003 + 0.0015 * np.cos(3 * t)], -1)


def command(t: np.ndarray) -> np.ndarray:
    """Teleop twist (vx, vy, vz, wx, wy, wz): vz exceeds the 0.02 m/s scale at times (clipped)."""
    z = np.zeros_like(t)
    return np.stack(
        [0.015 * np.sin(2 * t), 0.01 * np.cos(t), 0.03 * np.sin(0.7 * t), z, z, 0.1 * np.sin(t)], -1
    )


def corrected(t: np.ndarray) -> np.ndarray:
    out = np.zeros(t.shape, bool)
    for a, b in CORRECTION_WINDOWS_S:
        out |= (t >= a) & (t < b)
    return out


@dataclasses.dataclass
class Stream:
    """What was written on one topic: header stamps (ns), log times (ns), and the values."""

    t: np.ndarray
    log_t: np.ndarray
    values: np.ndarray | list


@dataclasses.dataclass
class BagTruth:
    path: pathlib.Path
    kind: str
    streams: dict[str, Stream]
    episodes_ns: list[tuple[int, int]]

    def held(self, topic: str, tick_ns: int) -> int:
        """Index of the last sample stamped at or before a tick (the ``hold`` oracle, a plain loop)."""
        t = self.streams[topic].t
        best = -1
        for i, s in enumerate(t):
            if s <= tick_ns:
                best = i
            else:
                break
        return best


def _grid(
    rate_hz: float, phase_s: float, duration_s: float, off: tuple[tuple[float, float], ...] = ()
) -> np.ndarray:
    t = phase_s + np.arange(math.floor((duration_s - phase_s) * rate_hz) + 1) / rate_hz
    t = t[t < duration_s]
    for a, b in off:
        t = t[(t < a) | (t >= b)]
    return t


def _png(rgb: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, format="PNG")
    return buf.getvalue()


def wrist_frame(i: int) -> np.ndarray:
    """The i-th wrist camera frame: R = frame number, G = column gradient, B = row gradient."""
    img = np.zeros((WRIST_HW, WRIST_HW, 3), np.uint8)
    img[..., 0] = i % 256
    img[..., 1] = np.arange(WRIST_HW)[None, :] * 10
    img[..., 2] = np.arange(WRIST_HW)[:, None] * 5
    return img


def scene_frame(i: int) -> np.ndarray:
    """The i-th scene camera frame (RGB): R = frame number, G = 50 + column, B = 150 + row."""
    img = np.zeros((SCENE_H, SCENE_W, 3), np.uint8)
    img[..., 0] = i % 256
    img[..., 1] = 50 + np.arange(SCENE_W)[None, :]
    img[..., 2] = 150 + np.arange(SCENE_H)[:, None]
    return img


# ------------------------------------------------------------------------------------------ writing
def write_bag(
    kind: str,
    path: pathlib.Path,
    *,
    correction: str = "bool",
    duration_s: float = DURATION_S,
    episodes_s: tuple[tuple[float, float], ...] = EPISODES_S,
    light: bool = False,
    pose_off: tuple[tuple[float, float], ...] = (),
    cmd_off: tuple[tuple[float, float], ...] = (),
    strip_definitions: bool = False,
    seed: int = 0,
) -> BagTruth:
    """Write a bag of ``kind`` ``ros1`` (``.bag``), ``sqlite3`` or ``mcap`` (rosbag2 directories).

    Args:
        correction: ``bool`` (``/teleop/active`` on change) or ``custom`` (``/shield/intervention``,
            a ``shield_msgs/msg/Intervention`` defined only inside the bag).
        light: only pose, wrench, commands and markers (for long bags).
        pose_off, cmd_off: intervals (s) in which the pose / the commands are not published.
        strip_definitions: delete the embedded message definitions (sqlite3 only), like a Humble bag.
    """
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ros1 = kind == "ros1"
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg(INTERVENTION_MSG, INTERVENTION))
    M = ts.types
    rng = np.random.default_rng(seed)
    seqs: dict[str, int] = {}

    def stamp(t_ns: int):
        return M["builtin_interfaces/msg/Time"](sec=t_ns // NS, nanosec=t_ns % NS)

    def header(topic: str, t_ns: int, frame: str):
        if ros1:
            seqs[topic] = seqs.get(topic, -1) + 1
            return M["std_msgs/msg/Header"](seq=seqs[topic], stamp=stamp(t_ns), frame_id=frame)
        return M["std_msgs/msg/Header"](stamp=stamp(t_ns), frame_id=frame)

    def vec(name: str, x: float, y: float, z: float):
        return M[name](x=float(x), y=float(y), z=float(z))

    records: list[tuple[int, str, object]] = []  # (log time, topic, message)
    streams: dict[str, Stream] = {}

    def emit(topic: str, t_s: np.ndarray, values, make, latency: bool = True) -> None:
        t_ns = T_BAG_NS + np.round(t_s * NS).astype(np.int64)
        lag = (
            (2_000_000 + rng.integers(0, 1_000_000, t_ns.size)) if latency else np.zeros(t_ns.size, np.int64)
        )
        log = t_ns + lag
        for k in range(t_ns.size):
            records.append((int(log[k]), topic, make(int(t_ns[k]), k)))
        streams[topic] = Stream(t=t_ns, log_t=log, values=values)

    # robot state
    tp = _grid(100, 0.003, duration_s, pose_off)
    pos, quat = position(tp), quat_xyzw(tp)
    emit(
        "/ur5e/tcp_pose",
        tp,
        np.c_[pos, quat],
        lambda t, k: M["geometry_msgs/msg/PoseStamped"](
            header=header("/ur5e/tcp_pose", t, "base"),
            pose=M["geometry_msgs/msg/Pose"](
                position=vec("geometry_msgs/msg/Point", *pos[k]),
                orientation=M["geometry_msgs/msg/Quaternion"](
                    x=quat[k, 0], y=quat[k, 1], z=quat[k, 2], w=quat[k, 3]
                ),
            ),
        ),
    )
    tw = _grid(500, 0.001, duration_s)
    wrench = np.c_[
        np.full(tw.size, 0.5),
        -0.2 * np.cos(tw),
        -5.0 - 2.0 * np.sin(2 * np.pi * 3 * tw),
        0.01 * np.sin(tw),
        np.full(tw.size, -0.02),
        0.003 * tw,
    ] + rng.normal(0, 0.05, (tw.size, 6))
    emit(
        "/ft_sensor/wrench",
        tw,
        wrench,
        lambda t, k: M["geometry_msgs/msg/WrenchStamped"](
            header=header("/ft_sensor/wrench", t, "ft_sensor"),
            wrench=M["geometry_msgs/msg/Wrench"](
                force=vec("geometry_msgs/msg/Vector3", *wrench[k, :3]),
                torque=vec("geometry_msgs/msg/Vector3", *wrench[k, 3:]),
            ),
        ),
    )
    tc = _grid(20, 0.007, duration_s, cmd_off)
    cmd = command(tc)
    emit(
        "/teleop/cmd_vel",
        tc,
        cmd,
        lambda t, k: M["geometry_msgs/msg/TwistStamped"](
            header=header("/teleop/cmd_vel", t, "base"),
            twist=M["geometry_msgs/msg/Twist"](
                linear=vec("geometry_msgs/msg/Vector3", *cmd[k, :3]),
                angular=vec("geometry_msgs/msg/Vector3", *cmd[k, 3:]),
            ),
        ),
    )
    ev_t, ev_v = [], []
    for a, b in episodes_s:
        ev_t += [a, b]
        ev_v += ["start", "stop"]
    emit(
        "/episode/event",
        np.array(ev_t),
        ev_v,
        lambda t, k: M["std_msgs/msg/String"](data=ev_v[k]),
        latency=False,
    )

    if not light:
        vel = np.c_[linear_velocity(tp), np.zeros((tp.size, 2)), np.full(tp.size, 0.05)]
        emit(
            "/ur5e/tcp_twist",
            tp,
            vel,
            lambda t, k: M["geometry_msgs/msg/TwistStamped"](
                header=header("/ur5e/tcp_twist", t, "base"),
                twist=M["geometry_msgs/msg/Twist"](
                    linear=vec("geometry_msgs/msg/Vector3", *vel[k, :3]),
                    angular=vec("geometry_msgs/msg/Vector3", *vel[k, 3:]),
                ),
            ),
        )
        ti = _grid(30, 0.013, duration_s)
        pngs = [_png(wrist_frame(k)) for k in range(ti.size)]
        emit(
            "/wrist_camera/image_raw/compressed",
            ti,
            [wrist_frame(k) for k in range(ti.size)],
            lambda t, k: M["sensor_msgs/msg/CompressedImage"](
                header=header("/wrist_camera/image_raw/compressed", t, "wrist_camera"),
                format="png",
                data=np.frombuffer(pngs[k], np.uint8),
            ),
        )

        def scene(t: int, k: int):
            rows = np.zeros((SCENE_H, SCENE_W * 3 + SCENE_PAD), np.uint8)
            rows[:, : SCENE_W * 3] = scene_frame(k)[..., ::-1].reshape(SCENE_H, -1)  # bgr8
            return M["sensor_msgs/msg/Image"](
                header=header("/scene_camera/image_raw", t, "scene_camera"),
                height=SCENE_H,
                width=SCENE_W,
                encoding="bgr8",
                is_bigendian=0,
                step=SCENE_W * 3 + SCENE_PAD,
                data=rows.reshape(-1),
            )

        ts_ = _grid(15, 0.021, duration_s)
        emit("/scene_camera/image_raw", ts_, [scene_frame(k) for k in range(ts_.size)], scene)
        tj = _grid(125, 0.002, duration_s)
        joints = np.stack([0.1 * np.sin(tj + j) for j in range(6)], -1)
        names = [f"joint_{j}" for j in range(6)]
        emit(
            "/joint_states",
            tj,
            joints,
            lambda t, k: M["sensor_msgs/msg/JointState"](
                header=header("/joint_states", t, ""),
                name=names,
                position=joints[k],
                velocity=np.zeros(6),
                effort=np.zeros(6),
            ),
        )
        if correction == "bool":
            tf = [0.1]
            for a, b in CORRECTION_WINDOWS_S:
                tf += [a, b]
            tf_a = np.array(tf)
            flags = corrected(tf_a + 1e-9)
            emit(
                "/teleop/active",
                tf_a,
                flags,
                lambda t, k: M["std_msgs/msg/Bool"](data=bool(flags[k])),
                latency=False,
            )
        else:
            tf_a = _grid(10, 0.0, duration_s)
            flags = corrected(tf_a)
            emit(
                CUSTOM_TOPIC,
                tf_a,
                flags,
                lambda t, k: M[INTERVENTION](
                    header=header(CUSTOM_TOPIC, t, ""),
                    active=bool(flags[k]),
                    who="operator" if flags[k] else "",
                ),
            )
        tsu = np.array([b - 0.2 for _, b in episodes_s])
        emit(
            "/task/success",
            tsu,
            list(SUCCESS),
            lambda t, k: M["std_msgs/msg/Bool"](data=SUCCESS[k]),
            latency=False,
        )
        tr = _grid(20, 0.011, duration_s)
        reward = np.zeros(tr.size, np.float32)
        for (_, b), ok in zip(episodes_s, SUCCESS):
            reward[(tr >= b - 0.3) & (tr < b) & ok] = 1.0
        emit(
            "/task/reward",
            tr,
            reward,
            lambda t, k: M["std_msgs/msg/Float32"](data=float(reward[k])),
            latency=False,
        )

    records.sort(key=lambda r: r[0])
    if ros1:
        from rosbags.rosbag1 import Writer as Writer1

        writer = Writer1(path)
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if kind == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    types = {**TOPICS, CUSTOM_TOPIC: INTERVENTION}
    with writer:
        conns = {topic: writer.add_connection(topic, types[topic], typestore=ts) for topic in streams}
        for log_t, topic, msg in records:
            writer.write(conns[topic], log_t, serialize(msg, types[topic]))
    if strip_definitions:
        assert kind == "sqlite3", "only sqlite3 bags store definitions in a table we can drop"
        (db,) = path.glob("*.db3")
        with sqlite3.connect(db) as con:
            con.execute("DELETE FROM message_definitions")
    episodes_ns = [(T_BAG_NS + round(a * NS), T_BAG_NS + round(b * NS)) for a, b in episodes_s]
    return BagTruth(path=path, kind=kind, streams=streams, episodes_ns=episodes_ns)


def bag_path(tmp: pathlib.Path, kind: str, name: str = "session") -> pathlib.Path:
    """Where a bag of ``kind`` goes: ``name.bag`` for ROS 1, a directory ``name`` for ROS 2."""
    return tmp / (f"{name}.bag" if kind == "ros1" else name)
