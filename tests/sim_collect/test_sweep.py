"""The vendor's perturbation-grid protocol: grid order, stopping rule, a real (small) sweep, and its plot."""

from __future__ import annotations

import itertools
import json

import pytest

from shield_data.errors import ConfigError
from shield_data.progress import Note, StageAdvanced, StageFinished, StageStarted
from shield_data.sim_collect.sweep import _sweep, plot_sweep, spiral_grid, spiral_sweep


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
