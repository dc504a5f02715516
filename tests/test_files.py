"""Whole-or-nothing file writes (``shield_data.files``)."""

from __future__ import annotations

import pytest

from shield_data.files import atomic_path, write_atomic


def test_write_atomic_replaces_the_file_and_leaves_no_temp(tmp_path) -> None:
    p = tmp_path / "config.json"
    write_atomic(p, "one")
    write_atomic(p, b"two")
    assert p.read_text() == "two" and [f.name for f in tmp_path.iterdir()] == ["config.json"]


def test_a_failed_write_keeps_the_previous_file(tmp_path) -> None:
    p = tmp_path / "actor.safetensors"
    p.write_text("previous")
    with pytest.raises(RuntimeError), atomic_path(p) as tmp:
        tmp.write_text("half")
        raise RuntimeError("killed mid-write")
    assert p.read_text() == "previous" and [f.name for f in tmp_path.iterdir()] == ["actor.safetensors"]
