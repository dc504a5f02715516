"""Helpers of the ``shield-data reproduce`` tests: the quick preset's cell names, stand-ins for the eval verb and
for finished cells' results, summary rows."""

from __future__ import annotations

import json
import pathlib

from shield_data.experiments.matrix import EVAL_SEED
from shield_data.training.evaluate import wilson_interval

REPO = pathlib.Path(__file__).resolve().parents[2]
CELL = "nist-usb-pose-ft-perturbation"
BASELINE = "spiral-nist-usb-perturbation"


def summary_row(task: str, modality: str, condition: str, k: int, n: int, worst: int, *,
                table: str = "table1") -> dict:
    """A summary.json row of a training cell (the fields the tables read)."""
    return {"task": task, "modality": modality, "condition": condition, "table": table, "successes": k,
            "episodes": n, "wilson95": list(wilson_interval(k, n)), "selected_seed": 1, "train_seeds": [0, 1, 2],
            "worst_seed": {"seed": 2, "k": worst, "n": n}, "robot": "iiwa", "sensor_noise": True, "b_mm": None}


def result_files(out: pathlib.Path) -> dict[str, float]:
    """Every results file outside work/, with its modification time."""
    return {str(p.relative_to(out)): p.stat().st_mtime_ns for p in out.rglob("*")
            if p.is_file() and p.relative_to(out).parts[0] != "work"}


def fake_eval(calls: list):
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



def cell_result(name: str, spec: dict, k: int, times: list) -> dict:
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
