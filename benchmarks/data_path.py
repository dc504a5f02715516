"""Data-path speed: MCAP write/read, MCAP -> LeRobot conversion against lerobot's writer alone, bag import,
and bulk replay loading against lerobot's own ReplayBuffer.from_lerobot_dataset.

``mcap_write_mcap_ros2_encoder_msgs_per_s`` writes the same messages through mcap-ros2-support's own writer
and generic CDR encoder (``mcap_ros2.writer.Writer``), the alternative to our precompiled packer
(``shield_data/logs/cdr.py``): the packer stays only while it is measurably faster.

Every ratio compares two runs in this process on the same data. Prints ``name: value`` lines and ends
with the headline ``ratio: R`` (bulk replay loading speed-up over lerobot's ReplayBuffer; target >= 100).

The size sweep (``replay_<size>_*``, ``--sizes``, default 7k, 80k and 3.6M transitions: the paper's 50 hours
at 20 Hz) loads each size in a fresh process and reports the load from disk (opening the dataset
included, and its peak memory), the time ``LeRobotDataset`` takes to open it, the bulk load of the open
dataset, lerobot's ``ReplayBuffer.from_lerobot_dataset`` on the same open dataset (at the largest size timed
on a sample of its episodes and extrapolated by transitions), their ratio (target >= 100 at every size) and
the process's peak memory (target: 3.6M loaded from disk in < 60 s within 4 GB).
The 7k set is the collected one (150 spiral episodes); 80k is made by lerobot's own ``aggregate_datasets``
from copies of it and 3.6M from copies of the 80k one, cached in ``~/.cache/shield-data/bench`` (or
``$SHIELD_BENCH_CACHE``); the 3.6M one is skipped, with a line that says so, when the disk has too little room.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

SIZES = {"7k": 7_000, "80k": 80_000, "3.6M": 3_600_000}
BIG_DATASET_FREE_BYTES = 4 << 30
"""Disk the 3.6M dataset needs where it is cached (its parquet files, with room to spare)."""
LEROBOT_SAMPLE = 100_000
"""At most this many transitions go through lerobot's ReplayBuffer; a larger size is extrapolated from them."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--sizes", default=",".join(SIZES), help=f"comma-separated subset of {', '.join(SIZES)}"
                                                             f" ('' skips the sweep)")
    ap.add_argument("--measure", nargs=2, metavar=("ROOT", "LEROBOT_EPISODES"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.measure:  # the sweep's child process: one size, its own peak memory
        print(json.dumps(_measure(pathlib.Path(a.measure[0]), int(a.measure[1]))))
        return
    sizes = [x for x in a.sizes.split(",") if x]
    unknown = set(sizes) - set(SIZES)
    if unknown:
        raise SystemExit(f"--sizes: unknown {sorted(unknown)}; known: {', '.join(SIZES)}")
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
    del rt, rb, lds
    _sweep(sizes, tmp / "ours")
    print(f"ratio: {t_lerobot / t_bulk:.1f}")


def _frames(root: pathlib.Path) -> int:
    return int(json.loads((root / "meta" / "info.json").read_text())["total_frames"])


def _episodes(root: pathlib.Path) -> int:
    return int(json.loads((root / "meta" / "info.json").read_text())["total_episodes"])


def _sweep(sizes: list[str], base: pathlib.Path) -> None:
    """The size sweep: find (or build) each size's dataset, then load it in a fresh process."""
    prev = base
    largest = max(list(SIZES).index(s) for s in sizes) if sizes else -1
    for size, want in list(SIZES.items())[:largest + 1]:  # increasing: each set is made of copies of the one before
        root = base if _frames(base) >= 0.9 * want else _big_dataset(prev, want, size)
        if root is None:
            return
        prev = root
        if size not in sizes:
            continue
        n = _frames(root)
        sample = _episodes(root)
        if n > LEROBOT_SAMPLE:  # lerobot on the first episodes only, extrapolated by transitions
            sample = max(1, int(_episodes(root) * LEROBOT_SAMPLE / n))
        out = subprocess.run([sys.executable, __file__, "--measure", str(root), str(sample)], check=True,
                             capture_output=True, text=True).stdout
        m = json.loads(out.strip().splitlines()[-1])
        t_lerobot = m["t_lerobot_s"] * m["transitions"] / m["lerobot_transitions"]
        print(f"replay_{size}_transitions: {m['transitions']}")
        print(f"replay_{size}_load_from_disk_s: {m['t_disk_s']:.2f}")
        print(f"replay_{size}_load_from_disk_peak_rss_mb: {m['peak_rss_disk_mb']:.0f}  # the process after that load "
              f"alone, interpreter and imports included")
        print(f"replay_{size}_lerobot_dataset_open_s: {m['t_lerobot_open_s']:.1f}  # LeRobotDataset(root) for the "
              f"loads below: converts the parquet files into the datasets cache unless they are there already")
        print(f"replay_{size}_bulk_load_s: {m['t_bulk_s']:.3f}")
        extrapolated = m["lerobot_transitions"] < m["transitions"]
        note = (f"  # extrapolated from {m['lerobot_transitions']} transitions ({m['t_lerobot_s']:.1f} s)"
                if extrapolated else "")
        print(f"replay_{size}_lerobot_replaybuffer_s: {t_lerobot:.1f}{note}")
        print(f"replay_{size}_ratio: {t_lerobot / m['t_bulk_s']:.1f}")
        print(f"replay_{size}_peak_rss_mb: {m['peak_rss_mb']:.0f}  # the loading process after both loads and "
              f"LeRobotDataset's open, interpreter and imports included ({m['imports_rss_mb']:.0f} MB before loading)")


def _cache_dir() -> pathlib.Path:
    return pathlib.Path(os.environ.get("SHIELD_BENCH_CACHE") or pathlib.Path.home() / ".cache" / "shield-data"
                        / "bench")


def _big_dataset(base: pathlib.Path, want: int, size: str) -> pathlib.Path | None:
    """``want`` transitions or more: copies of ``base`` aggregated by lerobot, with the sidecar tiled to match
    (episode indices shifted); cached by the base's size. None (and a line saying so) if the disk is short.
    The copies repeat the same episodes: a load's time and memory depend on the sizes, not on the values."""
    from lerobot.datasets.aggregate import aggregate_datasets

    from shield_data import schema
    from shield_data.datasets.format import read_sidecar, write_sidecar

    n_base = _frames(base)
    copies = math.ceil(want / n_base)
    cache = _cache_dir()
    root = cache / f"replay-{size}-{copies}x{n_base}"
    if (root / schema.SHIELD_EPISODES_FILE).is_file():
        return root
    cache.mkdir(parents=True, exist_ok=True)
    free = shutil.disk_usage(cache).free
    if free < BIG_DATASET_FREE_BYTES:
        print(f"replay_{size}: skipped  # needs {BIG_DATASET_FREE_BYTES >> 30} GB free in {cache}, "
              f"has {free / (1 << 30):.1f} GB")
        return None
    shutil.rmtree(root, ignore_errors=True)  # a cut build
    t0 = time.perf_counter()
    aggregate_datasets(["local/base"] * copies, f"local/replay-{size}", roots=[base] * copies, aggr_root=root)
    rows, per = [], _episodes(base)
    side = read_sidecar(base)
    for c in range(copies):
        rows += [{**r, "episode_index": int(r["episode_index"]) + c * per} for r in side]
    write_sidecar(root, rows)
    print(f"replay_{size}_build_s: {time.perf_counter() - t0:.1f}  # {copies} copies of a {n_base}-transition set "
          f"by lerobot's aggregate_datasets, cached in {root}")
    return root


def _rss_mb() -> float:
    """Peak resident memory of this process so far, in MB.

    Linux's ``VmHWM`` belongs to the address space, which ``exec`` replaces; ``ru_maxrss`` is kept across
    ``exec``, so in the sweep's child it would report the (larger) parent that forked it."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024  # kB
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _measure(root: pathlib.Path, lerobot_episodes: int) -> dict:
    """In a fresh process: our load from disk, our bulk load and lerobot's ReplayBuffer (on the first
    ``lerobot_episodes`` episodes) of the same open dataset, and the peak memory of our loads."""
    import datasets as hf_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.rl.buffer import ReplayBuffer

    from shield_data import schema
    from shield_data.datasets import load_replay

    hf_datasets.disable_progress_bars()
    imports = _rss_mb()
    t0 = time.perf_counter()
    rt = load_replay("local/x", root)
    t_disk = time.perf_counter() - t0
    peak_disk = _rss_mb()
    n = len(rt)
    del rt
    t0 = time.perf_counter()
    lds = LeRobotDataset("local/x", root=root)
    t_open = time.perf_counter() - t0
    t0 = time.perf_counter()
    rt = load_replay("local/x", root, dataset=lds)
    t_bulk = time.perf_counter() - t0
    peak = _rss_mb()
    del rt
    if lerobot_episodes < lds.meta.total_episodes:
        lds = LeRobotDataset("local/x", root=root, episodes=list(range(lerobot_episodes)))
    t0 = time.perf_counter()
    rb = ReplayBuffer.from_lerobot_dataset(lds, device="cpu", state_keys=[schema.OBS_STATE], use_drq=False)
    t_lerobot = time.perf_counter() - t0
    return {"transitions": n, "t_disk_s": t_disk, "t_lerobot_open_s": t_open, "t_bulk_s": t_bulk,
            "t_lerobot_s": t_lerobot, "lerobot_transitions": len(rb), "peak_rss_disk_mb": peak_disk,
            "peak_rss_mb": peak, "imports_rss_mb": imports}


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
