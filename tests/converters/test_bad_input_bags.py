"""Bad bags and topic maps, one case per root cause: a typed one-line error naming the file, the field or
the value, raised at the reader or loader boundary, before any output is touched (real bags, rosbags)."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import shutil
import time
import tracemalloc

import bag_factory as bf
import pytest

from shield_data.converters.bags import (
    BagError,
    BagReadError,
    MissingTopicError,
    bag_to_logs,
    convert_bag,
    read_bag_episodes,
)
from shield_data.converters.bags.alignment import FPS_OVER_FASTEST, ticks
from shield_data.converters.bags.errors import LISTED_TOPICS, list_topics
from shield_data.converters.topic_map import MAX_FPS, TopicMapError, load_topic_map
from shield_data.errors import ConfigError, DatasetError, LogExistsError, ShieldDataError

EXAMPLE = pathlib.Path(__file__).resolve().parents[2] / "examples" / "topic_map_ur5e.toml"
BASE = '[pose]\ntopic = "/ur5e/tcp_pose"\n[action]\ntopic = "/teleop/cmd_vel"\n'


@pytest.fixture(scope="module")
def example():
    return load_topic_map(EXAMPLE)


@pytest.fixture(scope="module")
def light(tmp_path_factory) -> dict[str, pathlib.Path]:
    """Short light bags (pose 100 Hz, F/T 500 Hz, commands 20 Hz, markers) of each storage kind."""
    tmp = tmp_path_factory.mktemp("light")
    return {
        kind: bf.write_bag(
            kind,
            bf.bag_path(tmp, kind, f"light_{kind}"),
            light=True,
            duration_s=2.0,
            episodes_s=((0.2, 1.8),),
        ).path
        for kind in ("ros1", "sqlite3", "mcap")
    }


def _light_map(example):
    return dataclasses.replace(example, velocity=None, correction=None, success=None, reward=None, images=())


def _one_line(err: BaseException, *names: object) -> str:
    msg = str(err)
    assert "\n" not in msg, msg
    for name in names:
        assert str(name) in msg, (name, msg)
    return msg


def _write(tmp_path: pathlib.Path, text: str | bytes, name: str = "map.toml") -> pathlib.Path:
    p = tmp_path / name
    p.write_bytes(text.encode() if isinstance(text, str) else text)
    return p


# ------------------------------------------------------------------------------------------ topic maps
def test_a_topic_map_that_is_not_utf8_names_the_file(tmp_path):
    p = _write(tmp_path, BASE.encode() + b'task = "caf\xe9"\n')
    with pytest.raises(TopicMapError) as err:
        load_topic_map(p)
    msg = _one_line(err.value, p)
    assert "not UTF-8" in msg and "line 5" in msg


@pytest.mark.parametrize(
    "text",
    [
        BASE + "[pose]\n",
        "pose = [\n",
        BASE + "x = 1979-05-27T07:32:00+25:00\n",
        "\ufeff" + BASE,
        "a = " + "[" * 2000,
    ],
)
def test_any_toml_decoding_problem_names_the_file(tmp_path, text):
    p = _write(tmp_path, text)
    with pytest.raises(TopicMapError, match="not valid TOML") as err:
        load_topic_map(p)
    _one_line(err.value, p)


@pytest.mark.parametrize(
    ("extra", "field", "why"),
    [
        ("default_source = 1\n", "default_source=1", "must be a string, not an integer"),
        ("default_source = true\n", "default_source=True", "must be a string, not a boolean"),
        ("task = 3\n", "task=3", "must be a string"),
        ("assume_success = 1\n", "assume_success=1", "must be true or false"),
        ("[align]\nfps = '20'\n", "align.fps='20'", "must be a number, not a string"),
        ("[align]\nmethod = 1\n", "align.method=1", "must be a string"),
        ("[types]\nstore = 1\n", "types.store=1", "must be a string"),
        ("[types.definitions]\n'a/msg/B' = 1\n", "types.definitions=", "must be a table of strings"),
        ("[wrench]\ntopic = '/w'\nfields = 3\n", "wrench.fields=3", "list of field paths"),
        ("[wrench]\ntopic = '/w'\nfields = ['a', 1]\n", "wrench.fields=", "it holds a string and an integer"),
        ("[wrench]\ntopic = '/w'\nstamp = 0\n", "wrench.stamp=0", "must be a string"),
        (
            "[boundary]\nmode = 'topic'\ntopic = '/e'\nstart = 1.5\n",
            "boundary.start=1.5",
            "a string, boolean",
        ),
        ("[success]\ntopic = '/s'\ngrace_s = inf\n", "success.grace_s=inf", "finite"),
        ("[boundary]\nmin_duration_s = inf\n", "boundary.min_duration_s=inf", "finite"),
        (
            "[[images]]\nname = 'w'\ntopic = '/i'\nstaleness_s = 'x'\n",
            "images[0].staleness_s='x'",
            "a number",
        ),
    ],
)
def test_every_topic_map_key_has_its_type_checked(tmp_path, extra, field, why):
    # the map's own fields are never trusted by type: default_source = 1 used to pass as ActionSource(1)
    p = _write(
        tmp_path, BASE.replace("[pose]", extra + "[pose]", 1) if not extra.startswith("[") else BASE + extra
    )
    with pytest.raises(TopicMapError) as err:
        load_topic_map(p)
    msg = _one_line(err.value, p, field)
    assert why in msg


def test_the_types_check_keeps_what_maps_and_code_may_say(tmp_path, example):
    from shield_data.schema import ActionSource

    p = _write(
        tmp_path,
        BASE.replace("[pose]", 'default_source = "agent"\n[pose]', 1)
        + "fields = 'twist.linear, twist.angular'\n[boundary]\nmode = 'topic'\ntopic = '/e'\nstart = 'go'\n",
    )
    tm = load_topic_map(p)
    assert tm.default_source == ActionSource.AGENT and tm.action.fields == ("twist.linear", "twist.angular")
    assert tm.boundary.start == ("go",)
    assert (
        dataclasses.replace(example, default_source=ActionSource.AGENT).default_source == ActionSource.AGENT
    )


# ------------------------------------------------------------------------------------- control rates
def test_a_huge_fps_is_refused_in_the_map_and_as_an_argument(tmp_path, light, example):
    p = _write(tmp_path, BASE + "[align]\nfps = 1e6\n")
    with pytest.raises(TopicMapError, match=r"align\.fps=1000000\.0: must be at most") as err:
        load_topic_map(p)
    _one_line(err.value, p)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=r"fps=1000000\.0"):
        read_bag_episodes(light["mcap"], _light_map(example), fps=1e6)
    assert time.perf_counter() - t0 < 5.0


def test_fps_far_beyond_the_bags_streams_is_refused_before_ticks_are_allocated(light, example):
    tm = _light_map(example)  # fastest mapped stream: the 500 Hz F/T sensor
    fps = MAX_FPS  # under the absolute cap, far over FPS_OVER_FASTEST x 500 Hz
    assert fps > FPS_OVER_FASTEST * 500
    tracemalloc.start()
    try:
        with pytest.raises(BagError) as err:
            read_bag_episodes(light["sqlite3"], tm, fps=fps)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    msg = _one_line(err.value, light["sqlite3"], "fps=10000", "/ft_sensor/wrench")
    assert "fastest mapped stream" in msg
    assert peak < 200 * 2**20, f"peak {peak / 2**20:.0f} MiB"
    episodes, _ = read_bag_episodes(light["sqlite3"], tm, fps=FPS_OVER_FASTEST * 400)  # within the bound
    assert episodes[0].episode.num_steps > 1000


def test_the_tick_count_is_bounded_before_the_array_exists():
    with pytest.raises(ValueError, match="exceed"):
        ticks(0, 10**18, 1000.0)  # 10^12 ticks: counted, never allocated
    with pytest.raises(ValueError, match="exceed"):
        ticks(0, 10**18, 999.5)
    assert ticks(0, 10**9, 20.0).size == 21


# -------------------------------------------------------------------------------------- bag content
def test_a_missing_topic_is_one_line_with_the_first_topics_and_a_count(light, example):
    tm = dataclasses.replace(_light_map(example), pose=dataclasses.replace(example.pose, topic="/nope"))
    with pytest.raises(MissingTopicError) as err:
        read_bag_episodes(light["mcap"], tm)
    msg = _one_line(err.value, light["mcap"], "'/nope' is not in the bag", "/ur5e/tcp_pose")
    assert "geometry_msgs/msg/PoseStamped" in msg
    many = {f"/topic_{i:02d}": "std_msgs/msg/Bool" for i in range(LISTED_TOPICS + 14)}
    listed = list_topics(many, {t: 7 for t in many})
    assert (
        "\n" not in listed
        and listed.endswith("and 14 more")
        and "/topic_00 (std_msgs/msg/Bool, 7 msgs)" in listed
    )
    assert f"/topic_{LISTED_TOPICS:02d}" not in listed


def _bad_bags(tmp: pathlib.Path, good: dict[str, pathlib.Path]) -> dict[str, pathlib.Path]:
    out: dict[str, pathlib.Path] = {}
    ros1 = good["ros1"].read_bytes()
    for name, data in {
        "truncated.bag": ros1[: len(ros1) // 2],
        "header_only.bag": ros1[:13],
        "empty.bag": b"",
        "garbage.bag": os.urandom(2048),
    }.items():
        (tmp / name).write_bytes(data)
        out[name] = tmp / name
    (tmp / "empty_dir").mkdir()
    out["empty_dir"] = tmp / "empty_dir"

    def copy(kind: str, name: str) -> pathlib.Path:
        d = tmp / name
        shutil.copytree(good[kind], d)
        out[name] = d
        return d

    for f in copy("sqlite3", "missing_db3").glob("*.db3"):
        f.unlink()
    for f in copy("mcap", "missing_mcap").glob("*.mcap"):
        f.unlink()
    (copy("sqlite3", "bad_yaml") / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: [\n  x: 1\n"
    )
    (copy("sqlite3", "wrong_yaml") / "metadata.yaml").write_text("foo: 1\n")
    (copy("sqlite3", "binary_yaml") / "metadata.yaml").write_bytes(b"\xff\xfe\x00garbage")
    (copy("sqlite3", "empty_yaml") / "metadata.yaml").write_bytes(b"")
    db = next(copy("sqlite3", "truncated_db3").glob("*.db3"))
    db.write_bytes(db.read_bytes()[:3000])
    mc = next(copy("mcap", "truncated_mcap").glob("*.mcap"))
    mc.write_bytes(mc.read_bytes()[: mc.stat().st_size // 2])
    (tmp / "garbage.db3").write_bytes(os.urandom(3000))
    out["garbage.db3"] = tmp / "garbage.db3"
    return out


@pytest.fixture(scope="module")
def bad_bags(tmp_path_factory, light) -> dict[str, pathlib.Path]:
    return _bad_bags(tmp_path_factory.mktemp("bad_bags"), light)


BAD_BAGS = [
    "truncated.bag",
    "header_only.bag",
    "empty.bag",
    "garbage.bag",
    "empty_dir",
    "missing_db3",
    "missing_mcap",
    "bad_yaml",
    "wrong_yaml",
    "binary_yaml",
    "empty_yaml",
    "truncated_db3",
    "truncated_mcap",
    "garbage.db3",
]


@pytest.mark.parametrize("name", BAD_BAGS)
def test_rosbags_errors_are_wrapped_at_the_reader_boundary(bad_bags, example, name):
    with pytest.raises(BagReadError) as err:
        read_bag_episodes(bad_bags[name], _light_map(example))
    _one_line(err.value, bad_bags[name])


def test_a_bad_metadata_yaml_is_one_line_naming_the_bag(bad_bags, example):
    with pytest.raises(BagReadError) as err:
        read_bag_episodes(bad_bags["bad_yaml"], _light_map(example))
    msg = _one_line(err.value, bad_bags["bad_yaml"], "metadata.yaml")
    assert "; " in msg  # the YAML error's lines, folded


# ----------------------------------------------------------------------------------- outputs first
def test_convert_refuses_an_existing_dataset_before_reading_the_bag(bad_bags, light, example, tmp_path):
    root = tmp_path / "ds"
    root.mkdir()
    (root / "keep.txt").write_text("mine")
    reports = []
    for bag in (bad_bags["garbage.bag"], light["ros1"]):  # the garbage bag is never opened
        with pytest.raises(DatasetError, match="exists already") as err:
            convert_bag(bag, _light_map(example), repo_id="local/x", root=root, on_report=reports.append)
        _one_line(err.value, root)
    assert not reports and (root / "keep.txt").read_text() == "mine" and len(list(root.iterdir())) == 1
    with pytest.raises(DatasetError, match="cannot append"):
        convert_bag(bad_bags["garbage.bag"], _light_map(example), repo_id="local/x", root=root, append=True)


def test_import_bag_refuses_existing_logs_before_reading_the_bag(bad_bags, light, example, tmp_path):
    out = tmp_path / "logs"
    reports = []
    first = bag_to_logs(light["mcap"], _light_map(example), out, on_report=reports.append)
    assert [p.name for p in first] == ["light_mcap_ep000.mcap"] and len(reports) == 1
    before = first[0].read_bytes()
    with pytest.raises(LogExistsError) as err:
        bag_to_logs(light["mcap"], _light_map(example), out, on_report=reports.append)
    _one_line(err.value, first[0])
    assert len(reports) == 1 and first[0].read_bytes() == before  # refused before the bag was read
    # a bag of another name may go beside them; a file in the way of the directory is refused
    assert bag_to_logs(light["ros1"], _light_map(example), out)[0].name == "light_ros1_ep000.mcap"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(ShieldDataError, match="not a directory"):
        bag_to_logs(bad_bags["garbage.bag"], _light_map(example), blocker)
