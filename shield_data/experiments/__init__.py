"""``shield-data reproduce``: the paper's experiment matrix (Table I, key-lock, the vendor comparison, the
ablations, the headline cell), resumable cell by cell, into one results directory; and the README's results.

A layer above ``training``: every step of a cell is a ``shield-data`` command line (collect, convert, train,
eval), run through the CLI and recorded, so each cell can be rerun by hand. The modules, in the order the
data flows:

- ``matrix``: the presets, budgets, seeds and cells, as data;
- ``config``: ``ReproduceConfig`` (the verb's options) and ``ReproduceError``;
- ``commands``: each step's command line;
- ``cell``: one cell run step by step (skipping finished steps, resuming a killed training run);
- ``runner``: the unfinished cells of a preset, in worker processes or as Ray tasks;
- ``layout``: the results directory's paths and files;
- ``aggregate``, ``tables``, ``plots``, ``outputs``: ``summary.json``, ``tables.md`` / ``commands.md``,
  ``plots/``, and writing them from ``cells/*.json`` alone;
- ``claims``, ``readme_block``: the README's generated blocks, from the committed results JSON.

Usage::

    from shield_data.cli import main
    from shield_data.experiments import ReproduceConfig, reproduce
    report = reproduce(ReproduceConfig(quick=True, out=pathlib.Path("results")), cli=main)
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "matrix": ("ABLATIONS", "ABLATIONS_NOT_BUILT", "BUDGETS", "Budget", "Cell", "training_epsilon"),
    "config": ("ReproduceConfig", "ReproduceError"),
    "commands": ("headline_commands", "seed_commands", "with_flags"),
    "cell": ("run_cell",),
    "runner": ("reproduce",),
    "aggregate": ("summary_rows",),
    "tables": ("format_rate", "render_ablations", "render_headline", "render_table1", "render_tables"),
    "outputs": ("write_outputs",),
    "readme_block": ("render_blocks", "update_readme"),
}
"""Where each name of the face lives (``matrix.matrix`` is not here: the submodule's name shadows it)."""
_MODULE = {name: module for module, names in _WHERE.items() for name in names}

__all__ = sorted(_MODULE)


def __getattr__(name: str) -> Any:
    """The names above, loaded on use (parsing ``reproduce --help`` imports no more than its config)."""
    if name in _MODULE:
        return getattr(importlib.import_module(f"shield_data.experiments.{_MODULE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
