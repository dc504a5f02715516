"""Markdown from the summary rows and cells: ``tables.md`` (Table I, key-lock, the headline cell, the vendor
comparison, the ablations, every training seed) and ``commands.md`` (every step's command line)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from shield_data.experiments.matrix import (
    ABLATIONS,
    ABLATIONS_NOT_BUILT,
    EVAL_SEED,
    HEADLINE_SEED,
    TABLE1_CONDITIONS,
    TABLE1_MODALITIES,
    TABLE1_TASKS,
)


def _digits(n: int) -> int:
    return 1 if n < 1000 else 2 if n < 100_000 else 3


def format_rate(k: int, n: int, wilson: Sequence[float] | None = None) -> str:
    """``k/n, p% [lo, hi]`` with the Wilson 95% interval (one decimal below 1,000 episodes, two from there)."""
    from shield_data.training.evaluate import wilson_interval  # lazily: it imports the simulator

    lo, hi = wilson if wilson is not None else wilson_interval(k, n)
    d = _digits(n)
    p = 100 * k / n if n else 0.0
    return f"{k}/{n}, {p:.{d}f}% [{100 * lo:.{d}f}, {100 * hi:.{d}f}]"


def _entry(row: dict[str, Any]) -> str:
    w = row["worst_seed"]
    text = f"{format_rate(row['successes'], row['episodes'], row['wilson95'])} (seed {row['selected_seed']})"
    if len(row["train_seeds"]) > 1:
        text += f"; worst seed {w['seed']}: {w['k']}/{w['n']}"
    return text


def mm(v: float | None) -> str:
    """An offset in m as ``x.xx mm`` (``—`` for none)."""
    return "—" if v is None else f"{1e3 * v:.2f} mm"


def setting(rows: list[dict[str, Any]]) -> str:
    """The rows' robots and sensor noise, in words."""
    settings = sorted({(r["robot"], r["sensor_noise"]) for r in rows})
    return "; ".join(f"{robot}, sensor noise {'on' if noise else 'off'}" for robot, noise in settings)


def render_table1(rows: list[dict[str, Any]]) -> str:
    """The paper's Table I layout: a row per connector x modality, a column per condition; each entry the
    selected actor's held-out k/n, % and Wilson 95% interval, and the worst training seed."""
    t1 = [r for r in rows if r["table"] == "table1"]
    if not t1:
        return ""
    conds = [c for c in TABLE1_CONDITIONS if any(r["condition"] == c for r in t1)]
    conds += sorted({r["condition"] for r in t1} - set(conds))
    keys = list(dict.fromkeys((r["task"], r["modality"]) for r in sorted(
        t1, key=lambda r: (_order(TABLE1_TASKS, r["task"]), _order(TABLE1_MODALITIES, r["modality"])))))
    by = {(r["task"], r["modality"], r["condition"]): r for r in t1}
    lines = ["| connector | modality | " + " | ".join(conds) + " |", "|---|---|" + "---|" * len(conds)]
    for task, mod in keys:
        cells = [_entry(by[(task, mod, c)]) if (task, mod, c) in by else "—" for c in conds]
        lines.append(f"| {task} | {mod} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _order(seq: Sequence[str], v: str) -> int:
    return seq.index(v) if v in seq else len(seq)


def render_keylock(rows: list[dict[str, Any]]) -> str:
    kl = sorted((r for r in rows if r["table"] == "key-lock"), key=lambda r: r["b_mm"] or 0)
    if not kl:
        return ""
    lines = ["| b (mm) | modality | held-out | worst seed |", "|---|---|---|---|"]
    for r in kl:
        w = r["worst_seed"]
        lines.append(f"| ±{r['b_mm']:g} | {r['modality']} | {format_rate(r['successes'], r['episodes'], r['wilson95'])}"
                     f" | seed {w['seed']}: {w['k']}/{w['n']} |")
    return "\n".join(lines)


def render_sweeps(rows: list[dict[str, Any]], cells: list[dict[str, Any]]) -> str:
    """The vendor comparison: the spiral's largest solved offset and each trained actor's, per connector and
    condition, with the ratio."""
    base = [c for c in cells if c["kind"] == "baseline"]
    trained = [r for r in rows if "sweep" in r]
    if not base and not trained:
        return ""
    lines = ["| connector | condition | policy | largest solved (10/10 per point) | ratio to the spiral |",
             "|---|---|---|---|---|"]
    for c in sorted(base, key=lambda c: (_order(TABLE1_TASKS, c["cell"]["task"]), c["cell"]["condition"])):
        s = c["sweep"]["spiral"]
        lines.append(f"| {c['cell']['task']} | {c['cell']['condition']} | spiral | {mm(s.get('largest_solved_m'))} | 1 |")
    for r in sorted(trained, key=lambda r: (_order(TABLE1_TASKS, r["task"]), r["condition"], r["modality"])):
        sw = r["sweep"]
        ratio = "—" if sw["ratio"] is None else f"{sw['ratio']:.2f}"
        lines.append(f"| {r['task']} | {r['condition']} | trained {r['modality']} | "
                     f"{mm(sw['trained_largest_solved_m'])} | {ratio} |")
    return "\n".join(lines)


def _reach(s: dict[str, Any], key: str) -> str:
    if "time_to_target" not in s:
        return "not measured"
    t = s["time_to_target"]
    if t is None:
        return "did not reach"
    return f"{t['wall_s']:.0f} s" if key == "wall_s" else f"{t['env_steps']:,}"


def render_ablations(rows: list[dict[str, Any]]) -> str:
    """The ablation table: the baseline cell and each ablation (what it flips, the selected actor's
    held-out k/n with its Wilson interval, and per training seed the wall seconds and env steps at which the
    run's rolling success first reached 99% at the final level, or "did not reach"), then the ablations
    that have no cell."""
    abl = [r for r in rows if r["table"] == "ablation"]
    if not abl:
        return ""
    names = [f"ablation-{a.name}" for a in ABLATIONS]
    abl.sort(key=lambda r: _order(names, r["cell"]))
    base = {r["ablation"]["baseline"] for r in abl}
    lines = ["| cell | flips | held-out success | time to 99%, wall (per seed) | time to 99%, env steps (per seed) |",
             "|---|---|---|---|---|"]
    for r in [x for x in rows if x["cell"] in base] + abl:
        flips = r["ablation"]["choice"] if "ablation" in r else "— (baseline)"
        seeds = r["seeds"]
        lines.append(f"| {r['cell']} | {flips} | {_entry(r)} | "
                     + " / ".join(f"s{s['seed']}: {_reach(s, 'wall_s')}" for s in seeds) + " | "
                     + " / ".join(f"s{s['seed']}: {_reach(s, 'env_steps')}" for s in seeds) + " |")
    for choice, _ in ABLATIONS_NOT_BUILT:
        lines.append(f"| — | {choice} | not built (docs/reproduce.md) | — | — |")
    return "\n".join(lines)


def render_headline(rows: list[dict[str, Any]]) -> str:
    """The headline cell as one line: the source cell's selected actor on its many held-out episodes."""
    lines = []
    for r in (r for r in rows if r["table"] == "headline"):
        lines.append(f"{r['source']} (seed {r['selected_seed']}'s actor, `{r['policy']}`): "
                     f"{format_rate(r['successes'], r['episodes'], r['wilson95'])} over {r['episodes']:,} held-out "
                     f"episodes ({len(r['chunks'])} chunks, base seeds from {HEADLINE_SEED}; {r['sim_faults']} sim "
                     "faults).")
    return "\n".join(lines)


def render_seeds(rows: list[dict[str, Any]]) -> str:
    lines = ["| cell | seed | held-out | validation | corrections | CPU min | online episodes | stop |",
             "|---|---|---|---|---|---|---|---|"]
    for r in (r for r in rows if "seeds" in r):
        for s in r["seeds"]:
            mark = " (selected)" if s["seed"] == r["selected_seed"] else ""
            lines.append(f"| {r['cell']} | {s['seed']}{mark} | {format_rate(s['k'], s['n'])} | "
                         f"{100 * s['validation_success']:.1f}% | {s['corrections']} | {s['cpu_s'] / 60:.1f} | "
                         f"{s['online_episodes']} | {s['stop']} |")
    return "\n".join(lines)


def render_tables(rows: list[dict[str, Any]], cells: list[dict[str, Any]]) -> str:
    """``tables.md``: Table I, key-lock, the vendor comparison and every training seed."""
    parts = ["# Results of `shield-data reproduce`", "",
             f"Generated from `cells/*.json` ({len(cells)} finished cells; {setting(rows) or 'no training cells'}). "
             "Each entry: the selected actor's held-out k/n, % and Wilson 95% interval "
             f"(evaluation seeds from {EVAL_SEED}, never used in training or validation), and the worst training "
             "seed's held-out k/n."]
    for title, body in (("Table I", render_table1(rows)), ("Key-lock", render_keylock(rows)),
                        ("Headline cell", render_headline(rows)),
                        ("Vendor protocol: largest solved offset", render_sweeps(rows, cells)),
                        ("Ablations", render_ablations(rows)),
                        ("Training seeds", render_seeds(rows) if rows else "")):
        if body:
            parts += ["", f"## {title}", "", body]
    return "\n".join(parts) + "\n"


def render_commands(cells: list[dict[str, Any]]) -> str:
    """``commands.md``: every step's exact command line, per cell."""
    parts = ["# The commands of each cell", "",
             "Each cell's steps in order, as `shield-data reproduce` ran them (a step whose output was complete "
             "was skipped on a rerun; a killed training run continued with `shield-data train --resume RUN_DIR`)."]
    for c in cells:
        parts += ["", f"## {c['name']}", "", "```"]
        parts += [s["command"] for s in c["commands"]]
        parts += ["```"]
        if c.get("resumed"):
            parts += ["", "Resumed: " + ", ".join(c["resumed"]) + "."]
    return "\n".join(parts) + "\n"
