"""Model cards: fill ``cards/model_card.md`` from a training run directory and write it as its ``README.md``.

The card reports what the run's own files say: config.json (task, modality, inputs, budget, summary) and
any evaluation results given or found in the run directory (``RESULTS*.json``, the ``eval --out`` schema).
"""

from __future__ import annotations

import json
import pathlib
from typing import Any

from shield_data.card_templates import card_template
from shield_data.files import write_atomic
from shield_data.training.run_dir import RunDir

__all__ = ["model_card_fields", "render_model_card", "write_model_card"]


ALGORITHMS = {"ddpgfd": "DDPGfD", "sac": "SAC (LeRobot's)", "rlpd": "RLPD-style SAC (LeRobot's)"}
"""The card's name of each ``--algo`` a run records."""


def _seconds(v: float | None) -> str:
    return "–" if v is None else f"{v:.2f} s"


def _results_table(results: list[dict[str, Any]]) -> str:
    rows = ["| policy | task | condition | k/n | success | Wilson 95% | mean time | median time |",
            "|---|---|---|---|---|---|---|---|"]
    for r in results:
        t = r.get("insertion_time_s") or {}
        lo, hi = r.get("wilson95", [0.0, 1.0])
        rows.append(f"| {r.get('policy', '?')} | {r.get('task', '?')} | {r.get('condition', 'perturbation')} | "
                    f"{r.get('successes')}/{r.get('episodes')} | {100 * r.get('success_rate', 0.0):.1f}% | "
                    f"[{100 * lo:.1f}, {100 * hi:.1f}]% | {_seconds(t.get('mean'))} | {_seconds(t.get('median'))} |")
    return "\n".join(rows)


def _found_results(run: pathlib.Path) -> list[dict[str, Any]]:
    out = []
    for p in sorted(run.glob("RESULTS*.json")):
        try:
            r = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if {"successes", "episodes", "success_rate"} <= set(r):
            out.append(r)
    return out


def model_card_fields(run: pathlib.Path, results: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The figures a model card reports, from the run's config.json and evaluation results."""
    from shield_data.sim_collect.tasks import get_task

    run = pathlib.Path(run)
    cfg = RunDir(run).run_config()
    train = cfg.get("train", {})
    summ = cfg.get("summary") or {}
    names = cfg.get("obs_names") or cfg.get("state_names") or []
    inputs = [names[i] for i in cfg.get("obs_indices", []) if i < len(names)]
    n_vae = sum(n.startswith("vae_") for n in inputs)
    shown = [n for n in inputs if not n.startswith("vae_")] + ([f"{n_vae} VAE features"] if n_vae else [])
    task = cfg.get("task", "?")
    try:
        description = get_task(task).description
    except Exception:  # noqa: BLE001 - a card of a run from another version still renders
        description = "unknown task"
    results = list(results or []) or _found_results(run)
    counts = summ.get("replay_source_counts") or {}
    vae = ""
    if cfg.get("vae"):
        try:
            vcfg = json.loads((run / cfg["vae"] / "vae.json").read_text())["vae"]
            vae = f"frozen beta-VAE latent means (latent {vcfg['latent']}, beta {vcfg['beta']}, {vcfg['steps']} steps)"
        except (OSError, ValueError, KeyError):
            vae = "frozen beta-VAE latent means"
    algo = {"ddpgfd": "ddpg"}.get(cfg.get("algo", "ddpgfd"), cfg.get("algo"))  # its learner config's key
    hyper = {"algo": cfg.get("algo", "ddpgfd"), algo: cfg.get(algo), "curriculum": train.get("curriculum"),
             "updates_per_step": train.get("updates_per_step"), "seed": train.get("seed"),
             "epsilon": train.get("epsilon")}
    return {
        "task": task, "task_description": description, "condition": cfg.get("condition", "perturbation"),
        "modality": cfg.get("modality", "?"), "modality_tag": cfg.get("modality", "custom"),
        "inputs": ", ".join(shown) or "?", "actions": ", ".join(cfg.get("action_names", [])),
        "vision": vae or "none", "dataset": train.get("dataset", "?"),
        "offline_steps": train.get("offline_steps", "?"), "online_episodes": summ.get("online_episodes", "?"),
        "online_successes": summ.get("online_successes", "?"), "learner_steps": cfg.get("learner_steps", "?"),
        "replay": (f"{summ.get('replay_size')} transitions (" + ", ".join(f"{k} {v}" for k, v in counts.items())
                   + ")") if summ else "?",
        "stop_reason": summ.get("stop_reason", "training did not finish"),
        "selected_actor": summ.get("selected_actor", "last checkpoint"),
        "evaluation": _results_table(results) if results else (
            "Not evaluated yet: `shield-data eval --policy RUN_DIR --out RUN_DIR/RESULTS.json`, then "
            "`shield-data card RUN_DIR` to put the results here."),
        "algo": hyper["algo"], "algorithm": ALGORITHMS.get(hyper["algo"], hyper["algo"]),
        "hyper": json.dumps(hyper, indent=1), "vae_files": ", `vae/` (the frozen encoder)" if cfg.get("vae") else "",
    }


def render_model_card(run: pathlib.Path, results: list[dict[str, Any]] | None = None) -> str:
    return card_template("model_card.md").format(**model_card_fields(run, results))


def write_model_card(run: pathlib.Path, results: list[dict[str, Any]] | None = None) -> pathlib.Path:
    """Write the filled card as the run's ``README.md`` (replacing an earlier card of the same run)."""
    run = pathlib.Path(run)
    text = render_model_card(run, results)
    write_atomic(run / "README.md", text)
    return run / "README.md"
