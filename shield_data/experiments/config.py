"""``shield-data reproduce``'s config (the preset, where the cells run, which cells) and its error."""

from __future__ import annotations

import dataclasses
import math
import pathlib

from shield_data.errors import ConfigError, ShieldDataError
from shield_data.executors import ExecutorKind, check_executor_fields, import_ray
from shield_data.experiments.layout import CELLS_DIR, WORK_DIR
from shield_data.experiments.matrix import PRESETS, Cell, matrix


@dataclasses.dataclass
class ReproduceConfig:
    """``shield-data reproduce``: run the paper's experiment matrix (Table I, key-lock, the spiral) into --out."""

    out: pathlib.Path = pathlib.Path("results")
    """results directory (cells/, policies/, plots/, tables.md, commands.md, summary.json; work/ holds the
    logs, datasets and run directories); a rerun resumes it and never redoes a finished cell."""
    quick: bool = False
    """the quick preset: one tiny cell and the spiral's sweep (minutes; CI)."""
    standard: bool = False
    """the standard preset: Table I, key-lock, the spiral sweeps, the ablations and the headline cell, 3 seeds."""
    full: bool = False
    """the full preset: as standard with issue 11's episode counts and budgets."""
    preset: str | None = None
    """the preset by name (quick | standard | full), instead of --quick / --standard / --full."""
    executor: ExecutorKind = "local"
    """where the cells run: local (worker processes on this machine) | ray (one Ray task per cell; docs/scale.md).
    A cell's own steps (collect, convert, train, eval) run in the process its cell runs in, with the local
    executor, either way."""
    workers: int | None = None
    """cells run in parallel (default: this machine's cores; with ray, the CPUs of a Ray started here); one
    cell's steps share what is left."""
    ray_address: str | None = None
    """with --executor ray, the cluster to join: auto | HOST:PORT (default: start a Ray on this machine)."""
    cells: tuple[str, ...] | None = None
    """run only these cells (by name; the tables cover every finished cell)."""
    seeds: tuple[int, ...] | None = None
    """training seeds of every training cell (default: the preset's)."""
    cpu_minutes: float | None = None
    """train --cpu-minutes per training seed (default: the preset's)."""
    readme: pathlib.Path | None = None
    """also rewrite this README's generated blocks (the results table between its results:begin/end markers,
    the demo line between demo:begin/end), from --out and the README's benchmarks/results/*.json."""
    report_only: bool = False
    """run nothing: rewrite the tables, plots, summary (and --readme) from the finished cells."""
    readme_only: bool = False
    """run nothing and write only the README's generated blocks (--readme, default README.md): from --out's
    summary.json and cells and the README's own benchmarks/results/*.json; needs no preset."""

    def __post_init__(self) -> None:
        flags = [p for p in PRESETS if getattr(self, p)]
        if len(flags) > 1:
            raise ConfigError("--preset", ",".join(flags), "give one preset")
        if flags and self.preset is not None and self.preset != flags[0]:
            raise ConfigError("--preset", self.preset, f"contradicts --{flags[0]}")
        if flags:
            self.preset = flags[0]
        if self.preset is None and (not self.readme_only or self.cells is not None):
            raise ConfigError("--preset", None, "give --quick, --standard or --full")
        if self.preset is not None and self.preset not in PRESETS:
            raise ConfigError("--preset", self.preset, f"unknown preset; known: {', '.join(PRESETS)}")
        self.out = pathlib.Path(self.out)
        if self.out.exists() and not self.out.is_dir():
            raise ConfigError("--out", str(self.out), "is a file, not a results directory")
        if (self.out.is_dir() and not (self.out / CELLS_DIR).is_dir() and not (self.out / WORK_DIR).is_dir()
                and any(self.out.iterdir())):
            raise ConfigError("--out", str(self.out), f"is a directory of other files, not a results directory "
                                                      f"(no {CELLS_DIR}/ or {WORK_DIR}/); not writing into it")
        check_executor_fields(self.executor, self.workers, self.ray_address)
        if self.executor == "ray":
            import_ray()  # without the extra: the one-line error that names it, before any cell starts
        if self.seeds is not None:
            if not self.seeds or any(s < 0 for s in self.seeds) or len(set(self.seeds)) != len(self.seeds):
                raise ConfigError("--seeds", self.seeds, "needs distinct seeds >= 0")
            self.seeds = tuple(int(s) for s in self.seeds)
        if self.cpu_minutes is not None and not (math.isfinite(self.cpu_minutes) and self.cpu_minutes > 0):
            raise ConfigError("--cpu-minutes", self.cpu_minutes, "must be > 0")
        if self.readme is not None or self.readme_only:
            self.readme = pathlib.Path("README.md" if self.readme is None else self.readme)
        if self.cells is not None:
            known = [c.name for c in self.matrix(filtered=False)]
            for name in self.cells:
                if name not in known:
                    raise ConfigError("--cells", name, f"unknown cell of preset {self.preset}; known: "
                                                       f"{', '.join(known)}")

    def matrix(self, *, filtered: bool = True) -> list[Cell]:
        """The preset's cells with this config's seeds and budget (only ``cells`` if given)."""
        assert self.preset is not None
        cells = matrix(self.preset, seeds=self.seeds, cpu_minutes=self.cpu_minutes)
        if filtered and self.cells is not None:
            cells = [c for c in cells if c.name in self.cells]
        return cells


class ReproduceError(ShieldDataError):
    """A step of a cell failed, or the results directory holds another preset's cell of the same name."""
