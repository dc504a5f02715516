"""ROS bags -> Episodes: the three storage formats, alignment against the generating functions, typed
errors that list what the bag has, and the two ways out (MCAP episode logs, a LeRobot dataset)."""

from __future__ import annotations

import dataclasses
import hashlib
import math
import pathlib
import re
import time

import bag_factory as bf
import numpy as np
import pytest

from shield_data import schema
from shield_data.converters.bags import (
    BagReadError,
    BoundaryError,
    FieldPathError,
    MissingTopicError,
    NoMessagesError,
    StaleStreamError,
    TopicTypeError,
    bag_to_logs,
    convert_bag,
    read_bag_episodes,
)
from shield_data.converters.topic_map import RewardSpec, TopicMap, TopicMapError, load_topic_map
from shield_data.errors import LogExistsError, ShieldDataError
from shield_data.schema import ActionSource

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "topic_map_ur5e.toml"
FORMATS = ("ros1", "sqlite3", "mcap")
FPS = 20
PERIOD_NS = bf.NS // FPS
SCALE = np.array([0.02, 0.02, 0.02, 0.2])
CMD_COLS = [0, 1, 2, 5]  # vx, vy, vz, wz of the teleop twist


@pytest.fixture(scope="module")
def example() -> TopicMap:
    return load_topic_map(EXAMPLE)


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, bf.BagTruth]:
    tmp = tmp_path_factory.mktemp("bags")
    return {kind: bf.write_bag(kind, bf.bag_path(tmp, kind, f"session_{kind}")) for kind in FORMATS}


@pytest.fixture(scope="module")
def read(bags: dict[str, bf.BagTruth], example: TopicMap) -> dict[str, tuple]:
    return {kind: read_bag_episodes(truth.path, example) for kind, truth in bags.items()}


def _map(base: TopicMap, **sections) -> TopicMap:
    """The example map with some sections replaced (``section=dict(...)`` or a spec object)."""
    out = {}
    for key, value in sections.items():
        if isinstance(value, dict):
            cur = getattr(base, key)
            value = dataclasses.replace(cur, **value) if cur is not None else value
        out[key] = value
    return dataclasses.replace(base, **out)


def expected_ticks(truth: bf.BagTruth, episode: int) -> np.ndarray:
    """Ticks every 50 ms from the first pose stamp at or after the start marker to the last before stop."""
    a, b = truth.episodes_ns[episode]
    t = truth.streams["/ur5e/tcp_pose"].t
    inside = t[(t >= a) & (t <= b)]
    steps = (int(inside[-1]) - int(inside[0])) * FPS // bf.NS
    return int(inside[0]) + np.arange(steps + 1, dtype=np.int64) * PERIOD_NS


# ---------------------------------------------------------------------------------- rotations oracle
def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rotation(t_s: float) -> np.ndarray:
    """The generating orientation as a matrix, built from the angles (not from the quaternions)."""
    return _rz(bf.YAW0 + 0.05 * t_s) @ np.diag([1.0, -1.0, -1.0]) @ _ry(0.02 * math.sin(2 * t_s))


def matrix_rotvec(R: np.ndarray) -> np.ndarray:
    angle = math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2)))
    if angle < 1e-12:
        return np.zeros(3)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    return w / (2 * math.sin(angle)) * angle


def rel_s(t_ns: int) -> float:
    return (t_ns - bf.T_BAG_NS) / bf.NS


# ------------------------------------------------------------------------------------------ formats
@pytest.mark.parametrize("kind", FORMATS)
def test_each_format_reads_two_episodes_on_the_control_clock(kind, bags, read, example):
    truth = bags[kind]
    episodes, report = read[kind]
    assert [be.episode.num_steps for be in episodes] == [len(expected_ticks(truth, i)) - 1 for i in (0, 1)]
    assert [be.episode.num_steps for be in episodes] == [59, 59]  # 2.99 s of pose per 3 s episode at 20 Hz
    for i, be in enumerate(episodes):
        ep = be.episode
        np.testing.assert_array_equal(ep.t_ns, expected_ticks(truth, i))
        ep.validate()
        assert ep.state().shape == (ep.num_steps + 1, len(schema.STATE_NAMES))
        m = ep.meta
        assert m["source"] == "real" and m["episode_index"] == i and m["task"] == "usb-insertion"
        assert m["fps"] == m["control_hz"] == FPS and m["alignment_method"] == "hold"
        assert m["action_names"] == schema.ACTION_NAMES_XYZRZ and m["state_names"] == schema.STATE_NAMES
        assert m["topic_map"] == str(EXAMPLE) and m["bag"] == str(truth.path.resolve())
        assert m["stream_methods"]["wrench"] == "average"
        files = (
            sorted(f for f in truth.path.rglob("*") if f.is_file()) if truth.path.is_dir() else [truth.path]
        )
        assert set(m["bag_files_sha256"].values()) == {
            hashlib.sha256(f.read_bytes()).hexdigest() for f in files
        }
    assert report.storage == {"ros1": "ros1", "sqlite3": "ros2-sqlite3", "mcap": "ros2-mcap"}[kind]
    assert all(s.stamp == "header" for r, s in report.streams.items() if r in ("pose", "wrench", "action"))


def test_the_three_formats_give_the_same_episodes(read):
    ref = read["mcap"][0]
    for kind in ("ros1", "sqlite3"):
        for a, b in zip(ref, read[kind][0]):
            for name in ("t_ns", "pose_rel", "pose_abs", "velocity", "wrench", "action", "source", "reward"):
                np.testing.assert_array_equal(
                    getattr(a.episode, name), getattr(b.episode, name), err_msg=name
                )


# ---------------------------------------------------------------------------------------- alignment
def test_pose_is_relative_to_the_first_pose_in_its_frame(bags, read):
    truth = bags["mcap"]
    pose = truth.streams["/ur5e/tcp_pose"]
    for be in read["mcap"][0]:
        ep = be.episode
        np.testing.assert_allclose(ep.pose_rel[0], 0.0, atol=1e-12)
        held = [truth.held("/ur5e/tcp_pose", int(t)) for t in ep.t_ns]
        s = [rel_s(int(pose.t[j])) for j in held]
        R0, p0 = rotation(s[0]), bf.position(np.array(s[0]))
        for k, sk in enumerate(s):
            p = bf.position(np.array(sk))
            np.testing.assert_allclose(ep.pose_rel[k, :3], R0.T @ (p - p0), atol=1e-12)
            np.testing.assert_allclose(ep.pose_rel[k, 3:], matrix_rotvec(R0.T @ rotation(sk)), atol=1e-9)
        q = pose.values[held][:, 3:]  # truth x, y, z, w; the episode stores w, x, y, z
        sign = np.sign(np.sum(ep.pose_abs[:, [4, 5, 6, 3]] * q, axis=1))[:, None]
        np.testing.assert_allclose(ep.pose_abs[:, :3], pose.values[held][:, :3], atol=1e-12)
        np.testing.assert_allclose(ep.pose_abs[:, [4, 5, 6, 3]] * sign, q, atol=1e-12)


def test_velocity_is_rotated_into_the_reset_frame(bags, read, example):
    truth = bags["mcap"]
    tw = truth.streams["/ur5e/tcp_twist"]
    for be in read["mcap"][0]:
        ep = be.episode
        held = [truth.held("/ur5e/tcp_twist", int(t)) for t in ep.t_ns]
        R0 = rotation(
            rel_s(int(truth.streams["/ur5e/tcp_pose"].t[truth.held("/ur5e/tcp_pose", int(ep.t_ns[0]))]))
        )
        np.testing.assert_allclose(ep.velocity[:, :3], tw.values[held][:, :3] @ R0, atol=1e-12)
        np.testing.assert_allclose(ep.velocity[:, 3:], tw.values[held][:, 3:] @ R0, atol=1e-12)
    ep = read["mcap"][0][0].episode
    held = [truth.held("/ur5e/tcp_twist", int(t)) for t in ep.t_ns]
    for frame in ("reset", "tool"):
        tm = _map(example, velocity={"frame": frame})
        got = read_bag_episodes(truth.path, tm)[0][0].episode.velocity
        if frame == "reset":  # kept as recorded
            np.testing.assert_allclose(got, tw.values[held], atol=1e-12)
            continue
        pose_t = truth.streams["/ur5e/tcp_pose"].t
        s = [rel_s(int(pose_t[truth.held("/ur5e/tcp_pose", int(t))])) for t in ep.t_ns]
        R0 = rotation(s[0])
        for k in range(len(s)):  # tool frame -> base through the pose at the tick -> reset frame
            np.testing.assert_allclose(got[k, :3], R0.T @ rotation(s[k]) @ tw.values[held[k], :3], atol=1e-12)


def test_wrench_is_the_mean_over_each_control_period(bags, read):
    truth = bags["mcap"]
    w = truth.streams["/ft_sensor/wrench"]
    for be in read["mcap"][0]:
        ep = be.episode
        for k, tick in enumerate(ep.t_ns):
            inside = (w.t > tick - PERIOD_NS) & (w.t <= tick)
            assert inside.sum() == 25  # 500 Hz over 50 ms
            np.testing.assert_allclose(ep.wrench[k], w.values[inside].mean(axis=0), atol=1e-12)


def test_action_is_the_held_command_scaled_and_clipped(bags, read):
    truth = bags["mcap"]
    cmd = truth.streams["/teleop/cmd_vel"]
    episodes, report = read["mcap"]
    clipped = 0
    for be in episodes:
        ep = be.episode
        held = [truth.held("/teleop/cmd_vel", int(t)) for t in ep.t_ns[:-1]]
        raw = cmd.values[held][:, CMD_COLS] / SCALE
        clipped += int(np.sum(np.abs(raw) > 1))
        np.testing.assert_allclose(ep.action, np.clip(raw, -1, 1).astype(np.float32), atol=1e-7)
        assert ep.action.dtype == np.float32 and np.all(np.abs(ep.action) <= 1)
    assert clipped > 0 and report.streams["action"].clipped == clipped


def test_nearest_method_picks_the_closest_sample(bags, example):
    truth = bags["mcap"]
    episodes, report = read_bag_episodes(truth.path, example, method="nearest")
    assert report.streams["pose"].method == "nearest" and report.streams["wrench"].method == "average"
    pose = truth.streams["/ur5e/tcp_pose"]
    ep = episodes[0].episode
    for k, tick in enumerate(ep.t_ns):
        j = int(np.argmin(np.abs(pose.t - tick)))
        np.testing.assert_allclose(ep.pose_abs[k, :3], pose.values[j, :3], atol=1e-12)


def test_alignment_uses_header_stamps_not_log_times(bags, example):
    truth = bags["mcap"]
    by_log = _map(example, action={"stamp": "log"})
    episodes, report = read_bag_episodes(truth.path, by_log)
    assert report.streams["action"].stamp == "log"
    cmd = truth.streams["/teleop/cmd_vel"]
    ep = episodes[0].episode
    held_log = [int(np.flatnonzero(cmd.log_t <= t)[-1]) for t in ep.t_ns[:-1]]
    np.testing.assert_allclose(
        ep.action, np.clip(cmd.values[held_log][:, CMD_COLS] / SCALE, -1, 1), atol=1e-7
    )


# --------------------------------------------------------------------------------- sources, labels
def test_corrections_map_to_correction_and_the_rest_to_default_source(bags, read, example):
    truth = bags["mcap"]
    for be in read["mcap"][0]:
        ep = be.episode
        want = bf.corrected(np.array([rel_s(int(t)) for t in ep.t_ns[:-1]]))
        assert want.any() and not want.all()
        np.testing.assert_array_equal(ep.source == ActionSource.CORRECTION, want)
        assert set(ep.source[~want].tolist()) == {ActionSource.DEMO}
    agent = dataclasses.replace(example, default_source=ActionSource.AGENT)
    ep = read_bag_episodes(truth.path, agent)[0][0].episode
    assert set(ep.source.tolist()) == {ActionSource.AGENT, ActionSource.CORRECTION}
    assert ep.source_counts()["correction"] == 10  # 1.5 s to 2.0 s at 20 Hz


@pytest.mark.parametrize("kind", ["ros1", "mcap"])
def test_a_custom_message_type_defined_in_the_bag_is_read(kind, tmp_path, example):
    truth = bf.write_bag(kind, bf.bag_path(tmp_path, kind), correction="custom")
    tm = _map(example, correction={"topic": bf.CUSTOM_TOPIC, "field": "active"})
    episodes, report = read_bag_episodes(truth.path, tm)
    assert report.streams["correction"].msgtype == bf.INTERVENTION
    assert report.streams["correction"].stamp == "header"
    flag = truth.streams[bf.CUSTOM_TOPIC]
    for be in episodes:
        ep = be.episode
        held = [truth.held(bf.CUSTOM_TOPIC, int(t)) for t in ep.t_ns[:-1]]
        np.testing.assert_array_equal(ep.source == ActionSource.CORRECTION, np.asarray(flag.values)[held])
    with pytest.raises(FieldPathError) as err:
        read_bag_episodes(truth.path, _map(example, correction={"topic": bf.CUSTOM_TOPIC, "field": "who"}))
    assert "'who' is string, not a number" in str(err.value) and "active (bool)" in str(err.value)


def test_definitions_from_the_map_for_a_bag_without_them(tmp_path, example):
    truth = bf.write_bag("sqlite3", tmp_path / "humble", correction="custom", strip_definitions=True)
    tm = _map(example, correction={"topic": bf.CUSTOM_TOPIC, "field": "active"})
    with pytest.raises(
        BagReadError, match=r"no definition of shield_msgs/msg/Intervention.*types\.definitions"
    ):
        read_bag_episodes(truth.path, tm)
    (tmp_path / "Intervention.msg").write_text(bf.INTERVENTION_MSG)
    with_defs = dataclasses.replace(
        tm,
        types=dataclasses.replace(
            tm.types, definitions={"shield_msgs/msg/Intervention": str(tmp_path / "Intervention.msg")}
        ),
    )
    episodes, _ = read_bag_episodes(truth.path, with_defs)
    assert [be.episode.source_counts()["correction"] for be in episodes] == [10, 6]


def test_success_and_reward_labels(bags, read, example):
    truth = bags["mcap"]
    first, second = (be.episode for be in read["mcap"][0])
    assert first.success and first.meta["success_source"] == "topic"
    assert first.terminated[-1] and not first.truncated[-1] and first.reward[-1] == 1.0
    assert (
        not second.success and second.truncated[-1] and not second.terminated[-1] and second.reward[-1] == 0.0
    )
    assert not first.terminated[:-1].any() and not first.reward[:-1].any()
    dense = _map(example, success=None, reward=RewardSpec(topic="/task/reward"))
    for be in read_bag_episodes(truth.path, dense)[0]:
        ep = be.episode
        held = [truth.held("/task/reward", int(t)) for t in ep.t_ns[1:]]
        np.testing.assert_array_equal(ep.reward, truth.streams["/task/reward"].values[held])
        assert ep.meta["success_source"] == "reward"
    assert [be.episode.success for be in read_bag_episodes(truth.path, dense)[0]] == [True, False]


# --------------------------------------------------------------------------------------------- images
def test_images_are_decoded_at_the_state_ticks(bags, example):
    truth = bags["ros1"]
    cams = (
        *example.images,
        dataclasses.replace(example.images[0], name="scene", topic="/scene_camera/image_raw"),
    )
    episodes, report = read_bag_episodes(truth.path, dataclasses.replace(example, images=cams))
    assert report.streams["image:scene"].msgtype == "sensor_msgs/msg/Image"
    for be in episodes:
        ep = be.episode
        wrist, scene = be.images["wrist"], be.images["scene"]
        assert wrist.shape == (ep.num_steps + 1, 16, 16, 3) and wrist.dtype == np.uint8
        assert scene.shape == (ep.num_steps + 1, bf.SCENE_H, bf.SCENE_W, 3)
        for k, tick in enumerate(ep.t_ns):
            np.testing.assert_array_equal(
                wrist[k], bf.wrist_frame(truth.held("/wrist_camera/image_raw/compressed", int(tick)))
            )
            np.testing.assert_array_equal(
                scene[k], bf.scene_frame(truth.held("/scene_camera/image_raw", int(tick)))
            )
        assert ep.meta["images"]["wrist"]["shape"] == [16, 16, 3]


# ------------------------------------------------------------------------------------------ boundaries
def test_gap_and_whole_boundaries(tmp_path, example):
    truth = bf.write_bag("mcap", tmp_path / "gappy", pose_off=((3.6, 4.4),))
    gap = _map(example, boundary=dataclasses.replace(example.boundary, mode="gap", topic=None, gap_s=0.2))
    episodes, report = read_bag_episodes(truth.path, gap)
    t = truth.streams["/ur5e/tcp_pose"].t
    # without markers an episode starts once every mapped stream has published (the camera, at 13 ms)
    ready = max(
        int(truth.streams[topic].t[0])
        for topic in (
            "/ur5e/tcp_pose",
            "/ur5e/tcp_twist",
            "/ft_sensor/wrench",
            "/teleop/cmd_vel",
            "/wrist_camera/image_raw/compressed",
        )
    )
    before = t[(t >= ready) & (t < bf.T_BAG_NS + 4 * bf.NS)]
    after = t[t > bf.T_BAG_NS + 4 * bf.NS]
    want = [
        (int(before[-1]) - int(before[0])) * FPS // bf.NS,
        (int(after[-1]) - int(after[0])) * FPS // bf.NS,
    ]
    assert [be.episode.num_steps for be in episodes] == want
    assert episodes[0].episode.t_ns[0] == before[0] and episodes[1].episode.t_ns[0] == after[0]
    assert [e.ended_by for e in report.episodes] == ["gap", "bag_end"]
    whole = _map(example, boundary=dataclasses.replace(example.boundary, mode="whole", topic=None))
    with pytest.raises(StaleStreamError, match="pose topic '/ur5e/tcp_pose' is stale"):
        read_bag_episodes(truth.path, whole)  # the pose pauses for 0.8 s
    (only,), report = read_bag_episodes(truth.path, whole, on_stale="hold")
    assert only.episode.num_steps == (int(t[-1]) - int(before[0])) * FPS // bf.NS
    assert report.streams["pose"].stale_ticks == 14


def test_short_episodes_are_dropped_and_reported(bags, example):
    tm = _map(example, boundary={"min_duration_s": 2.995})
    with pytest.raises(NoMessagesError, match="no episode could be read.*min_duration_s"):
        read_bag_episodes(bags["mcap"].path, tm)


# ------------------------------------------------------------------------------------------ the report
def test_alignment_report_measures_every_stream(read):
    _, report = read["mcap"]
    rates = {r: s.rate_hz for r, s in report.streams.items()}
    assert rates["pose"] == pytest.approx(100, rel=1e-3) and rates["wrench"] == pytest.approx(500, rel=1e-3)
    assert rates["action"] == pytest.approx(20, rel=1e-3) and rates["image:wrist"] == pytest.approx(
        30, rel=1e-2
    )
    assert report.streams["pose"].ticks == 120 and report.streams["action"].ticks == 118
    assert report.streams["pose"].max_staleness_s == 0.0  # ticks start on a pose stamp, 100 Hz divides 20 Hz
    assert 0 < report.streams["action"].max_staleness_s < 0.05
    assert report.streams["wrench"].messages == 4000
    text = str(report)
    for needle in ("/ft_sensor/wrench", "500.0", "average", "header", "geometry_msgs/WrenchStamped", "stop"):
        assert needle in text
    assert [e.steps for e in report.kept] == [59, 59] and not report.dropped


def test_a_long_500hz_bag_reads_fast(tmp_path, example):
    truth = bf.write_bag("mcap", tmp_path / "long", duration_s=120.0, light=True, episodes_s=((1.0, 119.0),))
    tm = _map(example, velocity=None, correction=None, success=None, images=())
    start = time.perf_counter()
    (be,), report = read_bag_episodes(truth.path, tm)
    elapsed = time.perf_counter() - start
    assert report.streams["wrench"].messages == 60_000 and be.episode.num_steps == 2359
    ep = be.episode
    assert ep.meta["velocity_source"] == "pose_difference"
    s = np.array([rel_s(int(t)) for t in ep.t_ns])
    R0 = rotation(s[0])
    want = bf.linear_velocity(s - 0.025) @ R0  # a backward difference is the velocity half a period back
    np.testing.assert_allclose(ep.velocity[1:, :3], want[1:], atol=2e-5)
    assert elapsed < 10.0, f"reading 2 minutes of 500 Hz F/T took {elapsed:.1f} s"  # about 1 s unloaded


# ----------------------------------------------------------------------------------------------- errors
def test_missing_topic_lists_the_topics_of_the_bag(bags, example):
    with pytest.raises(MissingTopicError) as err:
        read_bag_episodes(bags["mcap"].path, _map(example, pose={"topic": "/ur5e/tcp_pos"}))
    msg = str(err.value)
    assert "pose topic '/ur5e/tcp_pos' is not in the bag" in msg and "did you mean /ur5e/tcp_pose" in msg
    for topic, msgtype in bf.TOPICS.items():
        assert topic in msg and msgtype in msg
    assert err.value.available["/ft_sensor/wrench"] == "geometry_msgs/msg/WrenchStamped"


def test_wrong_type_and_bad_field_paths_list_the_fields(bags, example):
    path = bags["mcap"].path
    with pytest.raises(TopicTypeError) as err:
        read_bag_episodes(path, _map(example, wrench={"topic": "/ur5e/tcp_pose"}))
    assert "wrench topic '/ur5e/tcp_pose' has type geometry_msgs/msg/PoseStamped" in str(err.value)
    assert "geometry_msgs/msg/WrenchStamped" in str(err.value) and "pose (geometry_msgs/msg/Pose)" in str(
        err.value
    )
    with pytest.raises(FieldPathError) as err:
        read_bag_episodes(path, _map(example, action={"fields": ("twist.linear.x", "twist.lin.y")}))
    assert "'twist' (geometry_msgs/msg/Twist) has no field 'lin'" in str(err.value)
    assert "linear (geometry_msgs/msg/Vector3), angular (geometry_msgs/msg/Vector3)" in str(err.value)
    with pytest.raises(FieldPathError, match=r"'twist.linear.x' is float64, not an array"):
        read_bag_episodes(path, _map(example, action={"fields": ("twist.linear.x[0]",)}))
    with pytest.raises(FieldPathError, match=r"these fields hold 3 values .* pose needs 7"):
        read_bag_episodes(path, _map(example, pose={"fields": ("pose.position",)}))
    with pytest.raises(FieldPathError, match=r"'header.frame_id' is string, not a number"):
        read_bag_episodes(path, _map(example, action={"fields": ("header",)}))


def test_field_paths_index_arrays(bags, example):
    truth = bags["mcap"]
    js = _map(
        example,
        action={
            "topic": "/joint_states",
            "fields": ("position[0]", "position[3]"),
            "names": ("j0", "j3"),
            "scale": 0.1,
        },
    )
    episodes, _ = read_bag_episodes(truth.path, js)
    ep = episodes[0].episode
    held = [truth.held("/joint_states", int(t)) for t in ep.t_ns[:-1]]
    np.testing.assert_allclose(
        ep.action, truth.streams["/joint_states"].values[held][:, [0, 3]] / 0.1, atol=1e-6
    )
    assert ep.meta["action_names"] == ["j0", "j3"]
    whole = _map(
        example, action={"topic": "/joint_states", "fields": ("position",), "names": None, "scale": 1.0}
    )
    ep = read_bag_episodes(truth.path, whole)[0][0].episode
    assert ep.meta["action_names"] == [f"position[{i}]" for i in range(6)]
    past = _map(
        example, action={"topic": "/joint_states", "fields": ("position[7]",), "names": None, "scale": 1.0}
    )
    with pytest.raises(
        FieldPathError, match=r"action field 'position\[7\]' of topic '/joint_states'.*IndexError"
    ):
        read_bag_episodes(truth.path, past)


def test_no_messages_in_an_episode(tmp_path, example):
    truth = bf.write_bag("mcap", tmp_path / "quiet", cmd_off=((4.0, 8.0),))
    with pytest.raises(NoMessagesError) as err:
        read_bag_episodes(truth.path, example)
    msg = str(err.value)
    assert re.search(
        r"action topic '/teleop/cmd_vel' has no messages in episode 1 \(4\.\d+ s to 7\.\d+ s\)", msg
    )
    assert re.search(r"it has 80 messages from 0\.00\d s to 3\.95\d s", msg)
    episodes, report = read_bag_episodes(truth.path, example, on_stale="drop_episode")
    assert len(episodes) == 1 and [e.index for e in report.dropped] == [1]
    assert "/teleop/cmd_vel" in report.dropped[0].dropped


def test_stale_streams_raise_drop_or_hold(tmp_path, example):
    truth = bf.write_bag("mcap", tmp_path / "stale", cmd_off=((5.0, 6.0),))
    with pytest.raises(StaleStreamError) as err:
        read_bag_episodes(truth.path, example)
    msg = str(err.value)
    assert "action topic '/teleop/cmd_vel' is stale at tick" in msg and "episode 1" in msg
    assert "staleness_s is 0.1 s" in msg and "20.0 Hz" in msg
    episodes, report = read_bag_episodes(truth.path, example, on_stale="drop_episode")
    assert [be.episode.meta["episode_index"] for be in episodes] == [0]
    episodes, report = read_bag_episodes(truth.path, example, on_stale="hold")
    # commands stop after 4.957 s and resume at 6.007 s: ticks 5.103 s .. 6.003 s are over 0.1 s old
    assert len(episodes) == 2 and report.streams["action"].stale_ticks == 19
    assert report.streams["action"].max_staleness_s == pytest.approx(6.003 - 4.957, abs=1e-9)
    episodes, _ = read_bag_episodes(truth.path, example, staleness_s=1.5)
    assert len(episodes) == 2


def test_unreadable_paths_say_what_is_there(tmp_path, example):
    with pytest.raises(BagReadError, match="no such file or directory"):
        read_bag_episodes(tmp_path / "nope.bag", example)
    (tmp_path / "real.bag").write_bytes(b"")
    with pytest.raises(BagReadError, match=r"bags in .*: real\.bag"):
        read_bag_episodes(tmp_path / "nope.bag", example)
    (tmp_path / "garbage.bag").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(BagReadError, match="cannot read the bag"):
        read_bag_episodes(tmp_path / "garbage.bag", example)
    (tmp_path / "dir").mkdir()
    (tmp_path / "dir" / "notes.txt").write_text("hi")
    with pytest.raises(BagReadError, match="no metadata.yaml; it holds: notes.txt"):
        read_bag_episodes(tmp_path / "dir", example)
    with pytest.raises(BagReadError, match="not a bag: .txt suffix"):
        read_bag_episodes(tmp_path / "dir" / "notes.txt", example)
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: [")
    with pytest.raises(BagReadError, match="cannot read the bag"):
        read_bag_episodes(tmp_path / "broken", example)


def test_boundary_markers_that_start_nothing_list_the_values(bags, example):
    tm = _map(example, boundary={"start": ("begin",), "stop": ("end",)})
    with pytest.raises(BoundaryError) as err:
        read_bag_episodes(bags["mcap"].path, tm)
    assert "'/episode/event'" in str(err.value) and "'start' x2, 'stop' x2" in str(err.value)


def test_bare_mcap_file_and_split_ros1_paths(bags, example):
    (mcap,) = bags["mcap"].path.glob("*.mcap")
    totals: list[int] = []

    def progress(it, total):
        totals.append(total)
        return it

    episodes, report = read_bag_episodes(mcap, example, progress=progress)
    assert totals == [sum(s.messages for s in report.streams.values())]
    assert [be.episode.num_steps for be in episodes] == [59, 59] and report.storage == "ros2-mcap"
    episodes, _ = read_bag_episodes([bags["ros1"].path], example)
    assert len(episodes) == 2


def test_topic_map_errors_name_the_key(tmp_path):
    def load(text: str) -> TopicMap:
        p = tmp_path / "map.toml"
        p.write_text(text)
        return load_topic_map(p)

    base = '[pose]\ntopic = "/p"\n[action]\ntopic = "/a"\n'
    assert load(base).boundary.mode == "whole"
    with pytest.raises(
        TopicMapError, match=r"map\.toml: pose\.topc='/p': unknown key; \[pose\] has \['topic'"
    ):
        load('[pose]\ntopc = "/p"\n[action]\ntopic = "/a"\n')
    with pytest.raises(
        TopicMapError, match=r"wrench\.method='median': expected one of \['hold', 'nearest', "
    ):
        load(base + '[wrench]\ntopic = "/w"\nmethod = "median"\n')
    with pytest.raises(TopicMapError, match=r"pose=None: a \[pose\] section with a topic is required"):
        load('[action]\ntopic = "/a"\n')
    with pytest.raises(TopicMapError, match=r"action\.scale=\(1\.0, 2\.0\): has 2 values but names has 3"):
        load('[pose]\ntopic = "/p"\n[action]\ntopic = "/a"\nnames = ["a", "b", "c"]\nscale = [1.0, 2.0]\n')
    with pytest.raises(TopicMapError, match=r"images\[0\]\.topic"):
        load(base + '[[images]]\nname = "wrist"\n')
    with pytest.raises(TopicMapError, match=r"boundary\.topic=None"):
        load(base + '[boundary]\nmode = "topic"\n')
    with pytest.raises(TopicMapError, match="not valid TOML"):
        load("[pose\n")
    with pytest.raises(TopicMapError, match="cannot read the topic map"):
        load_topic_map(tmp_path / "missing.toml")
    with pytest.raises(TopicMapError, match=r"default_source='robot': unknown action source"):
        load('default_source = "robot"\n' + base)
    assert issubclass(TopicMapError, ShieldDataError) and issubclass(TopicMapError, ValueError)


# -------------------------------------------------------------------------------------------- outputs
def test_bag_to_logs_round_trips_through_the_episode_reader(bags, read, example, tmp_path):
    from shield_data.logs import list_episode_logs, read_episode

    reports = []
    paths = bag_to_logs(bags["sqlite3"].path, example, tmp_path / "logs", on_report=reports.append)
    assert [p.name for p in paths] == ["session_sqlite3_ep000.mcap", "session_sqlite3_ep001.mcap"]
    assert list_episode_logs(tmp_path / "logs") == paths and len(reports) == 1
    for p, be in zip(paths, read["sqlite3"][0]):
        want, got = be.episode, read_episode(p)
        for name in (
            "t_ns",
            "pose_abs",
            "velocity",
            "wrench",
            "action",
            "source",
            "reward",
            "terminated",
            "truncated",
        ):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
        np.testing.assert_allclose(got.pose_rel, want.pose_rel, atol=1e-12)
        assert {k: got.meta[k] for k in want.meta} == want.meta
        assert got.success == want.success
    with pytest.raises(LogExistsError):
        bag_to_logs(bags["sqlite3"].path, example, tmp_path / "logs")


def test_convert_bag_writes_a_lerobot_dataset(bags, example, tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from shield_data.converters.lerobot_writer import read_sidecar

    truth = bags["ros1"]
    root = tmp_path / "real"
    reports = []
    rep = convert_bag(
        truth.path, example, repo_id="local/real", root=root, image_mode="image", on_report=reports.append
    )
    assert rep.episodes == 2 and rep.frames == 118 and rep.successes == 1 and not rep.skipped
    assert len(reports) == 1 and reports[0].kept
    ds = LeRobotDataset("local/real", root=root)
    assert ds.meta.total_frames == len(ds) == 118 and ds.meta.total_episodes == 2 and ds.meta.fps == FPS
    frame = ds[20]
    assert int(frame[schema.ACTION_SOURCE]) == ActionSource.CORRECTION and bool(frame[schema.IS_INTERVENTION])
    ep0 = read_bag_episodes(truth.path, example)[0][0].episode
    np.testing.assert_allclose(frame[schema.OBS_STATE].numpy(), ep0.state()[20], rtol=1e-6)
    img = frame[f"{schema.OBS_IMAGES}.wrist"].numpy()  # (3, H, W) float in [0, 1]
    want = bf.wrist_frame(truth.held("/wrist_camera/image_raw/compressed", int(ep0.t_ns[20])))
    np.testing.assert_array_equal(np.round(img.transpose(1, 2, 0) * 255).astype(np.uint8), want)
    side = read_sidecar(root)
    assert [row["source_episode"] for row in side] == [0, 1]
    assert side[0]["source_sha256"] == hashlib.sha256(truth.path.read_bytes()).hexdigest()
    with pytest.raises(ShieldDataError, match="no episodes to write: .*duplicate"):
        convert_bag(truth.path, example, repo_id="local/real", root=root, append=True, image_mode="image")
