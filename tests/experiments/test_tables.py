"""tables.md's Markdown: the rate with its Wilson interval, Table I's layout, the ablation table."""

from __future__ import annotations

import pathlib

from reproduce_helpers import cell_result, summary_row

from shield_data.experiments.aggregate import summary_rows
from shield_data.experiments.matrix import ABLATION_BASELINE, ABLATIONS_NOT_BUILT, matrix
from shield_data.experiments.readme_block import render_claims, reproduce_claims
from shield_data.experiments.tables import format_rate, render_ablations, render_table1, render_tables
from shield_data.training.evaluate import wilson_interval


def test_format_rate_uses_the_wilson_interval() -> None:
    lo, hi = wilson_interval(199, 200)
    assert format_rate(199, 200) == f"199/200, 99.5% [{100 * lo:.1f}, {100 * hi:.1f}]"
    assert format_rate(199, 200) == "199/200, 99.5% [97.2, 99.9]"
    assert format_rate(1999, 2000) == "1999/2000, 99.95% [99.72, 99.99]"  # two decimals from 1,000 episodes
    assert format_rate(0, 10) == "0/10, 0.0% [0.0, 27.8]"



def test_table1_layout() -> None:
    rows = [summary_row("nist-dsub", "pose-ft", "rot45", 497, 500, 480), summary_row("nist-usb", "pose", "perturbation", 500,
                                                                        500, 499),
            summary_row("nist-usb", "pose-ft", "perturbation", 499, 500, 490), summary_row("nist-usb", "pose", "rot45", 3, 4, 2)]
    lines = render_table1(rows).splitlines()
    assert lines[0] == "| connector | modality | perturbation | rot45 |" and lines[1] == "|---|---|---|---|"
    assert [ln.split(" | ")[0:2] for ln in lines[2:]] == [["| nist-usb", "pose"], ["| nist-usb", "pose-ft"],
                                                         ["| nist-dsub", "pose-ft"]]
    assert lines[2].split(" | ")[2] == "500/500, 100.0% [99.2, 100.0] (seed 1); worst seed 2: 499/500"
    assert lines[3].endswith("| — |") and lines[4].split(" | ")[2] == "—"
    assert "497/500, 99.4%" in lines[4] and "worst seed 2: 480/500" in lines[4]



def test_ablation_table(tmp_path) -> None:
    cells = {c.name: c for c in matrix("standard")}
    hit = {"target": 0.99, "window": 100, "episode": 612, "env_steps": 61_234, "cpu_s": 300.0, "wall_s": 412.4,
           "processes": 1}
    results = [cell_result("ablation-noise", cells["ablation-noise"].to_json(), 480, [None, hit, None]),
               cell_result(ABLATION_BASELINE, cells[ABLATION_BASELINE].to_json(), 499, [hit, hit, hit])]
    rows = summary_rows(results)
    abl = next(r for r in rows if r["cell"] == "ablation-noise")
    assert abl["ablation"]["choice"] == "exploration noise on" and abl["ablation"]["baseline"] == ABLATION_BASELINE
    assert abl["ablation"]["train_flags"] == ["--ddpg.exploration-noise", "0.1"]
    assert abl["seeds"][1]["time_to_target"] == hit and abl["seeds"][0]["time_to_target"] is None
    lines = render_ablations(rows).splitlines()
    assert lines[0].startswith("| cell | flips | held-out success | time to 99%, wall")
    assert lines[2].startswith(f"| {ABLATION_BASELINE} | — (baseline) | 499/500, 99.8%")
    assert "s0: 412 s / s1: 412 s / s2: 412 s | s0: 61,234 / s1: 61,234 / s2: 61,234 |" in lines[2]
    assert lines[3].startswith("| ablation-noise | exploration noise on | 480/500, 96.0%")
    assert "s0: did not reach / s1: 412 s / s2: did not reach" in lines[3]
    assert len(lines) == 4 + len(ABLATIONS_NOT_BUILT) and all("not built" in ln for ln in lines[4:])
    assert "## Ablations" in render_tables(rows, results)
    claims = reproduce_claims(rows, results, pathlib.Path("results"), pathlib.Path("."))
    assert "ablation" not in render_table1(rows) and "ablation" not in render_claims(claims)
    table1 = next(c for c in claims if "Table I" in c.setting)  # the README's row: the worst Table I cell
    assert (table1.k, table1.n, table1.source) == (499, 500, "results/summary.json") and "1 cell (" in table1.setting
