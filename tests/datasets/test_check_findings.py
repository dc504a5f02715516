"""``shield-data check`` findings on inputs it once passed (0 errors): a data file with broken magic bytes,
features whose declared dtype or shape differs from the stored columns, a codebase_version lerobot does not
read, and a log with control steps missing on one per-step topic. Each corrupts a copy of a real converted
dataset or collected log; each finding names the file, the field and the value, and check exits 1."""

from __future__ import annotations

import importlib.metadata
import json

import pytest
from mcap.reader import make_reader
from mcap.writer import Writer
from test_bad_input_datasets import DATA, INFO, _edit_info, copy  # noqa: F401 -- copy is a fixture

from shield_data import schema
from shield_data.check import check_path
from shield_data.cli import main


def _check(path, capsys) -> tuple[int, str, list]:
    """Exit status and table of ``shield-data check PATH``, and the report's findings."""
    rc = main(["check", str(path)])
    return rc, capsys.readouterr().out, check_path(path).findings


def _only_error(findings) -> object:
    errors = [f for f in findings if f.level == "error"]
    assert len(errors) == 1, errors
    return errors[0]


def test_data_file_with_broken_magic_bytes(copy, capsys) -> None:  # noqa: F811
    path = copy / DATA
    blob = path.read_bytes()
    assert blob[:4] == b"PAR1"
    path.write_bytes(b"PAR0" + blob[4:])  # pyarrow reads the footer only: it loads this file
    rc, out, findings = _check(copy, capsys)
    err = _only_error(findings)
    assert rc == 1 and "1 errors" in out
    assert (err.where, err.check) == (str(path), "data")
    assert err.message == "unreadable parquet file: starts with b'PAR0', not the parquet magic bytes b'PAR1'"
    assert "data/chunk-000/file-000.parquet" in out and "starts with b'PAR0'" in out


@pytest.mark.parametrize("key, field, value, message", [
    (schema.IS_INTERVENTION, "dtype", "uint16", f"{schema.IS_INTERVENTION!r} is bool in the data, uint16 in info.json"),
    (schema.IS_INTERVENTION, "dtype", "boolean", f"{schema.IS_INTERVENTION!r} has dtype 'boolean' in info.json, "
                                                 f"not a dtype LeRobot can store (the column is bool)"),
    (schema.DONE, "shape", [1, 1], f"{schema.DONE!r} has shape (1, 1) in info.json (2-level lists per row), the "
                                   f"data stores scalars"),
    (schema.ACTION, "shape", [2, 2], f"{schema.ACTION!r} has shape (2, 2) in info.json (2-level lists per row), the "
                                     f"data stores 1-level lists (fixed_size_list<element: float>[4])"),
], ids=["dtype uint16", "dtype boolean", "next.done shape (1, 1)", "action shape (2, 2)"])
def test_declared_feature_differs_from_the_stored_column(copy, capsys, key, field, value, message) -> None:  # noqa: F811
    info = json.loads((copy / INFO).read_text())
    info["features"][key][field] = value
    (copy / INFO).write_text(json.dumps(info))
    rc, out, findings = _check(copy, capsys)
    err = _only_error(findings)
    assert rc == 1 and message in out
    assert (err.where, err.check, err.message) == (str(copy / DATA), "features", message)


def test_codebase_version_lerobot_does_not_read(copy, capsys) -> None:  # noqa: F811
    from lerobot.datasets.dataset_metadata import CODEBASE_VERSION

    reads = f"lerobot {importlib.metadata.version('lerobot')} reads {CODEBASE_VERSION} datasets"
    for version, message in [
        ("v9.9", f"codebase_version='v9.9': a newer format; {reads} and would read this one as "
                 f"{CODEBASE_VERSION} without knowing its layout"),
        ("three", f"codebase_version='three': not a version; {reads}"),
        (None, f"codebase_version=None: not a version; {reads}"),
    ]:
        _edit_info(copy, codebase_version=version)
        rc, out, findings = _check(copy, capsys)
        err = _only_error(findings)
        assert rc == 1 and message in out
        assert (err.where, err.check, err.message) == (str(copy / INFO), "version", message)
    _edit_info(copy, codebase_version="v3.9")  # a newer minor: lerobot cannot ensure it, so a warning
    rc, out, findings = _check(copy, capsys)
    assert rc == 0 and [(f.level, f.check) for f in findings] == [("warning", "version")]
    assert "codebase_version='v3.9' is newer than" in out


def _drop_every_third(src, dst, topic: str, *, footer: bool = True) -> list[int]:
    """Rewrite the log ``src`` as ``dst`` without every third message on ``topic`` (without its footer
    when not ``footer``: a killed writer); returns the stamps of the dropped messages."""
    dropped = []
    with open(src, "rb") as fh, open(dst, "wb") as out:
        reader = make_reader(fh)
        summary = reader.get_summary()
        writer = Writer(out)
        writer.start(profile="ros2")
        schemas = {i: writer.register_schema(s.name, s.encoding, s.data) for i, s in summary.schemas.items()}
        channels = {i: writer.register_channel(c.topic, c.message_encoding, schemas[c.schema_id], c.metadata)
                    for i, c in summary.channels.items()}
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, dict(m.metadata))
        n = 0
        for _, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == topic:
                n += 1
                if n % 3 == 0:
                    dropped.append(message.log_time)
                    continue
            writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time)
        writer.finish()
    if not footer:
        blob = dst.read_bytes()
        dst.write_bytes(blob[: len(blob) - 2000])
    return dropped


@pytest.mark.parametrize("footer", [True, False])
def test_log_with_control_steps_missing_on_a_topic(scripted_logs, tmp_path, capsys, footer) -> None:
    src = scripted_logs.paths[0]
    bad = tmp_path / src.name
    dropped = _drop_every_third(src, bad, schema.TOPIC_ACTION, footer=footer)
    assert len(dropped) == scripted_logs.results[0].steps // 3
    rc, out, findings = _check(bad, capsys)
    gaps = [f for f in findings if f.check == "step gap"]
    assert rc == 1 and len(gaps) == 1 and gaps[0].level == "error" and gaps[0].where == str(bad)
    if footer:  # every dropped step counts
        message = (f"topic {schema.TOPIC_ACTION}: {len(dropped)} control steps without a message, first at "
                   f"stamp {dropped[0]} ns")
        assert gaps[0].message == message and message in out
    else:  # the cut may have taken the last dropped ones with it; the first is still there
        assert gaps[0].message.startswith(f"topic {schema.TOPIC_ACTION}: ")
        assert gaps[0].message.endswith(f"control steps without a message, first at stamp {dropped[0]} ns")
        assert any(f.check == "incomplete" for f in findings)  # the reader recovered a prefix


def test_clean_logs_have_no_step_gaps(scripted_logs, capsys) -> None:
    rc, out, findings = _check(scripted_logs.dir, capsys)
    assert rc == 0 and "0 errors, 0 warnings" in out and not findings
