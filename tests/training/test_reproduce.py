"""``shield-data reproduce``: the matrix per preset, the formatting and tables, the README section, and the quick
preset end to end with real MuJoCo, MCAP logs, LeRobot datasets and training runs (killed mid-training,
resumed, then rerun without redoing anything)."""

from __future__ import annotations

import dataclasses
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
            assert c.sweep and c.kind == ("transfer" if c.condition == "rot45" else "train")
    tables = {c.name: c for c in cells if c.kind in ("train", "transfer")}
    for c in (c for c in cells if c.kind == "transfer"):
        # the paper's 45° column: the actors trained at the first location, tested at the new one untouched
        src = next(s for s in cells if s.name == c.source)
        assert (src.kind, src.condition, c.condition) == ("train", "perturbation", "rot45")
        assert dataclasses.replace(c, name=src.name, kind="train", condition=src.condition, source=None,
                                   baseline=src.baseline, ablation=src.ablation) == src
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
    from shield_data.training.system.run import TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET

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


def _check_time_to_target(run: pathlib.Path, seed_row: dict, scratch: pathlib.Path) -> None:
    """time_to_target on a real run's files (quick: seed 0, killed and resumed), and on copies of them
    whose rows are edited to reach the target at a known row."""
    from shield_data.training.reproduce import time_to_target

    assert "time_to_target" in seed_row and seed_row["time_to_target"] == time_to_target(run)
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
    got = time_to_target(edited(rows, last, window, 1.0, torn=True))
    assert got == {"target": 0.99, "window": window, "episode": rows[last]["episode"],
                   "env_steps": rows[last]["env_steps"], "cpu_s": rows[last]["cpu_s"], "wall_s": rows[last]["wall_s"],
                   "processes": 1}
    assert time_to_target(edited(rows, last, window - 1, 1.0)) is None  # the window is not full
    assert time_to_target(edited(rows, last, window, 0.98)) is None
    assert time_to_target(edited(rows, first, window, 0.99))["episode"] == rows[first]["episode"]
    # two processes (this log's rows, then a resumed process's with its clock from 0): wall time adds up
    got = time_to_target(edited(rows + rows, len(rows) + last, window, 1.0))
    assert got["processes"] == 2 and got["wall_s"] == pytest.approx(walls[-1] + rows[last]["wall_s"])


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


# -------------------------------------------------------------------------------- ablations and headline
def _flat(d: dict, pre: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{pre}{k}."))
        else:
            out[f"{pre}{k}"] = v
    return out


def _parsed(argv: list[str]) -> dict:
    """A command line as the real parser reads it: its config's fields, flattened."""
    import dataclasses

    from shield_data.cli import parse_args

    return _flat(dataclasses.asdict(parse_args(argv)[1]))


EXPECTED_FLIPS = {
    "ablation-noise": {"train": {"ddpg.exploration_noise": (0.0, 0.1)}},
    "ablation-prioritized": {"train": {"replay.prioritized": (False, True)}},
    "ablation-no-corrections": {"train": {"corrector": ("scripted", "none")}},
    "ablation-no-curriculum": {"train": {"curriculum.start_fraction": (0.25, 1.0)}},
    "ablation-no-offline": {"train": {"offline_steps": (2000, 0)}},
    "ablation-no-demos": {"train": {"demos": (True, False), "offline_steps": (2000, 0)}},
    "ablation-absolute-coords": {"train": {"obs_frame": ("reset", "base")}},
    "ablation-sac": {"train": {"algo": ("ddpgfd", "sac")}},
    "ablation-rlpd": {"train": {"algo": ("ddpgfd", "rlpd")}},
}


@pytest.mark.parametrize("preset", ["standard", "full"])
def test_ablations_flip_exactly_one_choice_of_their_baseline(preset, tmp_path) -> None:
    from shield_data.training.reproduce import ABLATION_BASELINE, ABLATIONS, seed_commands

    cells = {c.name: c for c in matrix(preset)}
    base = cells[ABLATION_BASELINE]
    abl = [c for c in cells.values() if c.table == "ablation" and c.kind == "train"]
    assert [c.name for c in abl] == [f"ablation-{a.name}" for a in ABLATIONS]
    moved = [c for c in cells.values() if c.table == "ablation" and c.kind == "transfer"]
    assert [(c.name, c.source, c.baseline) for c in moved] == [
        ("ablation-absolute-coords-rot45", "ablation-absolute-coords", "nist-usb-pose-ft-rot45")]
    assert set(EXPECTED_FLIPS) | {"ablation-no-goal-randomisation"} == {c.name for c in abl}
    target = base.epsilon
    for c in abl:
        assert c.kind == "train" and not c.sweep and c.baseline == ABLATION_BASELINE and c.ablation
        assert (c.seeds, c.budget, c.epsilon, c.eval_episodes) == (base.seeds, base.budget, base.epsilon,
                                                                  base.eval_episodes)
        ours, theirs = seed_commands(c, tmp_path, 1, 2), seed_commands(base, tmp_path, 1, 2)
        for step in ("collect", "convert", "train", "eval"):
            a = _parsed([t.replace(c.name, base.name) for t in ours[step]])
            b = _parsed(theirs[step])
            diff = {k: (b.get(k), a.get(k)) for k in a.keys() | b.keys() if a.get(k) != b.get(k)}
            if c.name == "ablation-no-demos" and step == "train":  # and neither --dataset nor --repo-id
                assert (a["dataset"], a["repo_id"]) == (None, None) and b["dataset"] and b["repo_id"]
                diff = {k: v for k, v in diff.items() if k not in ("dataset", "repo_id")}
            if c.name == "ablation-no-goal-randomisation":
                # trained at epsilon 0 (the demonstrations and the run), evaluated at the target
                want = {"epsilon": (target, (0.0,) * 4)} if step in ("collect", "train") else {}
            else:
                want = EXPECTED_FLIPS[c.name].get(step, {})
            assert diff == want, (c.name, step, diff)
        assert ours["eval"][ours["eval"].index("--epsilon") + 1] == ",".join(repr(float(e)) for e in target)
        assert len(ours["train"]) == len(set(t for t in ours["train"] if t.startswith("--"))) + \
            sum(not t.startswith("--") for t in ours["train"])  # no option named twice
    assert not [c for c in matrix("quick") if c.table in ("ablation", "headline")]


def test_with_flags_replaces_or_appends() -> None:
    from shield_data.training.reproduce import with_flags

    argv = ["train", "--offline-steps", "2000", "--seed", "1"]
    assert with_flags(argv, ("--offline-steps", "0")) == ["train", "--offline-steps", "0", "--seed", "1"]
    assert with_flags(argv, ("--replay.prioritized",)) == [*argv, "--replay.prioritized"]
    with pytest.raises(ConfigError):
        with_flags(argv, ("0",))


def test_headline_cell_and_new_fields_round_trip() -> None:
    from shield_data.training.reproduce import (
        DEMO_SEED,
        HEADLINE_EPISODES,
        HEADLINE_SEED,
        HEADLINE_SOURCE,
        Cell,
    )
    from shield_data.training.system.run import TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET

    for preset in ("standard", "full"):
        cells = matrix(preset)
        head = [c for c in cells if c.kind == "headline"]
        assert len(head) == 1 and head[0].source == HEADLINE_SOURCE and head[0].table == "headline"
        src = next(c for c in cells if c.name == HEADLINE_SOURCE)
        assert (head[0].epsilon, head[0].task, head[0].modality, head[0].condition, head[0].robot) == (
            src.epsilon, src.task, src.modality, src.condition, src.robot)
        assert head[0].headline_episodes == HEADLINE_EPISODES[preset]
        for c in cells:
            assert Cell.from_json(json.loads(json.dumps(c.to_json()))) == c
    assert HEADLINE_EPISODES["full"] >= 100_000
    seeds = {s for c in matrix("full") for s in c.seeds}
    others = {EVAL_SEED, 0} | {s + o for s in seeds for o in (TRAIN_SEED_OFFSET, VALIDATION_SEED_OFFSET, 0)} | {
        DEMO_SEED + s for s in seeds}
    assert not others & set(range(HEADLINE_SEED, HEADLINE_SEED + 100))
    # a Table I cell's record is what it was before these fields existed (finished results stay valid)
    assert not {"ablation", "baseline", "train_flags", "train_epsilon", "source", "headline_episodes"} & set(
        matrix("quick")[1].to_json())


def test_the_demonstrations_off_cell_collects_nothing(tmp_path) -> None:
    """Its seeds run train (``--no-demos``) and eval only: no collect, no convert, no dataset."""
    from shield_data.training.reproduce import _Steps, _train_seed

    cell = next(c for c in matrix("standard") if c.name == "ablation-no-demos")
    calls: list = []
    evaluate = _fake_eval(calls)

    def cli(argv: list[str]) -> int:
        if argv[0] != "train":
            rc = evaluate(argv)
            path = pathlib.Path(argv[argv.index("--out") + 1])
            path.write_text(json.dumps({**json.loads(path.read_text()), "insertion_time_s": {"mean": 2.0}}))
            return rc
        calls.append(argv)
        run = pathlib.Path(argv[argv.index("--out") + 1])
        run.mkdir(parents=True)
        (run / "train_log.jsonl").write_text(json.dumps({"phase": "online", "episode": 0, "success": False}) + "\n")
        summary = dict.fromkeys(("selected_actor", "stop", "stop_reason"), "x") | dict.fromkeys(
            ("selected_success", "corrections", "correction_steps", "cpu_s", "wall_s", "online_episodes",
             "env_steps"), 0)
        (run / "config.json").write_text(json.dumps({"summary": summary, "train": {}}))
        return 0

    steps = _Steps(cli, cell)
    row = _train_seed(steps, cell, tmp_path, 1, 1)
    assert [a[0] for a in calls] == ["train", "eval"] and "--no-demos" in calls[0] and "--dataset" not in calls[0]
    assert [c["step"] for c in steps.commands] == ["train seed 1", "eval seed 1"]
    assert not (tmp_path / "dataset_1").exists() and row["n"] == cell.eval_episodes


def _fake_eval(calls: list):
    """A stand-in for the eval verb: records the command and writes the fields of a RESULTS.json
    (``evaluate.evaluate_policy``) that the headline reads."""
    def cli(argv: list[str]) -> int:
        calls.append(argv)
        assert argv[0] == "eval"
        n, seed = int(argv[argv.index("--episodes") + 1]), int(argv[argv.index("--seed") + 1])
        k = n - 1
        per = [{"index": i, "success": i > 0, "time_s": 2.0, "sim_fault": False} for i in range(n)]
        pathlib.Path(argv[argv.index("--out") + 1]).write_text(json.dumps({
            "episodes": n, "successes": k, "success_rate": k / n, "wilson95": list(wilson_interval(k, n)),
            "seed": seed, "sim_faults": 0, "per_episode": per}))
        return 0
    return cli


def test_headline_waits_for_its_source_then_runs_chunk_by_chunk(tmp_path) -> None:
    from shield_data.training.reproduce import (
        HEADLINE_CHUNK,
        HEADLINE_SEED,
        HEADLINE_SOURCE,
        reproduce,
        run_cell,
    )

    name = f"headline-{HEADLINE_SOURCE}"
    cfg = ReproduceConfig(standard=True, out=tmp_path, cells=(name,), workers=1)
    calls: list = []
    rep = reproduce(cfg, cli=_fake_eval(calls))
    assert calls == [] and rep["unfinished"] == [name] and rep["run"] == []
    (tmp_path / "cells").mkdir(exist_ok=True)
    src = _cell_result(HEADLINE_SOURCE, next(c for c in matrix("standard") if c.name == HEADLINE_SOURCE).to_json(),
                       499, [None, None, None])
    src["eval"]["policy_id"], src["selected_seed"] = "ddpgfd:run_2", 2
    src["policy_dir"] = f"policies/{HEADLINE_SOURCE}"
    (tmp_path / "cells" / f"{HEADLINE_SOURCE}.json").write_text(json.dumps(src))
    rep = reproduce(cfg, cli=_fake_eval(calls))
    assert rep["run"] == [name] and len(calls) == 1  # standard: one chunk of 10,000
    argv = calls[0]
    assert argv[argv.index("--policy") + 1] == str(tmp_path / "policies" / HEADLINE_SOURCE)
    assert argv[argv.index("--seed") + 1] == str(HEADLINE_SEED) and "--workers" in argv

    # more than one chunk; a killed run redoes only its unfinished chunk
    cell = dataclasses_replace(next(c for c in cfg.matrix()), headline_episodes=2 * HEADLINE_CHUNK + 7)
    out2 = tmp_path / "two"
    (out2 / "cells").mkdir(parents=True)
    shutil.copy(tmp_path / "cells" / f"{HEADLINE_SOURCE}.json", out2 / "cells")
    calls.clear()
    res = run_cell(cell, out2, _fake_eval(calls), workers=2)
    assert [int(a[a.index("--episodes") + 1]) for a in calls] == [HEADLINE_CHUNK, HEADLINE_CHUNK, 7]
    assert [int(a[a.index("--seed") + 1]) for a in calls] == [HEADLINE_SEED + i for i in range(3)]
    h = res["headline"]
    assert (h["successes"], h["episodes"]) == (2 * HEADLINE_CHUNK + 7 - 3, 2 * HEADLINE_CHUNK + 7)
    assert h["wilson95"] == list(wilson_interval(h["successes"], h["episodes"]))
    assert h["source_selected_seed"] == 2 and h["policy"] == f"policies/{HEADLINE_SOURCE}"
    (out2 / "work" / name / "eval_001.json").unlink()
    calls.clear()
    assert run_cell(cell, out2, _fake_eval(calls), workers=2)["headline"] == h
    assert len(calls) == 1 and calls[0][calls[0].index("--seed") + 1] == str(HEADLINE_SEED + 1)

    # the line in tables.md and the row in summary.json
    from shield_data.training.reproduce import render_headline, summary_rows

    rows = summary_rows([res])
    assert rows[0]["table"] == "headline" and rows[0]["episodes"] == 2 * HEADLINE_CHUNK + 7
    assert "## Headline cell" in (tmp_path / "tables.md").read_text()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert [r["table"] for r in summary] == ["table1", "headline"] and summary[1]["episodes"] == 10_000
    line = render_headline(rows)
    assert format_rate(h["successes"], h["episodes"], h["wilson95"]) in line and HEADLINE_SOURCE in line


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)


def _cell_result(name: str, spec: dict, k: int, times: list) -> dict:
    """A finished training cell's result as run_cell writes it (the fields summary_rows reads)."""
    seeds = [{"seed": s, "k": k, "n": 500, "validation_success": 1.0, "corrections": 3, "cpu_s": 480.0,
              "online_episodes": 900, "stop": "target", "env_steps": 90_000, "wall_s": 500.0,
              "time_to_target": t} for s, t in enumerate(times)]
    return {"name": name, "kind": "train", "table": spec["table"], "cell": spec,
            "eval": {"successes": k, "episodes": 500, "wilson95": list(wilson_interval(k, 500)), "seed": EVAL_SEED,
                     "success_rate": k / 500, "task": spec["task"], "condition": spec["condition"],
                     "policy": f"policies/{name}"},
            "seeds": seeds, "selected_seed": 0, "worst_seed": {"seed": 1, "k": k - 5, "n": 500},
            "best_seed": {"seed": 0, "k": k, "n": 500}, "corrections": [3] * len(times), "commands": [],
            "resumed": []}


def test_ablation_table(tmp_path) -> None:
    from shield_data.training.reproduce import (
        ABLATION_BASELINE,
        ABLATIONS_NOT_BUILT,
        render_ablations,
        render_tables,
        summary_rows,
    )

    cells = {c.name: c for c in matrix("standard")}
    hit = {"target": 0.99, "window": 100, "episode": 612, "env_steps": 61_234, "cpu_s": 300.0, "wall_s": 412.4,
           "processes": 1}
    results = [_cell_result("ablation-noise", cells["ablation-noise"].to_json(), 480, [None, hit, None]),
               _cell_result(ABLATION_BASELINE, cells[ABLATION_BASELINE].to_json(), 499, [hit, hit, hit])]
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
    assert "ablation" not in render_table1(rows) and "ablation" not in render_readme_table(rows)


# ------------------------------------------------------------------------------------------------- Ray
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
    from shield_data.training import reproduce as rp

    out = tmp_path / "ray"  # one training seed: the cell's path is the same, at half the cost
    argv = ["reproduce", "--quick", "--seeds", "0", "--out", str(out), "--workers", "2", "--executor", "ray"]

    # the cells run as Ray tasks: a run_cell that fails in this process is never called (the tasks' workers
    # import their own)
    def not_here(*args, **kw):
        raise AssertionError("a cell ran in the driver's process")

    monkeypatch.setattr(rp, "run_cell", not_here)
    assert main(argv) == 0
    assert "cells: 2 run, 0 skipped" in capsys.readouterr().out
    files = _files(out)
    assert set(files) == {f"cells/{BASELINE}.json", f"cells/{CELL}.json", f"policies/{CELL}/config.json",
                          f"policies/{CELL}/actor.safetensors", f"sweeps/{BASELINE}.json", f"sweeps/{BASELINE}.png",
                          f"sweeps/{CELL}.json", f"sweeps/{CELL}.png", "plots/sweep_nist-usb.png",
                          "plots/cycle_time.png", "summary.json", "tables.md", "commands.md"}
    cell = json.loads((out / "cells" / f"{CELL}.json").read_text())
    assert [s["seed"] for s in cell["seeds"]] == [0] and cell["resumed"] == [] and cell["steps_run"] == 5
    # every step ran with the local executor inside its cell's task, as the recorded commands say
    fresh = rp.seed_commands(matrix("quick", seeds=[0])[1], out.resolve() / "work" / CELL, 0, 1)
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
    assert _files(out) == files

    # a cell stopped before its last step resumes there in its Ray task: only its held-out eval runs again
    (out / "cells" / f"{CELL}.json").unlink()
    (out / "work" / CELL / "eval_0.json").unlink()
    assert main(argv) == 0
    assert "cells: 1 run, 1 skipped" in capsys.readouterr().out
    again = json.loads((out / "cells" / f"{CELL}.json").read_text())
    assert again["steps_run"] == 1 and again["seeds"] == cell["seeds"]


def test_the_45_degree_cell_tests_the_trained_actors_untouched(tmp_path) -> None:
    """A rot45 cell trains nothing: each seed's actor of the perturbation cell, evaluated at the new location
    on the held-out seeds; the seed shipped is the source's (chosen without these episodes)."""
    from shield_data.training.reproduce import ReproduceError, run_cell, summary_rows

    cells = {c.name: c for c in matrix("standard")}
    cell = cells["nist-usb-pose-ft-rot45"]
    with pytest.raises(ReproduceError, match="nist-usb-pose-ft-perturbation.*not finished"):
        run_cell(cell, tmp_path, _fake_eval([]))
    src = _cell_result(CELL, cells[CELL].to_json(), 499, [None, None, None])
    src["selected_seed"], src["policy_dir"] = 2, f"policies/{CELL}"
    (tmp_path / "cells").mkdir()
    (tmp_path / "cells" / f"{CELL}.json").write_text(json.dumps(src))
    with pytest.raises(ReproduceError, match="seed 0 run is missing"):
        run_cell(cell, tmp_path, _fake_eval([]))
    for s in (0, 1, 2):
        (tmp_path / "work" / CELL / f"run_{s}").mkdir(parents=True)
        (tmp_path / "work" / CELL / f"run_{s}" / "config.json").write_text("{}")
    calls: list = []
    evaluate = _fake_eval(calls)

    def cli(argv: list[str]) -> int:
        if "--sweep" in argv:
            calls.append(argv)
            sweep = {"largest_solved_m": 0.004, "attempts": 10, "max_offset_m": 0.01}
            pathlib.Path(argv[argv.index("--out") + 1]).write_text(json.dumps(sweep))
            return 0
        rc = evaluate(argv)
        path = pathlib.Path(argv[argv.index("--out") + 1])
        path.write_text(json.dumps({**json.loads(path.read_text()), "insertion_time_s": {"mean": 2.0},
                                    "policy": "ddpgfd:x"}))
        return rc

    res = run_cell(cell, tmp_path, cli, workers=1)
    evals = [a for a in calls if "--sweep" not in a]
    assert [a[a.index("--policy") + 1] for a in evals] == [str(tmp_path / "work" / CELL / f"run_{s}") for s in (0, 1, 2)]
    assert all(a[a.index("--condition") + 1] == "rot45" and a[a.index("--seed") + 1] == str(EVAL_SEED) for a in evals)
    assert not [a for a in calls if a[0] == "train"] and not (tmp_path / "policies" / cell.name).exists()
    assert res["selected_seed"] == 2 and res["policy_dir"] == f"policies/{CELL}"
    assert [(r["seed"], r["k"], r["trained_at"]) for r in res["seeds"]] == [(s, 499, "perturbation") for s in (0, 1, 2)]
    assert res["sweep"]["trained"]["largest_solved_m"] == 0.004
    row = summary_rows([res])[0]
    assert (row["condition"], row["trained_at"], row["successes"]) == ("rot45", CELL, 499)
    calls.clear()
    run_cell(cell, tmp_path, cli, workers=1)
    assert calls == []  # finished evals and sweep are not redone
