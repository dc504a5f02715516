"""``ReproduceConfig``: one-line errors that name the value, the results directory it writes into, the
executor options, and --readme-only (which needs no preset)."""

from __future__ import annotations

import sys

import pytest

from shield_data.cli import main
from shield_data.errors import ConfigError
from shield_data.experiments.config import ReproduceConfig


@pytest.mark.parametrize("kw, needle", [
    ({"preset": "fast"}, "'fast'"),
    ({}, "--quick"),
    ({"quick": True, "full": True}, "quick,full"),
    ({"quick": True, "cells": ("nist-usb-pose-perturbation",)}, "'nist-usb-pose-perturbation'"),
    ({"quick": True, "seeds": (0, 0)}, "--seeds"),
])
def test_bad_config_names_the_value(kw, needle) -> None:
    with pytest.raises(ConfigError) as exc:
        ReproduceConfig(**kw)
    assert needle in str(exc.value)


def test_out_must_be_new_empty_or_a_results_directory(tmp_path, capsys) -> None:
    other = tmp_path / "etc"
    other.mkdir()
    (other / "hosts").write_text("127.0.0.1 localhost\n")
    with pytest.raises(ConfigError) as exc:
        ReproduceConfig(quick=True, out=other)
    assert str(other) in str(exc.value) and "not a results directory" in str(exc.value)
    assert main(["reproduce", "--quick", "--out", str(other), "--report-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out=" in err[0]
    assert sorted(p.name for p in other.iterdir()) == ["hosts"]  # nothing written
    for ok in ("new", "empty", "started", "finished"):
        d = tmp_path / ok
        if ok != "new":
            d.mkdir()
        if ok in ("started", "finished"):
            (d / ("work" if ok == "started" else "cells")).mkdir()
            (d / "tables.md").write_text("x")
        assert ReproduceConfig(quick=True, out=d).out == d


def test_bad_preset_on_the_command_line(capsys) -> None:
    assert main(["reproduce", "--preset", "fast", "--out", "unused"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--preset='fast'" in err[0] and "unknown preset" in err[0]
    assert main(["reproduce", "--quick", "--cells", "no-such-cell"]) == 2
    assert "no-such-cell" in capsys.readouterr().err



@pytest.mark.parametrize("kw, needle", [
    ({"executor": "dask"}, "--executor='dask': must be one of local, ray"),
    ({"ray_address": "auto"}, "--ray-address='auto': needs --executor ray"),
    ({"executor": "ray", "workers": 0}, "--workers=0: must be >= 1"),
])
def test_bad_executor_names_the_value(kw, needle) -> None:
    with pytest.raises(ConfigError) as exc:
        ReproduceConfig(quick=True, **kw)
    assert needle in str(exc.value)


def test_reproduce_on_ray_without_ray_names_the_extra(monkeypatch, tmp_path, capsys) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "r"), "--executor", "ray"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--executor ray needs the optional Ray dependency" in err
    assert "pip install 'shield-data[ray]'" in err and not (tmp_path / "r").exists()
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "r"), "--ray-address", "auto"]) == 2
    assert "needs --executor ray" in capsys.readouterr().err
