"""The vendor's perturbation-grid protocol: grid order, stopping rule, real (small) sweeps of the spiral and of
a trained policy under the same protocol, and the plots."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from shield_data.errors import ConfigError
from shield_data.progress import Note, StageAdvanced, StageFinished, StageStarted
from shield_data.schema import ActionSource
from shield_data.sim_collect.sweep import (
    _solved_square,
    _sweep,
    plot_comparison,
    plot_sweep,
    spiral_grid,
    spiral_sweep,
    vendor_sweep,
)


def test_spiral_grid_is_an_outward_square_spiral() -> None:
    pts = list(spiral_grid(2))
    assert pts[:9] == [(0, 0), (1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)]
    assert len(pts) == 25 and len(set(pts)) == 25  # every point of the 5 x 5 grid, once
    rings = [max(abs(i), abs(j)) for i, j in pts]
    assert rings == sorted(rings)
    steps = [max(abs(a[0] - b[0]), abs(a[1] - b[1])) for a, b in itertools.pairwise(pts)]
    assert max(steps) == 1  # a connected walk


def test_stops_after_consecutive_failed_attempts() -> None:
    calls = []

    def attempt(x, y, k):  # solves |x|, |y| <= 1 mm, but fails every other attempt where x > 0 and y > 0
        calls.append((x, y))
        return max(abs(x), abs(y)) <= 0.001 + 1e-12 and not (x > 0 and y > 0 and k % 2)

    pts = ((i * 0.0005, j * 0.0005) for i, j in spiral_grid(10))
    records, why = _sweep(pts, attempt, attempts=4, stop_after=3, solve_rate=1.0)
    assert why == "consecutive_failures"
    assert records[-1]["attempts"] == 3 and records[-1]["successes"] == 0 and not records[-1]["solved"]
    assert len(calls) == sum(r["attempts"] for r in records)
    flaky = next(r for r in records if r["offset_m"] == [0.0005, 0.0005])
    assert flaky["successes"] == 2 and not flaky["solved"]  # isolated failures do not end the sweep
    solved = [r["ring_m"] for r in records if r["solved"]]
    assert max(solved) == pytest.approx(0.001)
    assert records[-1]["ring_m"] == pytest.approx(0.0015)  # stopped at the first point of ring 3
    assert sum(r["solved"] for r in records) == 25 - 4  # the 5 x 5 grid but its 4 flaky points


def test_spiral_sweep_on_the_usb_task_and_its_plot(tmp_path) -> None:
    seen = []
    res = spiral_sweep("nist-usb", attempts=2, max_offset=0.0005, stop_after=3, seed=1, progress=seen.append)
    assert res["task"] == "nist-usb" and res["policy"] == "spiral" and res["attempts"] == 2
    advanced = [e for e in seen if isinstance(e, StageAdvanced)]
    assert res["points"][0]["offset_m"] == [0.0, 0.0] and len(advanced) == len(res["points"])
    assert isinstance(seen[0], StageStarted) and isinstance(seen[-1], StageFinished)
    assert sum(isinstance(e, Note) for e in seen) == len(res["points"])
    assert res["points"][0]["solved"]  # the nominal pose is solved
    assert res["largest_solved_m"] >= 0.0005
    assert res["episodes"] == 2 * len(res["points"])
    json.dumps(res)  # JSON-able for results files
    png = plot_sweep(res, tmp_path / "sweep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_sweep_validates_its_settings() -> None:
    with pytest.raises(ConfigError, match="sweep"):
        spiral_sweep("nist-usb", step=0.0)


class _Hover:
    """A policy that holds still (it never inserts): a stand-in for any policy under the protocol."""

    name = "hover"

    def reset(self, rng, info) -> None:
        pass

    def act(self, obs, info):
        return np.zeros(4, dtype=np.float32), ActionSource.AGENT


def test_the_protocol_is_the_same_for_every_policy() -> None:
    """Same grid, same rz error per attempt for the same seed, same stopping rule, whatever the policy."""
    kw = {"attempts": 1, "max_offset": 0.0005, "stop_after": 20, "seed": 3, "sensor_noise": False}
    spiral, hover = vendor_sweep("nist-usb", **kw), vendor_sweep("nist-usb", policy=_Hover(), **kw)
    assert spiral_sweep is vendor_sweep
    assert [p["offset_m"] for p in spiral["points"]] == [p["offset_m"] for p in hover["points"]]
    assert [p["rz_deg"] for p in spiral["points"]] == [p["rz_deg"] for p in hover["points"]]
    rz = np.concatenate([p["rz_deg"] for p in spiral["points"]])
    assert len(rz) == 9 and np.abs(rz).max() < 2.0 and len(set(rz.tolist())) == 9
    for key in ("step_m", "attempts", "rz_max_deg", "stop_after", "solve_rate", "protocol"):
        assert spiral[key] == hover[key]
    assert hover["successes"] == 0 and hover["largest_solved_m"] is None and hover["solved_square_m"] is None
    assert spiral["successes"] >= 8 and spiral["robot"] == "floating" and spiral["sensor_noise"] is False
    other = vendor_sweep("nist-usb", policy=_Hover(), **{**kw, "seed": 4})
    assert [p["rz_deg"] for p in other["points"]] != [p["rz_deg"] for p in hover["points"]]


def test_solved_square_needs_every_point_of_each_ring() -> None:
    step = 0.0005
    recs = [{"ring_m": max(abs(i), abs(j)) * step, "solved": (i, j) != (2, 1)} for i, j in spiral_grid(3)]
    assert _solved_square(recs, step) == pytest.approx(0.0005)
    assert _solved_square(recs[:5], step) == 0.0  # ring 1 incomplete: only the nominal point
    assert _solved_square([{"ring_m": 0.0, "solved": False}], step) is None


def test_a_trained_policy_and_the_spiral_under_the_cli_sweep(train_run, tmp_path, capsys) -> None:
    """``eval --policy RUN_DIR --sweep`` and ``eval --policy spiral --sweep``: one protocol, JSON + PNG each."""
    from shield_data.cli import main

    out = {}
    for name, policy in (("run", str(train_run.dir)), ("spiral", "spiral")):
        path = tmp_path / f"{name}.json"
        assert main(["eval", "--policy", policy, "--task", "nist-usb", "--sweep", "--sweep-attempts", "1",
                     "--sweep-max-offset", "0.0005", "--no-sensor-noise", "--out", str(path)]) == 0
        out[name] = json.loads(path.read_text())
        png = path.with_suffix(".png")
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert "largest perturbation solved" in capsys.readouterr().out
    run, spiral = out["run"], out["spiral"]
    assert run["policy"].startswith("ddpgfd:") and spiral["policy"] == "spiral"
    n = min(len(run["points"]), len(spiral["points"]))
    assert n >= 1 and run["attempts"] == spiral["attempts"] == 1
    assert [p["offset_m"] for p in run["points"][:n]] == [p["offset_m"] for p in spiral["points"][:n]]
    assert [p["rz_deg"] for p in run["points"][:n]] == [p["rz_deg"] for p in spiral["points"][:n]]
    png = plot_comparison([spiral, run, {**spiral, "task": "nist-dsub"}], tmp_path / "compare.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ConfigError, match="results"):
        plot_comparison([], tmp_path / "none.png")
