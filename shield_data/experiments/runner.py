"""``shield-data reproduce``'s orchestration: the unfinished cells of a preset's matrix, resumable, in parallel
worker processes (``executors.LocalPool``) or as Ray tasks (``executors.RayPool``), then the derived outputs.

A cell's result ``OUT/cells/CELL.json`` is written only once the cell is complete, and a finished cell is
never redone or overwritten; an unfinished one picks up at its first unfinished step (``cell.run_cell``).
Either way a cell's steps run in its cell's process with the local executor. Usage::

    from shield_data.cli import main
    report = reproduce(ReproduceConfig(quick=True, out=pathlib.Path("results")), cli=main)
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Any

from shield_data.executors import default_workers, make_executor
from shield_data.experiments.cell import Cli, run_cell
from shield_data.experiments.config import ReproduceConfig, ReproduceError
from shield_data.experiments.layout import WORK_DIR, cell_result_path, read_json, write_if_changed
from shield_data.experiments.matrix import Cell
from shield_data.experiments.outputs import write_outputs
from shield_data.experiments.readme_block import update_readme
from shield_data.progress import Note, ProgressSink, emit


@dataclasses.dataclass(frozen=True)
class CellSetup:
    """A worker's state for cell jobs (plain values and a module-level function: it crosses to worker
    processes by reference)."""

    cli: Cli
    out: str
    step_workers: int

    def __call__(self) -> CellSetup:
        return self


def _cell_job(state: CellSetup, job: dict[str, Any]) -> dict[str, Any]:
    res = run_cell(Cell.from_json(job["cell"]), pathlib.Path(state.out), state.cli, workers=state.step_workers)
    return {"name": res["name"], "steps_run": res["steps_run"], "resumed": res["resumed"], "wall_s": res["wall_s"]}


def reproduce(cfg: ReproduceConfig, *, cli: Cli, progress: ProgressSink | None = None) -> dict[str, Any]:
    """Run the unfinished cells of ``cfg``'s matrix (in parallel up to ``cfg.workers``), then write the derived
    outputs from every finished cell. ``cli`` runs one ``shield-data`` command line (``shield_data.cli.main``).

    Returns ``{"run": [names], "skipped": [names], "resumed": {name: [steps]}, "outputs": {...}}``; with
    ``readme_only`` it runs and writes nothing but the README's generated blocks."""
    out = cfg.out
    if cfg.readme_only:
        assert cfg.readme is not None  # __post_init__ fills it
        update_readme(cfg.readme, out)
        return {"run": [], "skipped": [], "resumed": {}, "outputs": {"readme": str(cfg.readme)}, "unfinished": []}
    cells = cfg.matrix()
    todo, skipped = [], []
    for c in cells:
        path = cell_result_path(out, c.name)
        if path.exists():
            recorded = read_json(path).get("cell")
            if recorded != c.to_json():
                raise ReproduceError(f"{path}: a finished cell {c.name} of other settings (another preset, seeds "
                                     "or budget); not overwriting: give another --out")
            skipped.append(c.name)
            emit(progress, Note(f"reproduce: {c.name} finished already, skipped"))
        else:
            todo.append(c)
    done: list[str] = []
    resumed: dict[str, list[str]] = {}
    if todo and not cfg.report_only:
        (out / WORK_DIR).mkdir(parents=True, exist_ok=True)
        write_if_changed(out / WORK_DIR / ".gitignore", "# logs, datasets and run directories: not results\n*\n")
        workers = cfg.workers or default_workers()
        # two waves: the cells that need another cell's result (the headline) run once that one is finished
        for wave in ([c for c in todo if c.source is None], [c for c in todo if c.source is not None]):
            ready = [c for c in wave if c.source is None or cell_result_path(out, c.source).is_file()]
            for c in wave:
                if c not in ready:
                    emit(progress, Note(f"reproduce: {c.name} waits for {c.source} to finish (not run)"))
            if not ready:
                continue
            parallel = min(workers, len(ready))
            step_workers = max(1, workers // parallel)
            cell_out = str(out)
            if cfg.executor == "ray":
                # a Ray worker's current directory is not this process's: give the cells an absolute --out
                cell_out = str(out.resolve())
                if cfg.ray_address is not None:  # on a cluster a cell is a task of one CPU: its steps use one
                    step_workers = 1
            # The steps inside a cell run with the local executor even when the cells are Ray tasks: a step
            # asking for Ray there would find the task's Ray connection and put its episodes (or train's
            # actors) on the same cluster as nested tasks, each needing a CPU that the waiting cell tasks
            # may hold, which can wait for ever; and the recorded commands stay those of a local rerun.
            setup = CellSetup(cli=cli, out=cell_out, step_workers=step_workers)
            executor = make_executor(cfg.executor, workers=parallel, ray_address=cfg.ray_address)
            jobs = [{"cell": c.to_json()} for c in ready]
            for _, r in executor.map(setup, _cell_job, jobs, progress=progress):
                done.append(r["name"])
                if r["resumed"]:
                    resumed[r["name"]] = r["resumed"]
                emit(progress, Note(f"reproduce: {r['name']} done ({r['steps_run']} steps, {r['wall_s']:.0f} s)"))
    outputs = write_outputs(out, readme=cfg.readme)
    return {"run": done, "skipped": skipped, "resumed": resumed, "outputs": outputs,
            "unfinished": [c.name for c in todo if c.name not in done]}
