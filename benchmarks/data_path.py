"""Data-path speed: MCAP write/read, MCAP -> LeRobot conversion against lerobot's writer alone, bag import,
and bulk replay loading against lerobot's own ReplayBuffer.from_lerobot_dataset.

``mcap_write_mcap_ros2_encoder_msgs_per_s`` writes the same messages through mcap-ros2-support's own writer
and generic CDR encoder (``mcap_ros2.writer.Writer``), the alternative to our precompiled packer
(``shield_data/logs/cdr.py``): the packer stays only while it is measurably faster.

Every ratio compares two runs in this process on the same data. Prints ``name: value`` lines and ends
with the headline ``ratio: R`` (bulk replay loading speed-up over lerobot's ReplayBuffer; target >= 100).
"""

from __future__ import annotations

import pathlib
import tempfile
import time

import numpy as np


def main() -> None:
    import datasets as hf_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.rl.buffer import ReplayBuffer

    from shield_data import schema
    from shield_data.converters import convert_logs, dataset_features
    from shield_data.datasets import load_replay
    from shield_data.logs import list_episode_logs, read_episode
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy

    hf_datasets.disable_progress_bars()
    tmp = pathlib.Path(tempfile.mkdtemp(prefix="shield-bench-"))
    env = InsertionEnv("nist-usb")
    n_ep = 150
    logs = tmp / "logs"
    res = collect(env, make_scripted_policy("spiral", env.spec_task), episodes=n_ep, seed=0, out_dir=logs)
    paths = list_episode_logs(logs)

    # MCAP write: re-write the collected episodes from memory (no simulation in the timing)
    from shield_data.logs import EpisodeWriter

    eps = [read_episode(p) for p in paths]
    t0 = time.perf_counter()
    n_msgs = 0
    for i, ep in enumerate(eps):
        with EpisodeWriter(tmp / f"w{i}.mcap", meta_start=ep.meta) as w:
            for k in range(ep.num_steps + 1):
                w.write_state(int(ep.t_ns[k]), ep.pose_rel[k], ep.pose_abs[k], ep.velocity[k], ep.wrench[k])
                if k < ep.num_steps:
                    w.write_step(int(ep.t_ns[k]), ep.action[k], schema.ACTION_NAMES_XYZRZ, np.zeros(6),
                                 schema.ActionSource(int(ep.source[k])))
                    w.write_label(int(ep.t_ns[k + 1]), float(ep.reward[k]), bool(ep.terminated[k]),
                                  bool(ep.truncated[k]))
            w.finish({"success": ep.success})
        n_msgs += 4 * (ep.num_steps + 1) + 6 * ep.num_steps + 2
    t_write = time.perf_counter() - t0
    t0 = time.perf_counter()
    for p in paths:
        read_episode(p)
    t_read = time.perf_counter() - t0
    print(f"episodes: {n_ep}")
    print(f"control_steps: {sum(r.steps for r in res)}")
    print(f"mcap_messages: {n_msgs}")
    print(f"mcap_write_msgs_per_s: {n_msgs / t_write:.0f}")
    print(f"mcap_read_msgs_per_s: {n_msgs / t_read:.0f}")
    n_generic, t_generic = _mcap_ros2_write(eps, tmp / "generic")  # after the timings above: no interference
    print(f"mcap_write_mcap_ros2_encoder_msgs_per_s: {n_generic / t_generic:.0f}")

    # conversion vs lerobot's writer alone on pre-decoded arrays
    t0 = time.perf_counter()
    convert_logs(logs, repo_id="local/ours", root=tmp / "ours")
    t_ours = time.perf_counter() - t0
    t0 = time.perf_counter()
    ds = LeRobotDataset.create("local/bare", fps=20, features=dataset_features(schema.ACTION_NAMES_XYZRZ),
                               root=tmp / "bare", use_videos=False)
    for ep in eps:
        st = ep.state()
        done = ep.terminated | ep.truncated
        for k in range(ep.num_steps):
            ds.add_frame({schema.OBS_STATE: st[k], schema.ACTION: ep.action[k],
                          schema.REWARD: np.array([ep.reward[k]], np.float32),
                          schema.DONE: np.array([done[k]]), schema.TRUNCATED: np.array([ep.truncated[k]]),
                          schema.IS_INTERVENTION: np.array([ep.source[k] != 0]),
                          schema.ACTION_SOURCE: np.array([ep.source[k]], np.int64), "task": "t"})
        ds.save_episode()
    ds.finalize()
    t_bare = time.perf_counter() - t0
    print(f"convert_s: {t_ours:.3f}")
    print(f"lerobot_writer_alone_s: {t_bare:.3f}")
    print(f"convert_over_lerobot_writer: {t_ours / t_bare:.3f}")

    try:
        bag_fps = _bag_import(tmp)
        print(f"bag_import_frames_per_s: {bag_fps:.0f}")
    except ImportError as exc:  # the bag importer is optional in this benchmark
        print(f"bag_import_frames_per_s: nan  # {exc}")

    # bulk replay loading vs lerobot's ReplayBuffer.from_lerobot_dataset, both from the same open dataset
    t0 = time.perf_counter()
    rt = load_replay("local/ours", tmp / "ours")
    t_disk = time.perf_counter() - t0
    lds = LeRobotDataset("local/ours", root=tmp / "ours")
    t0 = time.perf_counter()
    rt = load_replay("local/ours", tmp / "ours", dataset=lds)
    t_bulk = time.perf_counter() - t0
    t0 = time.perf_counter()
    rb = ReplayBuffer.from_lerobot_dataset(lds, device="cpu", state_keys=[schema.OBS_STATE], use_drq=False)
    t_lerobot = time.perf_counter() - t0
    assert len(rb) == len(rt)
    print(f"replay_transitions: {len(rt)}")
    print(f"bulk_replay_from_disk_transitions_per_s: {len(rt) / t_disk:.0f}")
    print(f"bulk_replay_transitions_per_s: {len(rt) / t_bulk:.0f}")
    print(f"lerobot_replaybuffer_transitions_per_s: {len(rt) / t_lerobot:.0f}")
    print(f"ratio: {t_lerobot / t_bulk:.1f}")


def _mcap_ros2_write(eps: list, out: pathlib.Path) -> tuple[int, float]:
    """Messages written and seconds taken to write ``eps`` with mcap_ros2's writer and generic encoder:
    the same topics, schemas, chunking, compression and messages as :class:`EpisodeWriter` writes."""
    import json

    from mcap_ros2.writer import Writer as Ros2Writer

    from shield_data import schema as S
    from shield_data.geometry import rotvec_to_quat
    from shield_data.logs.messages import MSGDEFS, TOPIC_SCHEMAS

    out.mkdir()
    names = ",".join(S.ACTION_NAMES_XYZRZ)

    def header(t: int, frame: str) -> dict:
        return {"stamp": {"sec": t // 1_000_000_000, "nanosec": t % 1_000_000_000}, "frame_id": frame}

    def xyz(v) -> dict:
        return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}

    n = 0
    t0 = time.perf_counter()
    for i, ep in enumerate(eps):
        with open(out / f"g{i}.mcap", "wb") as fh:
            w = Ros2Writer(fh, chunk_size=256 * 1024)
            sch = {name: w.register_msgdef(name, text) for name, text in MSGDEFS.items()}
            ch = {topic: sch[name] for topic, name in TOPIC_SCHEMAS.items()}
            w.add_metadata(S.METADATA_START, {k: json.dumps(v) for k, v in ep.meta.items()})

            def put(topic: str, t: int, msg: dict, _w=w, _ch=ch) -> None:
                _w.write_message(topic, _ch[topic], msg, log_time=t, publish_time=t)

            put(S.TOPIC_EPISODE, int(ep.t_ns[0]), {"data": json.dumps({"event": "start"})})
            for k in range(ep.num_steps + 1):
                t = int(ep.t_ns[k])
                rel, ab = ep.pose_rel[k], ep.pose_abs[k]
                qw, qx, qy, qz = rotvec_to_quat(rel[3:])
                put(S.TOPIC_POSE_REL, t, {"header": header(t, S.FRAME_RESET), "pose": {
                    "position": xyz(rel), "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}})
                put(S.TOPIC_POSE, t, {"header": header(t, S.FRAME_BASE), "pose": {
                    "position": xyz(ab), "orientation": {"x": ab[4], "y": ab[5], "z": ab[6], "w": ab[3]}}})
                v, f = ep.velocity[k], ep.wrench[k]
                put(S.TOPIC_TWIST, t, {"header": header(t, S.FRAME_RESET),
                                       "twist": {"linear": xyz(v[:3]), "angular": xyz(v[3:])}})
                put(S.TOPIC_WRENCH, t, {"header": header(t, S.FRAME_FT),
                                        "wrench": {"force": xyz(f[:3]), "torque": xyz(f[3:])}})
                n += 4
                if k < ep.num_steps:
                    a = ep.action[k].tolist()
                    put(S.TOPIC_ACTION, t, {"layout": {"dim": [{"label": names, "size": len(a), "stride": len(a)}],
                                                       "data_offset": 0}, "data": a})
                    put(S.TOPIC_CMD_TWIST, t, {"header": header(t, S.FRAME_RESET),
                                               "twist": {"linear": xyz((0, 0, 0)), "angular": xyz((0, 0, 0))}})
                    put(S.TOPIC_SOURCE, t, {"data": S.ActionSource(int(ep.source[k])).label})
                    t1 = int(ep.t_ns[k + 1])
                    put(S.TOPIC_REWARD, t1, {"data": float(ep.reward[k])})
                    put(S.TOPIC_TERMINATED, t1, {"data": bool(ep.terminated[k])})
                    put(S.TOPIC_TRUNCATED, t1, {"data": bool(ep.truncated[k])})
                    n += 6
            put(S.TOPIC_EPISODE, int(ep.t_ns[-1]), {"data": json.dumps({"event": "end"})})
            w.add_metadata(S.METADATA_END, {"success": json.dumps(ep.success)})
            n += 2
            w.finish()
    return n, time.perf_counter() - t0


def _bag_import(tmp: pathlib.Path) -> float:
    """Frames/s of importing a 2-minute ROS 2 MCAP bag (100 Hz pose, 500 Hz F/T, 20 Hz commands)."""
    import dataclasses
    import sys

    sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests" / "converters"))
    import bag_factory  # type: ignore[import-not-found]

    from shield_data.converters.bags import load_topic_map, read_bag_episodes

    truth = bag_factory.write_bag("mcap", tmp / "bench_bag", duration_s=120.0, light=True,
                                  episodes_s=((1.0, 119.0),))
    example = pathlib.Path(__file__).resolve().parents[1] / "examples" / "topic_map_ur5e.toml"
    tm = dataclasses.replace(load_topic_map(example), velocity=None, correction=None, success=None, images=())
    t0 = time.perf_counter()
    episodes, _ = read_bag_episodes(truth.path, tm)
    dt = time.perf_counter() - t0
    return sum(e.episode.num_steps for e in episodes) / dt


if __name__ == "__main__":
    main()
