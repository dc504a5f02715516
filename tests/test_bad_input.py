"""A corpus of truncated, garbage, wrong-schema and empty inputs: each gets a typed one-line error at the
CLI (exit status 2, or 1 for ``check``'s findings), never a traceback and never a hang."""

from __future__ import annotations

import os
import pathlib
import signal
import subprocess
import sys

import pytest
from mcap.writer import Writer

from shield_data.cli import main
from shield_data.errors import LogError, ShieldDataError
from shield_data.logs import read_episode


@pytest.fixture(scope="module")
def corpus(tmp_path_factory, scripted_logs) -> dict[str, pathlib.Path]:
    d = tmp_path_factory.mktemp("corpus")
    good = scripted_logs.paths[0].read_bytes()
    files = {
        "empty.mcap": b"",
        "garbage.mcap": os.urandom(4096),
        "text.mcap": b"this is not an mcap file\n" * 20,
        "magic_only.mcap": good[:8],
        "truncated_header.mcap": good[:60],
        "truncated_half.mcap": good[: len(good) // 2],
        "empty.bag": b"",
        "garbage.bag": os.urandom(2048),
    }
    for name, data in files.items():
        (d / name).write_bytes(data)
    # a well-formed MCAP file with the wrong schema: none of our topics
    with open(d / "wrong_schema.mcap", "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("foo.Bar", "jsonschema", b"{}")
        cid = w.register_channel("/joint_states", "json", sid)
        for i in range(10):
            w.add_message(cid, log_time=i, publish_time=i, data=b"{}")
        w.finish()
    (d / "empty_dir").mkdir()
    (d / "bad_dataset" / "meta").mkdir(parents=True)
    (d / "bad_dataset" / "meta" / "info.json").write_text("{not json")
    (d / "ros2_bag").mkdir()
    (d / "ros2_bag" / "metadata.yaml").write_text("garbage: [")
    return {p.name: p for p in d.iterdir()}


def _cli(args: list[str], capsys) -> tuple[int, str]:
    signal.alarm(60)  # a hang fails the test instead of blocking the suite
    try:
        rc = main(args)
    finally:
        signal.alarm(0)
    err = capsys.readouterr().err.strip().splitlines()
    return rc, "\n".join(e for e in err if e.startswith("shield-data"))


LOGS = ["empty.mcap", "garbage.mcap", "text.mcap", "magic_only.mcap", "truncated_header.mcap",
        "wrong_schema.mcap"]


@pytest.mark.parametrize("name", LOGS)
def test_reader_raises_typed_error(corpus, name):
    with pytest.raises(LogError) as exc:
        read_episode(corpus[name])
    assert str(corpus[name]) in str(exc.value)


@pytest.mark.parametrize("name", LOGS)
def test_view_bad_log(corpus, name, tmp_path, capsys):
    rc, msg = _cli(["view", str(corpus[name]), "--save", str(tmp_path / "x.rrd")], capsys)
    assert rc == 2 and msg.count("\n") == 0 and name in msg
    assert not (tmp_path / "x.rrd").exists()


@pytest.mark.parametrize("name", LOGS + ["truncated_half.mcap"])
def test_check_bad_log(corpus, name, capsys):
    signal.alarm(60)
    try:
        rc = main(["check", str(corpus[name])])
    finally:
        signal.alarm(0)
    out = capsys.readouterr().out
    if name == "truncated_half.mcap":  # recoverable: readable prefix, reported as incomplete
        assert "incomplete" in out
    else:
        assert rc == 1 and "error" in out


def test_convert_dir_of_bad_logs(corpus, tmp_path, capsys):
    logs = tmp_path / "logs"
    logs.mkdir()
    for name in LOGS:
        (logs / name).write_bytes(corpus[name].read_bytes())
    rc, msg = _cli(["convert", str(logs), "--repo-id", "local/x", "--root", str(tmp_path / "ds")], capsys)
    # an unreadable log fails the conversion, naming the file, and nothing is written
    assert rc == 2 and msg.count("\n") == 0 and "empty.mcap" in msg
    assert not (tmp_path / "ds").exists() and not list(tmp_path.glob(".ds.partial-*"))


@pytest.mark.parametrize("name", ["empty_dir", "bad_dataset"])
def test_bad_dataset_dirs(corpus, name, tmp_path, capsys):
    rc, msg = _cli(["train", "--dataset", str(corpus[name]), "--out", str(tmp_path / "run")], capsys)
    assert rc == 2 and name in msg and msg.count("\n") == 0
    rc, msg = _cli(["view", str(corpus[name]), "--save", str(tmp_path / "x.rrd")], capsys)
    assert rc == 2 and msg.count("\n") == 0


@pytest.mark.parametrize("name", ["empty.bag", "garbage.bag", "ros2_bag"])
def test_bad_bags(corpus, name, tmp_path, capsys):
    tm = pathlib.Path(__file__).resolve().parents[1] / "examples" / "topic_map_ur5e.toml"
    rc, msg = _cli(["convert", str(corpus[name]), "--topic-map", str(tm), "--repo-id", "local/x",
                    "--root", str(tmp_path / "ds")], capsys)
    assert rc == 2 and name in msg and msg.count("\n") == 0
    rc, msg = _cli(["view", str(corpus[name]), "--topic-map", str(tm), "--save", str(tmp_path / "x.rrd")], capsys)
    assert rc == 2 and msg.count("\n") == 0


def test_no_traceback_in_a_real_process(corpus, tmp_path):
    sd = pathlib.Path(sys.executable).with_name("shield-data")
    p = subprocess.run([str(sd), "view", str(corpus["garbage.mcap"]), "--save", str(tmp_path / "x.rrd")],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr and "garbage.mcap" in p.stderr


def test_errors_are_shield_errors(corpus):
    from shield_data.converters.bags import read_bag_episodes

    tm = pathlib.Path(__file__).resolve().parents[1] / "examples" / "topic_map_ur5e.toml"
    with pytest.raises(ShieldDataError):
        read_bag_episodes(corpus["garbage.bag"], tm)
