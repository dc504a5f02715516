"""Episode sinks: the in-memory buffer builds what the log reader builds, the fan-out feeds both."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from log_factory import make_data

from shield_data import schema as S
from shield_data.errors import LogError
from shield_data.logs import EpisodeBuffer, EpisodeSink, EpisodeWriter, FanOutSink, read_episode
from shield_data.schema import ActionSource

META = {"task": "peg", "seed": 7, "control_hz": 20, "action_names": S.ACTION_NAMES_XYZRZ}


def feed(sink: EpisodeSink, d: dict[str, np.ndarray], *, images: np.ndarray | None = None) -> None:
    T = len(d["action"])

    def state(j: int) -> None:
        sink.write_state(d["t_ns"][j], d["pose_rel"][j], d["pose_abs"][j], d["velocity"][j], d["wrench"][j])
        if images is not None:
            sink.write_image(d["t_ns"][j], images[j])

    state(0)
    for k in range(T):
        src = ActionSource(d["source"][k])
        sink.write_step(d["t_ns"][k], d["action"][k], S.ACTION_NAMES_XYZRZ, d["cmd"][k], src)
        sink.write_label(d["t_ns"][k + 1], d["reward"][k], d["terminated"][k], d["truncated"][k])
        state(k + 1)
    sink.finish({"success": True, "steps": T})


def test_writer_and_buffer_are_sinks(tmp_path: Path) -> None:
    with EpisodeWriter(tmp_path / "e.mcap", meta_start={}) as writer:
        assert isinstance(writer, EpisodeSink)
    assert isinstance(EpisodeBuffer(meta_start={}), EpisodeSink)
    assert isinstance(FanOutSink(), EpisodeSink)


def test_the_buffer_builds_what_the_reader_builds(tmp_path: Path) -> None:
    d = make_data(30)
    imgs = np.random.default_rng(0).integers(0, 256, (31, 8, 10, 3), dtype=np.uint8)
    buffer = EpisodeBuffer(meta_start=META)
    with EpisodeWriter(tmp_path / "e.mcap", meta_start=META) as writer:
        feed(FanOutSink(writer, buffer), d, images=imgs)
    mem, disk = buffer.episode, read_episode(tmp_path / "e.mcap")
    assert mem is not None and mem.complete and disk.complete
    assert {**mem.meta, "log_format_version": S.LOG_FORMAT_VERSION} == disk.meta
    for f in ("t_ns", "pose_abs", "velocity", "wrench", "action", "source", "reward", "terminated", "truncated"):
        a, b = getattr(mem, f), getattr(disk, f)
        assert a.dtype == b.dtype and a.shape == b.shape, f
        np.testing.assert_array_equal(a, b, err_msg=f)
    # the log stores the relative rotation as a quaternion: equal to rounding
    np.testing.assert_array_equal(mem.pose_rel, d["pose_rel"])
    np.testing.assert_allclose(disk.pose_rel, mem.pose_rel, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(mem.images["wrist"], disk.images["wrist"])


def test_the_buffer_validates_like_the_reader() -> None:
    d = make_data(5)
    buffer = EpisodeBuffer(meta_start={**META, "action_names": ["a", "b"]}, where="episode 3")
    with pytest.raises(LogError, match=r"episode 3: metadata action_names=\['a', 'b'\] has 2 names"):
        feed(buffer, d)
    buffer = EpisodeBuffer(meta_start=META)
    buffer.write_state(0, np.zeros(6), [0, 0, 0, 1, 0, 0, 0], np.zeros(6), np.zeros(6))
    buffer.write_step(0, np.zeros(4), S.ACTION_NAMES_XYZRZ, np.zeros(6), "agent")
    with pytest.raises(LogError, match="rows"):  # a half step: labels and next state missing
        buffer.finish({})
    with pytest.raises(ValueError, match="pose_rel6 must have shape"):
        EpisodeBuffer(meta_start={}).write_state(0, np.zeros(5), np.zeros(7), np.zeros(6), np.zeros(6))


def test_the_buffer_copies_what_it_is_given() -> None:
    buffer = EpisodeBuffer(meta_start={})
    state = np.zeros(6)
    buffer.write_state(0, state, np.zeros(7), state, state)
    state[:] = 1.0  # the caller reuses its array
    buffer.finish({})
    assert buffer.episode is not None and not buffer.episode.pose_rel.any()


def test_an_aborted_episode_builds_nothing_and_fan_out_finishes_every_sink(tmp_path: Path) -> None:
    buffer = EpisodeBuffer(meta_start={})
    path = tmp_path / "e.mcap"
    with pytest.raises(RuntimeError, match="boom"), FanOutSink(EpisodeWriter(path, meta_start={}), buffer) as sink:
        sink.write_state(0, np.zeros(6), [0, 0, 0, 1, 0, 0, 0], np.zeros(6), np.zeros(6))
        raise RuntimeError("boom")
    assert buffer.finished and buffer.episode is None
    ep = read_episode(path)
    assert ep.meta["aborted"] is True and ep.meta["error"] == "RuntimeError: boom"

    class Broken:
        def finish(self, meta_end=None) -> None:
            raise OSError("disk full")

    second = EpisodeBuffer(meta_start={})
    with pytest.raises(OSError, match="disk full"):
        FanOutSink(Broken(), second).finish({"aborted": True})  # type: ignore[arg-type]
    assert second.finished
    with pytest.raises(LogError, match="finished"):
        second.write_label(0, 0.0, False, False)


def test_a_timed_sink_passes_everything_through_and_sums_its_cpu_seconds(tmp_path: Path) -> None:
    """The timed writer's log is the writer's; its seconds are the writes' CPU time, not the caller's."""
    import time

    from shield_data.logs import TimedSink

    d = make_data(30)
    timed = TimedSink(EpisodeWriter(tmp_path / "timed.mcap", meta_start=META), cpu_s=0.5)
    assert isinstance(timed, EpisodeSink)
    t = time.process_time()
    feed(timed, d)
    spent = time.process_time() - t
    with EpisodeWriter(tmp_path / "plain.mcap", meta_start=META) as plain:
        feed(plain, d)
    a, b = read_episode(tmp_path / "timed.mcap"), read_episode(tmp_path / "plain.mcap")
    assert a.meta == b.meta and np.array_equal(a.action, b.action) and np.array_equal(a.wrench, b.wrench)
    assert 0.5 < timed.cpu_s <= 0.5 + spent + 1e-3

    class Busy(EpisodeBuffer):  # a sink whose steps burn CPU: the timer sees them
        def write_step(self, *a, **k) -> None:
            sum(range(200_000))
            super().write_step(*a, **k)

    busy, idle = TimedSink(Busy(meta_start=META)), TimedSink(EpisodeBuffer(meta_start=META))
    feed(busy, d)
    feed(idle, d)
    assert busy.cpu_s > idle.cpu_s + 30 * 1e-3 and busy.sink.episode is not None
