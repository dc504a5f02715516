"""One cell, run (or finished) step by step through the CLI: each step is skipped where its output is
complete, a killed training run continues with ``train --resume``, and the cell's result
``OUT/cells/CELL.json`` is written last.

A training cell, per training seed: collect -> convert -> train -> held-out eval; then the seed whose actor
passed the most of its own validation episodes is selected (and swept, for Table I). A transfer cell
evaluates its source cell's actors at a new location; a baseline cell sweeps the spiral; the headline cell
re-evaluates its source's selected actor chunk by chunk.
"""

from __future__ import annotations

import json
import pathlib
import shlex
import shutil
import time
from collections.abc import Callable
from typing import Any

from shield_data.experiments.commands import (
    eval_command,
    headline_commands,
    resume_command,
    seed_commands,
    sweep_command,
)
from shield_data.experiments.config import ReproduceError
from shield_data.experiments.layout import (
    POLICIES_DIR,
    POLICY_FILES,
    SWEEPS_DIR,
    WORK_DIR,
    cell_result_path,
    copy_dir,
    copy_sweep,
    read_json,
    write_if_changed,
)
from shield_data.experiments.matrix import Cell
from shield_data.training.report import read_time_to_target

Cli = Callable[[list[str]], int]
"""Runs one ``shield-data`` command line (argv after the program name); returns its exit status."""


class _Steps:
    """Runs a cell's command lines through ``cli`` and records them (``commands``: the fresh form of each
    step, ``resumed``: the steps continued from a killed attempt)."""

    def __init__(self, cli: Cli, cell: Cell) -> None:
        self.cli, self.cell = cli, cell
        self.commands: list[dict[str, Any]] = []
        self.resumed: list[str] = []
        self.ran = 0

    def record(self, step: str, argv: list[str]) -> None:
        self.commands.append({"step": step, "argv": argv, "command": shlex.join(["shield-data", *argv])})

    def run(self, step: str, argv: list[str]) -> None:
        rc = self.cli(argv)
        self.ran += 1
        if rc == 130:
            raise KeyboardInterrupt
        if rc != 0:
            raise ReproduceError(f"cell {self.cell.name}: step {step} exited with {rc}: "
                                 f"{shlex.join(['shield-data', *argv])}")

    def eval(self, label: str, argv: list[str]) -> dict[str, Any]:
        """Record and run an eval (or sweep) unless its ``--out`` JSON exists; that JSON."""
        self.record(label, argv)
        path = pathlib.Path(argv[argv.index("--out") + 1])
        if not path.exists():
            self.run(label, argv)
        return read_json(path)


def _train_seed(steps: _Steps, cell: Cell, work: pathlib.Path, seed: int, workers: int) -> dict[str, Any]:
    """collect -> convert -> train -> held-out eval of one training seed, each step skipped where its output
    is complete; returns the seed's row."""
    ds, run, ev = work / f"dataset_{seed}", work / f"run_{seed}", work / f"eval_{seed}.json"
    logs = work / f"demo_logs_{seed}"
    cmds = seed_commands(cell, work, seed, workers)
    collect, convert, train, evaluate = cmds["collect"], cmds["convert"], cmds["train"], cmds["eval"]
    for name, argv in (("collect", collect), ("convert", convert), ("train", train), ("eval", evaluate)):
        if cell.demos or name not in ("collect", "convert"):
            steps.record(f"{name} seed {seed}", argv)
    if cell.demos and not ds.exists():
        if logs.exists():  # a collect killed part way: its logs are redone (the dataset is built from all)
            shutil.rmtree(logs)
        steps.run(f"collect seed {seed}", collect)
        steps.run(f"convert seed {seed}", convert)
    cfg_path = run / "config.json"
    if not (cfg_path.is_file() and "summary" in read_json(cfg_path)):
        if (run / "checkpoint" / "state.json").is_file():
            steps.resumed.append(f"train seed {seed}")
            steps.run(f"train seed {seed} (resumed)", resume_command(run))
        else:
            if run.exists():  # killed before its first checkpoint: nothing to continue
                shutil.rmtree(run)
            steps.run(f"train seed {seed}", train)
    summary = read_json(cfg_path)["summary"]
    if not ev.exists():
        steps.run(f"eval seed {seed}", evaluate)
    r = read_json(ev)
    return {"seed": seed, "k": r["successes"], "n": r["episodes"], "success_rate": r["success_rate"],
            "wilson95": r["wilson95"], "insertion_time_s": r["insertion_time_s"],
            "validation_success": summary["selected_success"], "selected_actor": summary["selected_actor"],
            "corrections": summary["corrections"], "correction_steps": summary["correction_steps"],
            "cpu_s": summary["cpu_s"], "wall_s": summary["wall_s"], "online_episodes": summary["online_episodes"],
            "env_steps": summary["env_steps"], "stop": summary["stop"], "stop_reason": summary["stop_reason"],
            "time_to_target": read_time_to_target(run)}


def _sweep(steps: _Steps, cell: Cell, policy: str, path: pathlib.Path, label: str) -> dict[str, Any]:
    argv = sweep_command(cell, policy, path)
    steps.record(label, argv)
    if not path.exists():
        png = path.with_suffix(".png")
        if png.exists():  # a sweep killed between its JSON and its plot never gets here; a stray plot might
            png.unlink()
        steps.run(label, argv)
    return read_json(path)


def _select(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The shipped seed: the highest success on its own validation episodes (never the held-out ones, which
    would bias the reported figure), then the lowest seed."""
    return sorted(rows, key=lambda r: (-r["validation_success"], r["seed"]))[0]


def run_cell(cell: Cell, out: pathlib.Path, cli: Cli, *, workers: int = 1) -> dict[str, Any]:
    """Run (or finish) one cell and write its result ``OUT/cells/CELL.json`` last; returns the result."""
    out = pathlib.Path(out)
    work = out / WORK_DIR / cell.name
    work.mkdir(parents=True, exist_ok=True)
    steps = _Steps(cli, cell)
    t0 = time.monotonic()
    result: dict[str, Any] = {"name": cell.name, "kind": cell.kind, "table": cell.table, "cell": cell.to_json()}
    if cell.kind == "baseline":
        sweep = _sweep(steps, cell, "spiral", work / "sweep_spiral.json", "sweep spiral")
        result["sweep"] = {"spiral": sweep}
        copy_sweep(work / "sweep_spiral.json", out / SWEEPS_DIR / f"{cell.name}.json")
    elif cell.kind == "headline":
        result["headline"] = _headline(steps, cell, out, work, workers)
    else:
        if cell.kind == "transfer":
            src, runs, rows = _transfer(steps, cell, out, work, workers)
            sel, policy_dir = src["selected_seed"], src["policy_dir"]
            selection = f"{cell.source}'s (chosen at the trained location, never on these episodes)"
        else:
            rows = [_train_seed(steps, cell, work, s, workers) for s in cell.seeds]
            runs = {r["seed"]: work / f"run_{r['seed']}" for r in rows}
            sel, policy_dir = _select(rows)["seed"], f"{POLICIES_DIR}/{cell.name}"
            selection = "highest success on the run's own validation episodes, then the lowest seed"
        ev = read_json(work / f"eval_{sel}.json")
        per = ev.pop("per_episode")
        ev["policy_id"], ev["policy"] = ev["policy"], policy_dir
        worst = min(rows, key=lambda r: (r["success_rate"], r["seed"]))
        best = max(rows, key=lambda r: (r["success_rate"], -r["seed"]))
        result.update({"seeds": rows, "selected_seed": sel, "selection": selection,
                       "eval": ev, "insertion_times_s": [o["time_s"] for o in per if o["success"]],
                       "worst_seed": {k: worst[k] for k in ("seed", "k", "n", "success_rate", "wilson95")},
                       "best_seed": {k: best[k] for k in ("seed", "k", "n", "success_rate", "wilson95")},
                       "corrections": [r["corrections"] for r in rows], "policy_dir": policy_dir})
        if cell.sweep:
            sweep = _sweep(steps, cell, str(runs[sel]), work / "sweep_trained.json", "sweep trained")
            result["sweep"] = {"trained": sweep}
            copy_sweep(work / "sweep_trained.json", out / SWEEPS_DIR / f"{cell.name}.json")
        if cell.kind != "transfer":
            copy_dir(runs[sel], out / POLICIES_DIR / cell.name, POLICY_FILES)
    result.update({"commands": steps.commands, "resumed": steps.resumed, "steps_run": steps.ran,
                   "wall_s": time.monotonic() - t0})
    write_if_changed(cell_result_path(out, cell.name), json.dumps(result, indent=1))
    return result


def _source_result(cell: Cell, out: pathlib.Path, what: str) -> dict[str, Any]:
    """The finished result of the cell ``cell`` builds on (``cell.source``); ``what``: what it does with it."""
    assert cell.source is not None
    path = cell_result_path(out, cell.source)
    if not path.is_file():
        raise ReproduceError(f"cell {cell.name}: {what}; that cell is not finished ({path}): run it first")
    return read_json(path)


def _transfer(steps: _Steps, cell: Cell, out: pathlib.Path, work: pathlib.Path,
              workers: int) -> tuple[dict[str, Any], dict[int, pathlib.Path], list[dict[str, Any]]]:
    """Each training seed of the source cell, its actor evaluated at this cell's location on the same held-out
    seeds; returns the source's result, its run directories by seed and the seed rows (the source's training
    figures, this location's k/n)."""
    src = _source_result(cell, out, f"tests {cell.source}'s actors at the {cell.condition} location")
    runs, rows = {}, []
    for r in src["seeds"]:
        s = r["seed"]
        run = out / WORK_DIR / cell.source / f"run_{s}"
        if not (run / "config.json").is_file():
            raise ReproduceError(f"cell {cell.name}: {cell.source}'s seed {s} run is missing ({run}); the work/ "
                                 "directory of these results holds it")
        e = steps.eval(f"eval seed {s}", eval_command(cell, run, work / f"eval_{s}.json", workers))
        runs[s] = run
        rows.append({**r, "k": e["successes"], "n": e["episodes"], "success_rate": e["success_rate"],
                     "wilson95": e["wilson95"], "insertion_time_s": e["insertion_time_s"],
                     "trained_at": src["cell"]["condition"]})
    return src, runs, rows


def _headline(steps: _Steps, cell: Cell, out: pathlib.Path, work: pathlib.Path, workers: int) -> dict[str, Any]:
    """Re-evaluate the source cell's selected actor chunk by chunk (a finished chunk is never redone); the
    pooled k/n and its Wilson interval."""
    from shield_data.training.evaluate import wilson_interval  # lazily: it imports the simulator

    src = _source_result(cell, out, f"re-evaluates {cell.source}'s selected actor")
    chunks, times, faults = [], [], 0
    for c, argv in enumerate(headline_commands(cell, out, work, workers)):
        r = steps.eval(f"eval chunk {c}", argv)
        chunks.append({"seed": r["seed"], "k": r["successes"], "n": r["episodes"], "wilson95": r["wilson95"]})
        times += [o["time_s"] for o in r["per_episode"] if o["success"]]
        faults += int(r["sim_faults"])
    k, n = sum(c["k"] for c in chunks), sum(c["n"] for c in chunks)
    return {"source": cell.source, "source_selected_seed": src["selected_seed"], "policy": src["policy_dir"],
            "policy_id": src["eval"].get("policy_id"), "successes": k, "episodes": n,
            "success_rate": k / n if n else 0.0, "wilson95": list(wilson_interval(k, n)), "sim_faults": faults,
            "insertion_time_s": {"mean": sum(times) / len(times) if times else None,
                                 "median": sorted(times)[len(times) // 2] if times else None},
            "epsilon": list(cell.epsilon), "chunks": chunks}
