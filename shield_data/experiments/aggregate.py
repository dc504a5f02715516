"""The finished cells as rows: ``summary.json``, one object per table row (a training, transfer, ablation or
headline cell); the tables, the plots and the README's section are rendered from these rows."""

from __future__ import annotations

from typing import Any

from shield_data.experiments.matrix import HEADLINE_SEED


def summary_rows(cells: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One object per table row: the selected actor's held-out RESULTS.json fields (without per_episode) plus
    the cell's modality, condition, robot, training seeds and epsilon, the worst and best seeds, the
    corrections per seed and the vendor sweep figures (the trained actor's and the spiral's)."""
    spirals = {(c["cell"]["task"], c["cell"]["condition"], c["cell"]["robot"], c["cell"]["sensor_noise"]):
               c["sweep"]["spiral"] for c in cells if c["kind"] == "baseline"}
    rows = []
    for c in (c for c in cells if c["kind"] in ("train", "transfer")):
        spec = c["cell"]
        row = dict(c["eval"])
        row.update({"cell": c["name"], "table": c["table"], "modality": spec["modality"],
                    "condition": spec["condition"], "robot": spec["robot"], "sensor_noise": spec["sensor_noise"],
                    "train_seeds": spec["seeds"], "epsilon": spec["epsilon"],
                    "epsilon_source": spec["epsilon_source"], "b_mm": spec.get("b_mm"),
                    "selected_seed": c["selected_seed"], "worst_seed": c["worst_seed"], "best_seed": c["best_seed"],
                    "seeds": [{**{k: r[k] for k in ("seed", "k", "n", "validation_success", "corrections", "cpu_s",
                                                    "online_episodes", "stop")},
                               **({"env_steps": r["env_steps"], "wall_s": r["wall_s"],
                                   "time_to_target": r["time_to_target"]} if "time_to_target" in r else {})}
                              for r in c["seeds"]],
                    "corrections": c["corrections"]})
        if c["kind"] == "transfer":
            row["trained_at"] = spec["source"]
        if spec.get("ablation"):
            row["ablation"] = {"choice": spec["ablation"], "baseline": spec["baseline"],
                               "train_flags": spec.get("train_flags", []), "train_epsilon": spec.get("train_epsilon"),
                               "corrector": spec["corrector"]}
        spiral = spirals.get((spec["task"], spec["condition"], spec["robot"], spec["sensor_noise"]))
        trained = c.get("sweep", {}).get("trained")
        if trained is not None:
            s = spiral.get("largest_solved_m") if spiral else None
            t = trained.get("largest_solved_m")
            row["sweep"] = {"trained_largest_solved_m": t, "spiral_largest_solved_m": s,
                            "ratio": (t or 0.0) / s if s else None, "attempts": trained["attempts"],
                            "max_offset_m": trained["max_offset_m"]}
        rows.append(row)
    for c in (c for c in cells if c["kind"] == "headline"):
        spec, h = c["cell"], c["headline"]
        rows.append({**{k: h[k] for k in ("successes", "episodes", "success_rate", "wilson95", "sim_faults",
                                          "insertion_time_s", "epsilon", "policy", "policy_id", "chunks")},
                     "cell": c["name"], "table": "headline", "task": spec["task"], "modality": spec["modality"],
                     "condition": spec["condition"], "robot": spec["robot"], "sensor_noise": spec["sensor_noise"],
                     "train_seeds": spec["seeds"], "source": h["source"], "selected_seed": h["source_selected_seed"],
                     "seed": HEADLINE_SEED})
    return rows
