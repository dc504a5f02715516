"""``shield-data reproduce``: the matrix per preset, the formatting and tables, the README section, and the quick
preset end to end with real MuJoCo, MCAP logs, LeRobot datasets and training runs (killed mid-training,
resumed, then rerun without redoing anything)."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time

import pytest

from shield_data.cli import main
from shield_data.errors import ConfigError
from shield_data.training.evaluate import wilson_interval
from shield_data.training.reproduce import (
    EPSILON_FACTOR,
    EVAL_SEED,
    KEYLOCK_B_MM,
    PRESETS,
    README_BEGIN,
    README_END,
    SPIRAL_LARGEST_SOLVED_M,
    TABLE1_CONDITIONS,
    TABLE1_MODALITIES,
    TABLE1_TASKS,
    ReproduceConfig,
    format_rate,
    matrix,
    readme_section,
    render_readme_table,
    render_table1,
    update_readme,
)

REPO = pathlib.Path(__file__).resolve().parents[2]
CELL = "nist-usb-pose-ft-perturbation"
BASELINE = "spiral-nist-usb-perturbation"


# ----------------------------------------------------------------------------------------------- matrix
@pytest.mark.parametrize("preset", PRESETS)
def test_cell_names_are_unique_and_epsilon_is_twice_the_spiral(preset) -> None:
    cells = matrix(preset)
    assert len({c.name for c in cells}) == len(cells)
    for c in cells:
        if c.table == "table1":
            spiral = SPIRAL_LARGEST_SOLVED_M[(c.task, c.robot, c.sensor_noise)]
            assert c.epsilon[0] == c.epsilon[1] >= EPSILON_FACTOR * spiral - 1e-12, c
            assert c.epsilon[0] > 0 and "docs/baseline.md" in c.epsilon_source
            assert c.sweep and c.kind == "train"
    tables = {c.name: c for c in cells if c.kind == "train"}
    baselines = {(c.task, c.condition) for c in cells if c.kind == "baseline"}
    assert {(c.task, c.condition) for c in tables.values() if c.table == "table1"} <= baselines


def test_presets() -> None:
    quick = matrix("quick")
    assert [c.name for c in quick] == [BASELINE, CELL]
    assert all(c.robot == "floating" and not c.sensor_noise for c in quick)
    for preset in ("standard", "full"):
        cells = matrix(preset)
        t1 = [c for c in cells if c.table == "table1"]
        assert {(c.task, c.modality, c.condition) for c in t1} == {
            (t, m, c) for t in TABLE1_TASKS for m in TABLE1_MODALITIES for c in TABLE1_CONDITIONS}
        assert len(t1) == 12 and all(c.robot == "iiwa" and c.sensor_noise and c.seeds == (0, 1, 2) for c in cells
                                     if c.kind == "train")
        kl = [c for c in cells if c.table == "key-lock"]
        assert [c.b_mm for c in kl] == [float(b) for b in KEYLOCK_B_MM]
        assert all(c.modality == "pose-ft" and c.epsilon[:2] == (c.b_mm / 1000,) * 2 for c in kl)
        assert len([c for c in cells if c.kind == "baseline"]) == 6
    assert matrix("full")[-1].budget.keylock_eval_episodes >= 1000
    assert all(c.eval_episodes >= 2000 for c in matrix("full") if c.table == "table1")
    assert matrix("standard", seeds=[4], cpu_minutes=2)[-1].seeds == (4,)
    assert matrix("standard", seeds=[4], cpu_minutes=2)[-1].budget.cpu_minutes == 2.0


def test_eval_seeds_are_held_out() -> None:
    from shield_data.training.system import TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET

    seeds = {s for c in matrix("full") for s in c.seeds}
    assert all(EVAL_SEED not in (s + TRAIN_SEED_OFFSET, s + VALIDATION_SEED_OFFSET) for s in seeds)
    assert EVAL_SEED > max(seeds) + 10_000  # nor a demonstration stream (DEMO_SEED + seed)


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


def test_bad_preset_on_the_command_line(capsys) -> None:
    assert main(["reproduce", "--preset", "fast", "--out", "unused"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--preset='fast'" in err[0] and "unknown preset" in err[0]
    assert main(["reproduce", "--quick", "--cells", "no-such-cell"]) == 2
    assert "no-such-cell" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- formatting
def test_format_rate_uses_the_wilson_interval() -> None:
    lo, hi = wilson_interval(199, 200)
    assert format_rate(199, 200) == f"199/200, 99.5% [{100 * lo:.1f}, {100 * hi:.1f}]"
    assert format_rate(199, 200) == "199/200, 99.5% [97.2, 99.9]"
    assert format_rate(1999, 2000) == "1999/2000, 99.95% [99.72, 99.99]"  # two decimals from 1,000 episodes
    assert format_rate(0, 10) == "0/10, 0.0% [0.0, 27.8]"


def _row(task: str, modality: str, condition: str, k: int, n: int, worst: int, *, table: str = "table1") -> dict:
    return {"task": task, "modality": modality, "condition": condition, "table": table, "successes": k,
            "episodes": n, "wilson95": list(wilson_interval(k, n)), "selected_seed": 1, "train_seeds": [0, 1, 2],
            "worst_seed": {"seed": 2, "k": worst, "n": n}, "robot": "iiwa", "sensor_noise": True, "b_mm": None}


def test_table1_layout() -> None:
    rows = [_row("nist-dsub", "pose-ft", "rot45", 497, 500, 480), _row("nist-usb", "pose", "perturbation", 500,
                                                                        500, 499),
            _row("nist-usb", "pose-ft", "perturbation", 499, 500, 490), _row("nist-usb", "pose", "rot45", 3, 4, 2)]
    lines = render_table1(rows).splitlines()
    assert lines[0] == "| connector | modality | perturbation | rot45 |" and lines[1] == "|---|---|---|---|"
    assert [ln.split(" | ")[0:2] for ln in lines[2:]] == [["| nist-usb", "pose"], ["| nist-usb", "pose-ft"],
                                                         ["| nist-dsub", "pose-ft"]]
    assert lines[2].split(" | ")[2] == "500/500, 100.0% [99.2, 100.0] (seed 1); worst seed 2: 499/500"
    assert lines[3].endswith("| — |") and lines[4].split(" | ")[2] == "—"
    assert "497/500, 99.4%" in lines[4] and "worst seed 2: 480/500" in lines[4]


def test_readme_section_round_trip(tmp_path) -> None:
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n\nbefore\n{README_BEGIN}\nold\n{README_END}\nafter\n")
    rows = [_row("nist-usb", "pose-ft", "perturbation", 199, 200, 190)]
    assert update_readme(readme, rows) is True
    text = readme.read_text()
    assert readme_section(text) == render_readme_table(rows).strip()
    assert text.startswith("# x\n\nbefore\n") and text.endswith("after\n") and "old" not in text
    assert update_readme(readme, rows) is False  # unchanged content: not rewritten
    readme.write_text("no markers\n")
    with pytest.raises(ConfigError, match="reproduce:begin"):
        update_readme(readme, rows)


def test_the_readmes_section_is_what_the_summary_renders() -> None:
    """The repo's README section is generated: from the committed results/summary.json, or the empty form."""
    committed = REPO / "results" / "summary.json"
    summary = json.loads(committed.read_text()) if committed.is_file() else []
    assert readme_section((REPO / "README.md").read_text()) == render_readme_table(summary).strip()


# ------------------------------------------------------------------------------------------ end to end
def _files(out: pathlib.Path) -> dict[str, float]:
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in out.rglob("*")
            if p.is_file() and p.relative_to(out).parts[0] != "work"}


def test_quick_end_to_end_killed_resumed_and_not_redone(tmp_path, capsys) -> None:
    out, readme = tmp_path / "results", tmp_path / "README.md"
    shutil.copy(REPO / "README.md", readme)
    argv = ["reproduce", "--quick", "--out", str(out), "--readme", str(readme), "--workers", "2"]
    run0 = out / "work" / CELL / "run_0"

    # 1. killed (kill -9, the whole process group) while seed 0 trains: after its first checkpoint
    exe = pathlib.Path(sys.executable).with_name("shield-data")
    proc = subprocess.Popen([str(exe), *argv], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        deadline = time.monotonic() + 150
        while not (run0 / "checkpoint" / "state.json").is_file():
            assert proc.poll() is None, "reproduce ended before seed 0 trained"
            assert time.monotonic() < deadline, "seed 0 never checkpointed"
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert "summary" not in json.loads((run0 / "config.json").read_text())
    assert not (out / "cells" / f"{CELL}.json").exists()

    # 2. rerun: the killed training continues with train --resume; the cell finishes
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert f"{CELL} resumed train seed 0" in text
    cell = json.loads((out / "cells" / f"{CELL}.json").read_text())
    assert cell["resumed"] == ["train seed 0"] and [s["seed"] for s in cell["seeds"]] == [0, 1]
    assert json.loads((run0 / "config.json").read_text())["summary"]["online_episodes"] == 3

    # every output
    summary = json.loads((out / "summary.json").read_text())
    assert [r["cell"] for r in summary] == [CELL]
    row = summary[0]
    for key in ("task", "condition", "policy", "episodes", "successes", "success_rate", "wilson95",
                "insertion_time_s", "epsilon", "seed", "sim_faults", "modality", "robot", "train_seeds"):
        assert key in row, key
    assert row["modality"] == "pose-ft" and row["robot"] == "floating" and row["train_seeds"] == [0, 1]
    assert row["seed"] == EVAL_SEED and row["episodes"] == 10 and row["epsilon"][0] >= 2 * 0.00461
    assert row["worst_seed"]["seed"] in (0, 1) and "sweep" in row
    tables = (out / "tables.md").read_text()
    assert "| connector | modality | perturbation |" in tables and "| nist-usb | pose-ft | " in tables
    assert "| nist-usb | perturbation | spiral |" in tables
    commands = (out / "commands.md").read_text()
    assert "shield-data train --dataset" in commands and "shield-data eval --policy spiral" in commands
    assert all(s["command"].startswith("shield-data ") for s in cell["commands"])
    for png in ("plots/sweep_nist-usb.png", "plots/cycle_time.png", f"sweeps/{CELL}.png", f"sweeps/{BASELINE}.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    spiral = json.loads((out / "sweeps" / f"{BASELINE}.json").read_text())
    assert spiral["policy"] == "spiral" and spiral["attempts"] == 2 and spiral["points"]
    assert readme_section(readme.read_text()) == render_readme_table(summary).strip()
    assert readme.read_text().split(README_BEGIN)[0] == (REPO / "README.md").read_text().split(README_BEGIN)[0]

    # the selected actor re-evaluates from results/policies/CELL on seeds of one's own
    pol = out / "policies" / CELL
    assert {p.name for p in pol.iterdir()} == {"config.json", "actor.safetensors"}
    res = tmp_path / "mine.json"
    assert main(["eval", "--policy", str(pol), "--task", "nist-usb", "--robot", "floating", "--no-sensor-noise",
                 "--episodes", "2", "--seed", "7", "--workers", "1", "--out", str(res)]) == 0
    assert json.loads(res.read_text())["episodes"] == 2
    capsys.readouterr()

    # 3. a third invocation redoes nothing and rewrites nothing
    before = _files(out)
    assert main(argv) == 0
    assert "cells: 0 run, 2 skipped" in capsys.readouterr().out
    assert _files(out) == before


def test_a_finished_cell_of_other_settings_is_never_overwritten(tmp_path) -> None:
    from shield_data.training.reproduce import ReproduceError, reproduce

    cells = tmp_path / "cells"
    cells.mkdir()
    other = matrix("quick", seeds=[5])[1].to_json()
    (cells / f"{CELL}.json").write_text(json.dumps({"name": CELL, "kind": "train", "cell": other}))
    before = (cells / f"{CELL}.json").read_bytes()

    def never(argv: list[str]) -> int:
        raise AssertionError(argv)

    with pytest.raises(ReproduceError, match="not overwriting"):
        reproduce(ReproduceConfig(quick=True, out=tmp_path), cli=never)
    assert (cells / f"{CELL}.json").read_bytes() == before
