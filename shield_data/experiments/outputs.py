"""The derived outputs of a results directory, from ``OUT/cells/*.json`` alone: ``summary.json``, ``tables.md``,
``commands.md``, ``plots/`` (and the README's blocks); each is rewritten only where its content changed."""

from __future__ import annotations

import json
import pathlib

from shield_data.experiments.aggregate import summary_rows
from shield_data.experiments.layout import COMMANDS, PLOTS_DIR, SUMMARY, TABLES, load_cells, write_if_changed
from shield_data.experiments.plots import plot_cycle_times, plot_sweeps
from shield_data.experiments.readme_block import update_readme
from shield_data.experiments.tables import render_commands, render_tables


def write_outputs(out: pathlib.Path, *, readme: pathlib.Path | None = None) -> dict[str, str]:
    """summary.json, tables.md, commands.md and plots/ from ``out/cells/*.json`` (and the README's blocks);
    each is rewritten only if its content changed. Returns {output: path}."""
    out = pathlib.Path(out)
    cells = load_cells(out)
    rows = summary_rows(cells)
    paths = {"summary": out / SUMMARY, "tables": out / TABLES, "commands": out / COMMANDS,
             "cycle_time": out / PLOTS_DIR / "cycle_time.png"}
    write_if_changed(paths["summary"], json.dumps(rows, indent=1) + "\n")
    write_if_changed(paths["tables"], render_tables(rows, cells))
    write_if_changed(paths["commands"], render_commands(cells))
    for name, png in plot_sweeps(cells).items():
        paths[name.removesuffix(".png")] = out / PLOTS_DIR / name
        write_if_changed(out / PLOTS_DIR / name, png)
    write_if_changed(paths["cycle_time"], plot_cycle_times(cells))
    if readme is not None:
        update_readme(readme, out)
        paths["readme"] = pathlib.Path(readme)
    return {k: str(v) for k, v in paths.items()}
