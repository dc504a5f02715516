"""``shield-data reproduce`` end to end: the quick preset with real MuJoCo, MCAP logs, LeRobot datasets and
training runs (killed mid-training, resumed, then rerun without redoing anything), locally and on Ray; a
finished cell of other settings is never overwritten."""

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
from conftest import start_local_ray
from reproduce_helpers import BASELINE, CELL, REPO, result_files

from shield_data.cli import main
from shield_data.experiments.config import ReproduceConfig, ReproduceError
from shield_data.experiments.matrix import EVAL_SEED, matrix
from shield_data.experiments.readme_block import BLOCKS, readme_section, render_blocks
from shield_data.experiments.runner import reproduce
from shield_data.training.report import read_time_to_target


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
    _check_time_to_target(run0, cell["seeds"][0], tmp_path / "t99")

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
    assert readme_section(readme.read_text()) == render_blocks(tmp_path, out)["results"].strip()
    assert f"| `shield-data reproduce`, Table I: 1 cell (floating, sensor noise off); the worst, {CELL} " in \
        readme_section(readme.read_text())  # this run's Table I row
    assert _outside_blocks(readme.read_text()) == _outside_blocks((REPO / "README.md").read_text())
    assert readme_section(readme.read_text(), "demo") == render_blocks(tmp_path, out)["demo"]  # no demo JSON here

    # the selected actor re-evaluates from results/policies/CELL on seeds of one's own
    pol = out / "policies" / CELL
    assert {p.name for p in pol.iterdir()} == {"config.json", "actor.safetensors"}
    res = tmp_path / "mine.json"
    assert main(["eval", "--policy", str(pol), "--task", "nist-usb", "--robot", "floating", "--no-sensor-noise",
                 "--episodes", "2", "--seed", "7", "--workers", "1", "--out", str(res)]) == 0
    assert json.loads(res.read_text())["episodes"] == 2
    capsys.readouterr()

    # 3. a third invocation redoes nothing and rewrites nothing
    before = result_files(out)
    assert main(argv) == 0
    assert "cells: 0 run, 2 skipped" in capsys.readouterr().out
    assert result_files(out) == before


def _outside_blocks(text: str) -> str:
    """A README less its generated blocks' content."""
    for name in BLOCKS:
        text = text.replace(readme_section(text, name), "")
    return text


def _check_time_to_target(run: pathlib.Path, seed_row: dict, scratch: pathlib.Path) -> None:
    """time_to_target on a real run's files (quick: seed 0, killed and resumed), and on copies of them
    whose rows are edited to reach the target at a known row."""
    assert "time_to_target" in seed_row and seed_row["time_to_target"] == read_time_to_target(run)
    lines = (run / "train_log.jsonl").read_text().splitlines()
    rows = [json.loads(ln) for ln in lines]
    window = json.loads((run / "config.json").read_text())["train"]["window"]
    resumes = sum("resumed at episode" in ln for ln in (run / "progress.jsonl").read_text().splitlines())
    assert resumes == 1
    online = [i for i, r in enumerate(rows) if r["phase"] == "online"]
    assert online and all({"window_n", "recent_success", "env_steps", "wall_s"} <= set(rows[i]) for i in online)
    # the killed process's rows can be lost (its offline rows are not flushed; here it left none): the
    # resumed process's clock restarted at 0, and every row of this log is its own
    walls = [r["wall_s"] for r in rows]
    assert walls == sorted(walls)

    def edited(base: list, at: int, window_n: int, rate: float, torn: bool = False) -> pathlib.Path:
        d = scratch / f"{len(base)}_{at}_{window_n}_{rate}_{torn}"
        d.mkdir(parents=True)
        shutil.copy(run / "config.json", d / "config.json")
        new = [dict(r) for r in base]
        for r in new:
            if r["phase"] == "online":
                r["recent_success"] = 0.0
        new[at].update(window_n=window_n, recent_success=rate)
        text = "".join(json.dumps(r) + "\n" for r in new)
        (d / "train_log.jsonl").write_text(text + ('{"phase": "onl' if torn else ""))
        return d

    last, first = online[-1], online[0]
    got = read_time_to_target(edited(rows, last, window, 1.0, torn=True))
    assert got == {"target": 0.99, "window": window, "episode": rows[last]["episode"],
                   "env_steps": rows[last]["env_steps"], "cpu_s": rows[last]["cpu_s"], "wall_s": rows[last]["wall_s"],
                   "processes": 1}
    assert read_time_to_target(edited(rows, last, window - 1, 1.0)) is None  # the window is not full
    assert read_time_to_target(edited(rows, last, window, 0.98)) is None
    assert read_time_to_target(edited(rows, first, window, 0.99))["episode"] == rows[first]["episode"]
    # two processes (this log's rows, then a resumed process's with its clock from 0): wall time adds up
    got = read_time_to_target(edited(rows + rows, len(rows) + last, window, 1.0))
    assert got["processes"] == 2 and got["wall_s"] == pytest.approx(walls[-1] + rows[last]["wall_s"])


def test_a_finished_cell_of_other_settings_is_never_overwritten(tmp_path) -> None:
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



@pytest.fixture
def ray_cluster():
    """A local Ray of 2 CPUs on the loopback address (as tests/test_executors.py's), for one test only: the
    other tests of this module need no Ray running beside them."""
    ray = start_local_ray()
    yield ray
    ray.shutdown()


def _without_paths(cell: dict, out: pathlib.Path) -> dict:
    """A cell result with its results directory's path taken out of the commands and its wall time dropped."""
    text = json.dumps({k: v for k, v in cell.items() if k != "wall_s"}).replace(str(out.resolve()), "OUT")
    return json.loads(text.replace(str(out), "OUT"))


def test_quick_on_ray_like_local_and_resumable(ray_cluster, tmp_path, capsys, monkeypatch) -> None:
    from shield_data.experiments import commands, runner

    out = tmp_path / "ray"  # one training seed: the cell's path is the same, at half the cost
    argv = ["reproduce", "--quick", "--seeds", "0", "--out", str(out), "--workers", "2", "--executor", "ray"]

    # the cells run as Ray tasks: a run_cell that fails in this process is never called (the tasks' workers
    # import their own)
    def not_here(*args, **kw):
        raise AssertionError("a cell ran in the driver's process")

    monkeypatch.setattr(runner, "run_cell", not_here)
    assert main(argv) == 0
    assert "cells: 2 run, 0 skipped" in capsys.readouterr().out
    files = result_files(out)
    assert set(files) == {f"cells/{BASELINE}.json", f"cells/{CELL}.json", f"policies/{CELL}/config.json",
                          f"policies/{CELL}/actor.safetensors", f"sweeps/{BASELINE}.json", f"sweeps/{BASELINE}.png",
                          f"sweeps/{CELL}.json", f"sweeps/{CELL}.png", "plots/sweep_nist-usb.png",
                          "plots/cycle_time.png", "summary.json", "tables.md", "commands.md"}
    cell = json.loads((out / "cells" / f"{CELL}.json").read_text())
    assert [s["seed"] for s in cell["seeds"]] == [0] and cell["resumed"] == [] and cell["steps_run"] == 5
    # every step ran with the local executor inside its cell's task, as the recorded commands say
    fresh = commands.seed_commands(matrix("quick", seeds=[0])[1], out.resolve() / "work" / CELL, 0, 1)
    assert [c["argv"] for c in cell["commands"]][:4] == list(fresh.values())
    assert not any("--executor" in c["argv"] for c in cell["commands"])
    row = json.loads((out / "summary.json").read_text())[0]
    assert row["cell"] == CELL and row["seed"] == EVAL_SEED and row["episodes"] == 10 and "sweep" in row
    assert row["train_seeds"] == [0] and row["modality"] == "pose-ft" and row["robot"] == "floating"

    # the spiral's cell is deterministic: the same result and sweep as the local executor's
    monkeypatch.undo()
    local = tmp_path / "local"
    assert main(["reproduce", "--quick", "--out", str(local), "--workers", "1", "--cells", BASELINE]) == 0
    capsys.readouterr()
    ours, theirs = (json.loads((d / "cells" / f"{BASELINE}.json").read_text()) for d in (out, local))
    assert _without_paths(ours, out) == _without_paths(theirs, local)
    assert (out / "sweeps" / f"{BASELINE}.json").read_bytes() == (local / "sweeps" / f"{BASELINE}.json").read_bytes()

    # a second invocation redoes nothing and rewrites nothing
    assert main(argv) == 0
    assert "cells: 0 run, 2 skipped" in capsys.readouterr().out
    assert result_files(out) == files

    # a cell stopped before its last step resumes there in its Ray task: only its held-out eval runs again
    (out / "cells" / f"{CELL}.json").unlink()
    (out / "work" / CELL / "eval_0.json").unlink()
    assert main(argv) == 0
    assert "cells: 1 run, 1 skipped" in capsys.readouterr().out
    again = json.loads((out / "cells" / f"{CELL}.json").read_text())
    assert again["steps_run"] == 1 and again["seeds"] == cell["seeds"]
