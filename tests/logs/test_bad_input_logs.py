"""Malformed episode logs, built with the real mcap writer: each root cause is one typed, one-line LogError."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from log_factory import assert_prefix, make_data, write_episode
from mcap.reader import make_reader
from mcap.writer import Writer as McapWriter

from shield_data import schema as S
from shield_data.check import check_logs
from shield_data.errors import LogError
from shield_data.logs import IncompleteLogError, read_episode

T = 40


def _write(path: Path, *, start: dict | None = None, end: dict | None = None, chunk_size: int = 2048) -> Path:
    """A log of ``make_data(T)`` whose start metadata is updated by ``start`` and end metadata is ``end``."""
    from shield_data.logs import EpisodeWriter
    from shield_data.schema import ActionSource

    d = make_data(T)
    meta = {"task": "peg", "control_hz": 20, "action_names": S.ACTION_NAMES_XYZRZ, **(start or {})}
    with EpisodeWriter(path, meta_start=meta, chunk_size=chunk_size) as log:
        log.write_state(d["t_ns"][0], d["pose_rel"][0], d["pose_abs"][0], d["velocity"][0], d["wrench"][0])
        for k in range(T):
            src = ActionSource(d["source"][k])
            log.write_step(d["t_ns"][k], d["action"][k], S.ACTION_NAMES_XYZRZ, d["cmd"][k], src)
            log.write_label(d["t_ns"][k + 1], d["reward"][k], d["terminated"][k], d["truncated"][k])
            j = k + 1
            log.write_state(
                d["t_ns"][j], d["pose_rel"][j], d["pose_abs"][j], d["velocity"][j], d["wrench"][j]
            )
        log.finish({"success": True, "steps": T} if end is None else end)
    return path


def _assert_one_line(exc: BaseException, path: Path) -> None:
    text = str(exc)
    assert "\n" not in text and str(path) in text, text


def test_a_good_log_passes(tmp_path: Path) -> None:
    ep = read_episode(_write(tmp_path / "good.mcap"))
    assert ep.num_steps == T and ep.meta["control_hz"] == 20


# ------------------------------------------------------------------------------ metadata vs the messages
@pytest.mark.parametrize("names", [["vx", "vy"], ["vx", "vy", "vz", "wz", "extra"], []])
def test_action_names_that_disagree_with_the_actions(tmp_path: Path, names: list[str]) -> None:
    path = _write(tmp_path / "e.mcap", start={"action_names": names})
    why = r"metadata action_names=.* has \d+ names but the actions on /action have 4"
    with pytest.raises(LogError, match=why) as info:
        read_episode(path)
    _assert_one_line(info.value, path)


@pytest.mark.parametrize("names", ["vx,vy,vz,wz", [1, 2, 3, 4], ["vx", "", "vz", "wz"]])
def test_action_names_of_the_wrong_type(tmp_path: Path, names: object) -> None:
    path = _write(tmp_path / "e.mcap", start={"action_names": names})
    with pytest.raises(LogError, match="metadata action_names=.*list of non-empty names"):
        read_episode(path)


@pytest.mark.parametrize("steps", [T - 1, T + 1, 0, -1, "40", 40.0, True])
def test_a_steps_count_that_disagrees_with_the_messages(tmp_path: Path, steps: object) -> None:
    path = _write(tmp_path / "e.mcap", end={"success": True, "steps": steps})
    with pytest.raises(LogError, match=r"metadata steps=") as info:
        read_episode(path)
    _assert_one_line(info.value, path)


def test_steps_of_a_recovered_prefix_may_exceed_what_is_readable_but_not_fall_short(tmp_path: Path) -> None:
    """A footer-less log cut after its end metadata holds all its steps; one claiming fewer is refused."""
    for steps, ok in ((T, True), (T - 5, False)):
        path = _write(tmp_path / f"e{steps}.mcap", end={"success": True, "steps": steps})
        blob = path.read_bytes()
        cut = tmp_path / f"cut{steps}.mcap"
        cut.write_bytes(blob[: len(blob) - 200])  # summary and footer lost, the end metadata kept
        if ok:
            assert read_episode(cut, allow_incomplete=True).num_steps == T
        else:
            with pytest.raises(LogError, match="metadata steps=35 disagrees"):
                read_episode(cut, allow_incomplete=True)


@pytest.mark.parametrize("success", ["yes", "true", 1, 0.0, [True]])
def test_a_non_boolean_success(tmp_path: Path, success: object) -> None:
    path = _write(tmp_path / "e.mcap", end={"success": success, "steps": T})
    with pytest.raises(LogError, match=r"metadata success=.*must be true, false or null") as info:
        read_episode(path)
    _assert_one_line(info.value, path)


@pytest.mark.parametrize("hz", [0, -20, math.nan, math.inf, 1e9, "20", True, None])
def test_control_hz_zero_negative_nan_or_absurd(tmp_path: Path, hz: object) -> None:
    path = _write(tmp_path / "e.mcap", start={"control_hz": hz})
    with pytest.raises(LogError, match=r"metadata control_hz=.*must be a finite rate in \(0, 10000\] Hz") as info:
        read_episode(path)
    _assert_one_line(info.value, path)


@pytest.mark.parametrize(
    ("field", "value", "why"),
    [
        ("episode_index", -1, "non-negative integer"),
        ("episode_index", "3", "non-negative integer"),
        ("seed", 1.5, "integer"),
        ("task", 5, "string"),
        ("policy", ["scripted"], "string"),
        ("duration_s", math.nan, "finite non-negative number of seconds"),
        ("insertion_time_s", -1.0, "finite non-negative number of seconds"),
        ("physics_dt", 0, "finite positive number of seconds"),
        ("sim_fault", "no", "true, false or null"),
        ("aborted", 1, "true, false or null"),
        ("state_names", ["a", "b"], "list of the 18 state component names"),
        ("reset_pose", [0.0, "x", 0.0], "list of finite numbers"),
        ("socket_pose", [math.inf, 0, 0], "list of finite numbers"),
        ("clearance", "tight", "finite number"),
    ],
)
def test_other_metadata_fields_later_stages_read(tmp_path: Path, field: str, value: object, why: str) -> None:
    path = _write(tmp_path / "e.mcap", start={field: value})
    with pytest.raises(LogError, match=f"metadata {field}=.*{why}") as info:
        read_episode(path)
    _assert_one_line(info.value, path)


def test_metadata_another_tool_wrote_as_non_json(tmp_path: Path) -> None:
    """MCAP metadata is str -> str: a value that is not JSON is kept as the raw string, then validated."""
    src = _write(tmp_path / "src.mcap")
    dst = tmp_path / "raw.mcap"
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        writer = McapWriter(out)
        writer.start(profile="ros2")
        schema_ids = {s.id: writer.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()}
        channel_ids = {c.id: writer.register_channel(c.topic, c.message_encoding, schema_ids[c.schema_id])
                       for c in summary.channels.values()}
        for m in reader.iter_metadata():
            meta = dict(m.metadata)
            if m.name == S.METADATA_END:
                meta["success"] = "maybe"
            writer.add_metadata(m.name, meta)
        for _, channel, message in reader.iter_messages():
            writer.add_message(channel_ids[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    with pytest.raises(LogError, match="metadata success='maybe'"):
        read_episode(dst)


def test_check_reports_bad_metadata_as_an_unreadable_log(tmp_path: Path) -> None:
    _write(tmp_path / "e.mcap", start={"control_hz": 0})
    report = check_logs([tmp_path / "e.mcap"], str(tmp_path))
    assert [f.check for f in report.errors] == ["readable"]
    assert "control_hz=0" in report.errors[0].message


# ------------------------------------------------------------------------------------------ chunk CRCs
def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    """(start, length) of every chunk record in a complete log, from its chunk index."""
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    return sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)


def _flip(blob: bytes, at: int) -> bytes:
    return blob[:at] + bytes([blob[at] ^ 0x10]) + blob[at + 1:]


def test_a_bit_flip_inside_a_chunk_is_a_log_error(tmp_path: Path) -> None:
    path = _write(tmp_path / "e.mcap")
    spans = _chunk_spans(path)
    assert len(spans) >= 4
    start, length = spans[len(spans) // 2]
    blob = path.read_bytes()
    for i, at in enumerate(range(start + 40, start + length, max(1, (length - 40) // 12))):
        bad = tmp_path / f"flipped{i}.mcap"
        bad.write_bytes(_flip(blob, at))  # inside the chunk's compressed records
        with pytest.raises(LogError, match="corrupt MCAP file: .*(CRC|ZstdError)") as info:
            read_episode(bad)
        _assert_one_line(info.value, bad)
    report = check_logs([bad], str(tmp_path))
    assert report.errors and report.errors[0].check == "readable" and "corrupt" in report.errors[0].message


def test_chunk_crcs_are_checked_without_a_data_section_crc(tmp_path: Path) -> None:
    """Logs of other writers may carry only chunk CRCs (mcap's default): a flip that still decompresses is
    caught by the chunk CRC."""
    path = _write(tmp_path / "e.mcap")
    blob = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
    footer_at = len(blob) - 8 - 29
    summary_start = int.from_bytes(blob[footer_at + 9: footer_at + 17], "little")
    blob[summary_start - 4: summary_start] = b"\0\0\0\0"  # DataEnd.data_section_crc = 0: not computed
    caught = []
    start, length = sorted((c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes)[1]
    for i, at in enumerate(range(start + 40, start + length)):
        bad = tmp_path / "flipped.mcap"
        bad.write_bytes(_flip(bytes(blob), at))
        try:
            read_episode(bad)
        except LogError as exc:
            caught.append("CRC" in str(exc) or "crc" in str(exc))
        else:
            pytest.fail(f"a flip at byte {at} passed unnoticed")
        if sum(caught) >= 3 or i > 400:
            break
    assert sum(caught) >= 3, "no flip decompressed to wrong bytes: the chunk CRC path was not exercised"


def test_a_bit_flip_in_the_metadata_is_a_log_error(tmp_path: Path) -> None:
    """The chunk CRCs cover messages only; the data section CRC covers the metadata records too."""
    path = _write(tmp_path / "e.mcap")
    blob = path.read_bytes()
    at = blob.find(b'"peg"')
    assert at > 0
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(blob[: at + 1] + b"P" + blob[at + 2:])  # "peg" -> "Peg": still valid JSON
    with pytest.raises(LogError, match="data section fails its CRC check"):
        read_episode(bad)


def test_a_bit_flip_in_the_summary_is_a_log_error(tmp_path: Path) -> None:
    path = _write(tmp_path / "e.mcap")
    blob = path.read_bytes()
    footer_at = len(blob) - 8 - 29
    summary_start = int.from_bytes(blob[footer_at + 9: footer_at + 17], "little")
    for i, at in enumerate(range(summary_start, footer_at, max(1, (footer_at - summary_start) // 15))):
        bad = tmp_path / f"flipped{i}.mcap"
        bad.write_bytes(_flip(blob, at))  # chunk indexes, statistics, schemas of the summary
        with pytest.raises(LogError, match="summary fails its CRC check") as info:
            read_episode(bad)
        _assert_one_line(info.value, bad)


def test_a_corrupt_record_ends_the_recovered_prefix_of_a_footer_less_log(tmp_path: Path) -> None:
    path = _write(tmp_path / "e.mcap")
    spans = _chunk_spans(path)
    blob = path.read_bytes()
    cut = blob[: len(blob) - 300]  # killed before the footer: every chunk whole
    whole = tmp_path / "cut.mcap"
    whole.write_bytes(cut)
    n_whole = read_episode(whole, allow_incomplete=True).num_steps
    start, length = spans[len(spans) // 2]
    bad = tmp_path / "cut_flipped.mcap"
    bad.write_bytes(_flip(cut, start + length - 100))
    with pytest.raises(IncompleteLogError, match=r"steps readable before corrupt chunk \d+ \(log times") as info:
        read_episode(bad)
    _assert_one_line(info.value, bad)
    ep = read_episode(bad, allow_incomplete=True)
    assert not ep.complete and 0 < ep.num_steps < n_whole
    assert "corrupt chunk" in ep.meta["corrupt_record"]
    assert_prefix(ep, make_data(T), ep.num_steps)
    # check says why the readable part ends (a plain cut says only that the footer is missing)
    findings = check_logs([bad], str(tmp_path)).findings
    warnings = [f.message for f in findings if f.level == "warning" and f.check == "incomplete"]
    assert warnings and "corrupt chunk" in warnings[0]
    assert "corrupt_record" not in read_episode(whole, allow_incomplete=True).meta
    # a flip that still decompresses is caught by the chunk CRC, with the same cut
    reasons = []
    for at in range(start + 60, start + length):  # past the chunk's header fields
        bad.unlink()
        bad.write_bytes(_flip(cut, at))
        ep2 = read_episode(bad, allow_incomplete=True)
        assert ep2.num_steps == ep.num_steps and "corrupt chunk" in ep2.meta["corrupt_record"]
        reasons.append(ep2.meta["corrupt_record"])
        if "crc validation failed" in reasons[-1]:
            break
    assert "crc validation failed" in reasons[-1], reasons[-1]


def test_good_logs_from_the_common_factory_still_read(tmp_path: Path) -> None:
    d = make_data(5)
    ep = read_episode(write_episode(tmp_path / "e.mcap", d))
    assert_prefix(ep, d, 5)
    assert json.dumps(ep.meta)  # plain JSON metadata
    assert np.isfinite(ep.pose_rel).all()
