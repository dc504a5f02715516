"""``shield-data reproduce``: the paper's experiment matrix (Table I, key-lock, the vendor comparison), resumable
cell by cell, into one results directory (tables, plots, commands, selected policies, summary.json).

A *cell* is one row entry of the paper's tables: a connector, a modality, a condition (and for key-lock a
perturbation bound b). A training cell, per training seed: scripted demonstrations -> ``collect`` -> ``convert``
-> ``train`` (asynchronous, a CPU-time budget, scripted corrections) -> ``eval`` on held-out seeds
(:data:`EVAL_SEED`, a stream no training or validation episode uses); then the seed whose actor passed the most
of its own validation episodes is selected, and for Table I cells it is swept under the vendor protocol
(``eval --sweep``). A baseline cell sweeps the tuned spiral on the same protocol. An ablation cell is a training
cell that flips one design choice of :data:`ABLATION_BASELINE` (:data:`ABLATIONS`); each training seed's time
to 99% is read from its run's own log (:func:`time_to_target`). The headline cell re-evaluates that baseline's
selected actor on :data:`HEADLINE_EPISODES` held-out episodes, once it is finished. Every step is a
``shield-data`` command line, recorded in the cell's result, so each cell can be rerun by hand.

Resumable: a cell's result ``OUT/cells/CELL.json`` is written (temp + rename) only once the cell is complete, and
a finished cell is never redone or overwritten; an unfinished one picks up at its first unfinished step (a
training run with a checkpoint continues with ``train --resume``). Cells run in parallel worker processes
(``executors.LocalPool``), or with ``--executor ray`` as Ray tasks, one per cell (``executors.RayPool``); either
way a cell's steps run in its cell's process with the local executor. The tables, plots, summary and README
section are derived from ``OUT/cells/*.json`` alone, and rewritten only where their content changed.

Usage::

    from shield_data.cli import main
    report = reproduce(ReproduceConfig(quick=True, out=pathlib.Path("results")), cli=main)
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
import pathlib
import shlex
import shutil
import time
from collections.abc import Callable, Sequence
from typing import Any

from shield_data.errors import ConfigError, ShieldDataError
from shield_data.executors import (
    ExecutorKind,
    check_executor_fields,
    default_workers,
    import_ray,
    make_executor,
)
from shield_data.files import write_atomic
from shield_data.progress import Note, ProgressSink, emit
from shield_data.sim_collect.tasks import NIST_EPSILON, get_task

# ------------------------------------------------------------------------------------------- the matrix
PRESETS: tuple[str, ...] = ("quick", "standard", "full")
TABLE1_TASKS: tuple[str, ...] = ("nist-usb", "nist-dsub", "nist-waterproof")
TABLE1_MODALITIES: tuple[str, ...] = ("pose", "pose-ft")
TABLE1_CONDITIONS: tuple[str, ...] = ("perturbation", "rot45")
KEYLOCK_TASK = "key-lock"
KEYLOCK_B_MM: tuple[int, ...] = (1, 3, 5, 10)
"""The key-lock perturbation bounds b (x and y, mm): the paper's +-1, +-3, +-5 mm and the issue's +-10 mm."""

DEMO_SEED = 10_000
"""Demonstrations of training seed s are collected with base seed ``DEMO_SEED + s`` (as benchmarks/learn_3mm)."""
EVAL_SEED = 900_000
"""Base seed of every held-out evaluation: no training (``seed + 1_000_003``) or validation (``seed + 2_000_003``)
stream of the seeds used here, nor any demonstration stream, starts there."""
SWEEP_SEED = 0
"""The vendor sweep's seed (its rz error draws), the same for the spiral and every trained policy (and the seed
of docs/baseline.md's measured sweeps)."""

SPIRAL_LARGEST_SOLVED_M: dict[tuple[str, str, bool], float] = {
    ("nist-usb", "iiwa", True): 0.00391,
    ("nist-dsub", "iiwa", True): 0.00391,
    ("nist-waterproof", "iiwa", True): 0.0,
    ("nist-usb", "floating", False): 0.00461,
    ("nist-dsub", "floating", False): 0.00354,
    ("nist-waterproof", "floating", False): 0.00141,
}
"""The tuned spiral's largest solved offset under the vendor protocol (seed 0), by (task, robot, sensor noise):
docs/baseline.md, "Measured" (with the hold and catch yields; waterproof's own re-tuning)."""
EPSILON_FACTOR = 2.0
"""Table I cells train and evaluate at a perturbation at least this many times the spiral's largest solved
offset (issue 11's target)."""
EPSILON_ROUND_M = 0.0005
"""The training bound is rounded up to this grid (the sweep's step)."""


def training_epsilon(task: str, robot: str, sensor_noise: bool) -> tuple[tuple[float, float, float, float], str]:
    """The Table I training/evaluation bound of a connector (x, y, z m; rz rad) and where it comes from.

    x/y: ``EPSILON_FACTOR`` x the spiral's largest solved offset (:data:`SPIRAL_LARGEST_SOLVED_M`), rounded up
    to 0.5 mm, and never below the task's own bound (waterproof on the arm: the spiral solves 0 mm there);
    z and rz: the NIST tasks' (+-1 mm, the protocol's +-2 deg)."""
    key = (task, robot, sensor_noise)
    if key not in SPIRAL_LARGEST_SOLVED_M:
        raise ConfigError("task", task, f"no measured spiral sweep for {robot}, sensor noise {sensor_noise} "
                                        "(docs/baseline.md)")
    spiral = SPIRAL_LARGEST_SOLVED_M[key]
    own = get_task(task).epsilon[0]
    b = max(math.ceil(EPSILON_FACTOR * spiral / EPSILON_ROUND_M - 1e-9) * EPSILON_ROUND_M, own)
    b = round(b, 6)
    why = (f"max({EPSILON_FACTOR:g} x the spiral's largest solved offset {1e3 * spiral:.2f} mm ({robot}, "
           f"noise {'on' if sensor_noise else 'off'}; docs/baseline.md) rounded up to "
           f"{1e3 * EPSILON_ROUND_M:g} mm, the task's own {1e3 * own:g} mm)")
    return (b, b, NIST_EPSILON[2], round(NIST_EPSILON[3], 6)), why


@dataclasses.dataclass(frozen=True)
class Budget:
    """What a preset spends per cell."""

    demos: int
    """scripted demonstrations per training seed."""
    cpu_minutes: float
    """``train --cpu-minutes`` per training seed."""
    online_minutes: float
    """``train --online-minutes`` (a wall-clock cap beside the CPU budget)."""
    online_episodes: int
    """``train --online-episodes`` (a cap beside the CPU budget)."""
    offline_steps: int
    """``train --offline-steps``."""
    validation_episodes: int
    """``train --validation-episodes``."""
    eval_episodes: int
    """held-out episodes per training seed (Table I)."""
    keylock_eval_episodes: int
    """held-out episodes per training seed (key-lock)."""
    sweep_attempts: int
    """``eval --sweep-attempts`` (the protocol's 10)."""
    sweep_max_offset: float
    """``eval --sweep-max-offset`` (m)."""
    train_extra: tuple[str, ...] = ()
    """more ``train`` options (tiny networks for quick)."""


BUDGETS: dict[str, Budget] = {
    "quick": Budget(demos=4, cpu_minutes=1.0, online_minutes=2.0, online_episodes=3, offline_steps=50,
                    validation_episodes=2, eval_episodes=10, keylock_eval_episodes=10, sweep_attempts=2,
                    sweep_max_offset=0.0005,
                    train_extra=("--ddpg.hidden", "32", "32", "--window", "2", "--checkpoint-every", "1")),
    "standard": Budget(demos=25, cpu_minutes=8.0, online_minutes=120.0, online_episodes=1_000_000,
                       offline_steps=2000, validation_episodes=200, eval_episodes=500, keylock_eval_episodes=300,
                       sweep_attempts=10, sweep_max_offset=0.01),
    "full": Budget(demos=50, cpu_minutes=30.0, online_minutes=600.0, online_episodes=1_000_000,
                   offline_steps=2000, validation_episodes=400, eval_episodes=2000, keylock_eval_episodes=1000,
                   sweep_attempts=10, sweep_max_offset=0.01),
}
"""Per-preset budgets. quick: a smoke test of the whole path (minutes); standard: a few hours on 2 cores; full:
issue 11's episode counts (>= 2,000 held-out per Table I cell, >= 1,000 per key-lock bound)."""
PRESET_SEEDS: dict[str, tuple[int, ...]] = {"quick": (0, 1), "standard": (0, 1, 2), "full": (0, 1, 2)}
PRESET_ROBOT: dict[str, tuple[str, bool]] = {"quick": ("floating", False), "standard": ("iiwa", True),
                                             "full": ("iiwa", True)}
"""(robot, sensor noise) per preset: the realistic sim (the arm, sensor noise) except for quick."""


@dataclasses.dataclass(frozen=True)
class Cell:
    """One entry of the matrix: ``kind`` train (demos -> train over seeds -> held-out eval [-> sweep]) or
    baseline (the spiral's vendor sweep)."""

    name: str
    kind: str
    table: str
    """``table1`` | ``key-lock`` | ``baseline``."""
    task: str
    modality: str
    condition: str
    robot: str
    sensor_noise: bool
    epsilon: tuple[float, float, float, float]
    epsilon_source: str
    seeds: tuple[int, ...]
    budget: Budget
    demo_policy: str = "scripted"
    corrector: str = "scripted"
    sweep: bool = False
    """a Table I training cell also sweeps its selected actor."""
    b_mm: float | None = None
    ablation: str | None = None
    """an ablation cell: the design choice it flips (``Ablation.choice``)."""
    baseline: str | None = None
    """an ablation cell: the training cell it is compared with (the same seeds, budget and held-out seeds)."""
    train_flags: tuple[str, ...] = ()
    """``train`` options this cell sets on top of its steps' own (an option they have gets its value replaced)."""
    train_epsilon: tuple[float, float, float, float] | None = None
    """the bound of the demonstrations and the training run, when it is not ``epsilon`` (which the held-out
    evaluation keeps): goal randomisation off trains at 0."""
    demos: bool = True
    """False: the demonstrations-off ablation (no collect or convert; ``train --no-demos --offline-steps 0``)."""
    source: str | None = None
    """a headline cell: the training cell whose selected actor (``policies/SOURCE``) it re-evaluates."""
    headline_episodes: int | None = None
    """a headline cell: held-out episodes, in chunks of :data:`HEADLINE_CHUNK` (one eval each)."""

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["epsilon"], d["seeds"] = list(self.epsilon), list(self.seeds)
        d["budget"]["train_extra"] = list(self.budget.train_extra)
        d["train_flags"] = list(self.train_flags)
        if self.train_epsilon is not None:
            d["train_epsilon"] = list(self.train_epsilon)
        for f in _OPTIONAL_FIELDS:  # at their defaults they are left out: a finished cell's record stays valid
            if getattr(self, f) == _DEFAULTS[f]:
                del d[f]
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Cell:
        d = dict(d)
        b = dict(d["budget"])
        b["train_extra"] = tuple(b.get("train_extra", ()))
        d["budget"] = Budget(**b)
        d["epsilon"], d["seeds"] = tuple(d["epsilon"]), tuple(d["seeds"])
        d["train_flags"] = tuple(d.get("train_flags", ()))
        if d.get("train_epsilon") is not None:
            d["train_epsilon"] = tuple(d["train_epsilon"])
        return cls(**d)

    @property
    def fit_epsilon(self) -> tuple[float, float, float, float]:
        """The bound of the demonstrations and the training run (``epsilon`` unless ``train_epsilon``)."""
        return self.epsilon if self.train_epsilon is None else self.train_epsilon

    @property
    def eval_episodes(self) -> int:
        return self.budget.keylock_eval_episodes if self.table == "key-lock" else self.budget.eval_episodes


_OPTIONAL_FIELDS = ("ablation", "baseline", "train_flags", "train_epsilon", "demos", "source", "headline_episodes")
"""Cell fields added after the first results were written: left out of ``to_json`` at their defaults."""
_DEFAULTS = {f.name: (() if f.name == "train_flags" else f.default) for f in dataclasses.fields(Cell)
             if f.name in _OPTIONAL_FIELDS}


def _train_cell(task: str, modality: str, condition: str, robot: str, noise: bool, seeds: tuple[int, ...],
                budget: Budget) -> Cell:
    eps, why = training_epsilon(task, robot, noise)
    return Cell(name=f"{task}-{modality}-{condition}", kind="train", table="table1", task=task, modality=modality,
                condition=condition, robot=robot, sensor_noise=noise, epsilon=eps, epsilon_source=why,
                seeds=seeds, budget=budget, sweep=True)


def _transfer_cell(source: Cell, *, name: str | None = None, **changes: Any) -> Cell:
    """Table I's 45° column as the paper ran it: ``source``'s actors, trained at the first board location,
    tested at the new one (``rot45``) without fine-tuning (paper Sec. V-A, "zero-shot transfer")."""
    return dataclasses.replace(source, name=name or source.name.replace(f"-{source.condition}", "-rot45"),
                               kind="transfer", condition="rot45", source=source.name, **changes)


def _baseline_cell(task: str, condition: str, robot: str, noise: bool, budget: Budget) -> Cell:
    return Cell(name=f"spiral-{task}-{condition}", kind="baseline", table="baseline", task=task,
                modality="pose-ft", condition=condition, robot=robot, sensor_noise=noise,
                epsilon=tuple(get_task(task).epsilon), epsilon_source="the vendor grid sets each attempt's offset",
                seeds=(), budget=budget, demo_policy="spiral", corrector="none", sweep=True)


def _keylock_cell(b_mm: int, robot: str, noise: bool, seeds: tuple[int, ...], budget: Budget) -> Cell:
    spec = get_task(KEYLOCK_TASK)
    b = b_mm / 1000
    return Cell(name=f"{KEYLOCK_TASK}-pose-ft-b{b_mm}mm", kind="train", table="key-lock", task=KEYLOCK_TASK,
                modality="pose-ft", condition="perturbation", robot=robot, sensor_noise=noise,
                epsilon=(b, b, spec.epsilon[2], spec.epsilon[3]),
                epsilon_source=f"the paper's key-lock bound b = +-{b_mm} mm (x, y)", seeds=seeds, budget=budget,
                b_mm=float(b_mm))


@dataclasses.dataclass(frozen=True)
class Ablation:
    """One of the paper's design choices flipped against :data:`ABLATION_BASELINE` (issue 11, "Ablations")."""

    name: str
    """the cell's name is ``ablation-NAME``."""
    choice: str
    """what it flips, in words."""
    flag: str
    """the ``shield-data`` option(s) that flip it, as the commands show them."""
    changes: tuple[tuple[str, Any], ...]
    """the Cell fields it sets (``dataclasses.replace`` of the baseline cell)."""


ABLATION_BASELINE = "nist-usb-pose-ft-perturbation"
"""The Table I cell the ablations flip one choice of (USB, pose-ft, the perturbation condition)."""
ABSOLUTE_COORDS = "absolute-coords"
"""The relative-coordinates-off ablation (``Ablation.name``); it gets a 45° transfer cell beside it."""
ABLATION_NOISE_STD = 0.1
"""``--ddpg.exploration-noise`` of the exploration-noise ablation: Gaussian std on the tanh action in [-1, 1]
(DDPG's and TD3's usual 0.1)."""
ABLATIONS: tuple[Ablation, ...] = (
    Ablation("noise", "exploration noise on", f"train --ddpg.exploration-noise {ABLATION_NOISE_STD:g}",
             (("train_flags", ("--ddpg.exploration-noise", repr(ABLATION_NOISE_STD))),)),
    Ablation("prioritized", "prioritised replay on", "train --replay.prioritized",
             (("train_flags", ("--replay.prioritized",)),)),
    Ablation("no-corrections", "corrections off", "train --corrector none (the baseline: scripted)",
             (("corrector", "none"),)),
    Ablation("no-curriculum", "task curriculum off", "train --curriculum.start-fraction 1.0",
             (("train_flags", ("--curriculum.start-fraction", "1.0")),)),
    Ablation("no-offline", "the offline phase off", "train --offline-steps 0",
             (("train_flags", ("--offline-steps", "0")),)),
    Ablation("no-demos", "demonstrations off", "train --no-demos --offline-steps 0 (no collect, no convert)",
             (("demos", False),)),
    Ablation(ABSOLUTE_COORDS, "relative coordinates off (absolute pose observed)",
             "train --obs-frame base (the pose and twist in one fixed base frame, not the reset pose's)",
             (("train_flags", ("--obs-frame", "base")),)),
    Ablation("sac", "the learner: LeRobot's SAC (gaussian_actor) instead of DDPGfD",
             "train --algo sac (lerobot.rl.algorithms.sac driven by our actor loop, same data and budget)",
             (("train_flags", ("--algo", "sac")),)),
    Ablation("rlpd", "the learner: RLPD-style SAC (50/50 demo/online batch, LayerNorm, 10 critics)",
             "train --algo rlpd (LeRobot's SAC over a symmetric demo/online sampler, same data and budget)",
             (("train_flags", ("--algo", "rlpd")),)),
    Ablation("no-goal-randomisation", "goal randomisation off (trained at ε = 0, evaluated at the target ε)",
             "collect and train --epsilon 0,0,0,0; eval at the cell's ε",
             (("train_epsilon", (0.0, 0.0, 0.0, 0.0)),)),
)
"""The built ablations, each flipping one choice of the baseline cell (same seeds, budget, held-out seeds)."""
ABLATIONS_NOT_BUILT: tuple[tuple[str, str], ...] = ()
"""Issue 11's ablations with no cell, and why."""

HEADLINE_SOURCE = ABLATION_BASELINE
"""The headline cell re-evaluates this Table I cell's selected actor."""
HEADLINE_EPISODES: dict[str, int] = {"standard": 10_000, "full": 100_000}
"""Held-out episodes of the headline cell per preset (issue 11: >= 10^5; standard does a tenth; quick none)."""
HEADLINE_CHUNK = 10_000
"""Episodes per headline eval: chunk c runs ``eval --seed HEADLINE_SEED + c`` (a kill redoes one chunk)."""
HEADLINE_SEED = 3_000_000
"""Base seed of the headline's first chunk; its chunks' bases (up to +99) are no other stream's base: not
:data:`EVAL_SEED`, a demonstration (``DEMO_SEED + s``), training (``s + 1_000_003``) or validation
(``s + 2_000_003``) stream of any seed used here, nor the sweep's."""


def _ablation_cells(baseline: Cell) -> list[Cell]:
    return [dataclasses.replace(baseline, name=f"ablation-{a.name}", table="ablation", sweep=False,
                                ablation=a.choice, baseline=baseline.name, **dict(a.changes)) for a in ABLATIONS]


def _headline_cell(source: Cell, episodes: int) -> Cell:
    return dataclasses.replace(source, name=f"headline-{source.name}", kind="headline", table="headline",
                               sweep=False, source=source.name, headline_episodes=episodes,
                               epsilon_source=f"{source.name}'s: {source.epsilon_source}")


def matrix(preset: str, *, seeds: Sequence[int] | None = None, cpu_minutes: float | None = None) -> list[Cell]:
    """The cells of a preset, in run order (baselines first: they are what the trained sweeps are compared with).

    quick: nist-usb pose-ft perturbation on the floating plug without sensor noise, tiny budgets, and the
    spiral's sweep of the same connector. standard and full: Table I (3 connectors x {pose, pose-ft} x
    {perturbation, rot45}) on the iiwa with sensor noise, the spiral's sweep per connector and condition,
    key-lock pose-ft at b = 1, 3, 5 and 10 mm (if the registry has the key-lock task), the ablations of
    :data:`ABLATION_BASELINE` (:data:`ABLATIONS`) and the headline cell (its selected actor on
    :data:`HEADLINE_EPISODES` held-out episodes; it runs once that cell is finished)."""
    if preset not in PRESETS:
        raise ConfigError("--preset", preset, f"unknown preset; known: {', '.join(PRESETS)}")
    base = budget = BUDGETS[preset]  # baselines train nothing: a --cpu-minutes override leaves them as they are
    if cpu_minutes is not None:
        budget = dataclasses.replace(budget, cpu_minutes=float(cpu_minutes))
    use = tuple(seeds) if seeds is not None else PRESET_SEEDS[preset]
    robot, noise = PRESET_ROBOT[preset]
    if preset == "quick":
        return [_baseline_cell("nist-usb", "perturbation", robot, noise, base),
                _train_cell("nist-usb", "pose-ft", "perturbation", robot, noise, use, budget)]
    cells = [_baseline_cell(t, c, robot, noise, base) for t in TABLE1_TASKS for c in TABLE1_CONDITIONS]
    trained = [_train_cell(t, m, "perturbation", robot, noise, use, budget)
               for t in TABLE1_TASKS for m in TABLE1_MODALITIES]
    cells += [c for t in trained for c in (t, _transfer_cell(t))]
    try:
        get_task(KEYLOCK_TASK)
    except ConfigError:
        pass
    else:
        cells += [_keylock_cell(b, robot, noise, use, budget) for b in KEYLOCK_B_MM]
    source = next(c for c in cells if c.name == ABLATION_BASELINE)
    ablations = _ablation_cells(source)
    # relative coordinates matter where the board moves: that ablation is tested at the 45° location too
    absolute = next(c for c in ablations if c.name == f"ablation-{ABSOLUTE_COORDS}")
    moved = next(c for c in cells if c.kind == "transfer" and c.source == ABLATION_BASELINE)
    ablations.append(_transfer_cell(absolute, name=f"{absolute.name}-rot45", baseline=moved.name,
                                    ablation=f"{absolute.ablation}, tested at the 45° location"))
    return cells + ablations + [_headline_cell(source, HEADLINE_EPISODES[preset])]


# ------------------------------------------------------------------------------------------- the config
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
    """also write the results table into this README between its reproduce:begin/end markers."""
    report_only: bool = False
    """run nothing: rewrite the tables, plots, summary (and --readme) from the finished cells."""

    def __post_init__(self) -> None:
        flags = [p for p in PRESETS if getattr(self, p)]
        if len(flags) > 1:
            raise ConfigError("--preset", ",".join(flags), "give one preset")
        if flags and self.preset is not None and self.preset != flags[0]:
            raise ConfigError("--preset", self.preset, f"contradicts --{flags[0]}")
        if flags:
            self.preset = flags[0]
        if self.preset is None:
            raise ConfigError("--preset", None, "give --quick, --standard or --full")
        if self.preset not in PRESETS:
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
        if self.readme is not None:
            self.readme = pathlib.Path(self.readme)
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


# ------------------------------------------------------------------------------------- files and paths
CELLS_DIR, WORK_DIR, POLICIES_DIR, SWEEPS_DIR, PLOTS_DIR = "cells", "work", "policies", "sweeps", "plots"
SUMMARY, TABLES, COMMANDS = "summary.json", "tables.md", "commands.md"
README_BEGIN, README_END = "<!-- reproduce:begin -->", "<!-- reproduce:end -->"
README_TITLE = "### The paper's tables, reproduced (`shield-data reproduce`)"
POLICY_FILES = ("config.json", "actor.safetensors")
"""What ``eval --policy DIR`` reads of a run (``run_dir.is_run_dir``; a ``vae/`` is copied too where present)."""


def cell_result_path(out: pathlib.Path, name: str) -> pathlib.Path:
    return pathlib.Path(out) / CELLS_DIR / f"{name}.json"


def _write_if_changed(path: pathlib.Path, data: bytes | str) -> bool:
    """Write ``path`` through a temp name and a rename, only if its content changes; whether it was written."""
    path = pathlib.Path(path)
    raw = data.encode() if isinstance(data, str) else data
    if path.is_file() and path.read_bytes() == raw:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, raw)
    return True


def _copy_dir(src: pathlib.Path, dst: pathlib.Path, names: Sequence[str]) -> None:
    """Copy ``names`` (and ``vae/`` if present) of ``src`` to ``dst`` through a temp sibling and a rename."""
    tmp = dst.with_name(f".{dst.name}.tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for n in names:
        shutil.copy2(src / n, tmp / n)
    if (src / "vae").is_dir():
        shutil.copytree(src / "vae", tmp / "vae")
    if dst.exists():  # left by a killed attempt of this unfinished cell
        shutil.rmtree(dst)
    os.replace(tmp, dst)


# ------------------------------------------------------------------------------------------- one cell
def _sim_flags(cell: Cell) -> list[str]:
    return ["--task", cell.task, "--robot", cell.robot, "--condition", cell.condition,
            *([] if cell.sensor_noise else ["--no-sensor-noise"])]


def _eps(cell: Cell, epsilon: Sequence[float] | None = None) -> str:
    return ",".join(repr(float(e)) for e in (cell.epsilon if epsilon is None else epsilon))


def _options(flags: Sequence[str]) -> list[tuple[str, list[str]]]:
    """``["--a", "1", "--b"]`` -> ``[("--a", ["1"]), ("--b", [])]``."""
    out: list[tuple[str, list[str]]] = []
    for tok in flags:
        if tok.startswith("--"):
            out.append((tok, []))
        elif not out:
            raise ConfigError("train_flags", list(flags), "must start with an option (--NAME)")
        else:
            out[-1][1].append(tok)
    return out


def with_flags(argv: Sequence[str], flags: Sequence[str]) -> list[str]:
    """``argv`` with each option of ``flags`` set: one ``argv`` has gets its value(s) replaced in place, any
    other is appended (so a command never names an option twice)."""
    out = list(argv)
    for opt, vals in _options(flags):
        if opt in out:
            i = out.index(opt)
            j = i + 1
            while j < len(out) and not out[j].startswith("--"):
                j += 1
            out[i:j] = [opt, *vals]
        else:
            out += [opt, *vals]
    return out


def without_options(argv: Sequence[str], names: Sequence[str]) -> list[str]:
    """``argv`` less the options ``names`` and their values."""
    out, skip = [], False
    for tok in argv:
        if tok.startswith("--"):
            skip = tok in names
        if not skip:
            out.append(tok)
    return out


def seed_commands(cell: Cell, work: pathlib.Path, seed: int, workers: int) -> dict[str, list[str]]:
    """The collect, convert, train and eval command lines (argv after ``shield-data``) of one training seed.

    The demonstrations and the training run use the cell's ``fit_epsilon``, the held-out eval its
    ``epsilon``; ``train_flags`` are set on the train command."""
    b = cell.budget
    logs, ds, run, ev = work / f"demo_logs_{seed}", work / f"dataset_{seed}", work / f"run_{seed}", \
        work / f"eval_{seed}.json"
    repo = f"local/{cell.name}-{seed}"
    w = ["--workers", str(workers)]
    fit = _eps(cell, cell.fit_epsilon)
    collect = ["collect", "--policy", cell.demo_policy, "--episodes", str(b.demos), "--seed", str(DEMO_SEED + seed),
               "--out", str(logs), *_sim_flags(cell), "--epsilon", fit, "--modality", cell.modality, *w]
    convert = ["convert", str(logs), "--repo-id", repo, "--root", str(ds), *w]
    train = ["train", "--dataset", str(ds), "--repo-id", repo, "--seed", str(seed), "--out", str(run),
             *_sim_flags(cell), "--epsilon", fit, "--modality", cell.modality,
             "--corrector", cell.corrector, "--cpu-minutes", repr(b.cpu_minutes),
             "--online-minutes", repr(b.online_minutes), "--online-episodes", str(b.online_episodes),
             "--offline-steps", str(b.offline_steps), "--validation-episodes", str(b.validation_episodes),
             *b.train_extra]
    train = with_flags(train, cell.train_flags)
    if not cell.demos:  # no dataset: the run learns from its own online episodes only
        train = with_flags(without_options(train, ("--dataset", "--repo-id")), ("--no-demos", "--offline-steps", "0"))
    evaluate = ["eval", "--policy", str(run), *_sim_flags(cell), "--epsilon", _eps(cell),
                "--episodes", str(cell.eval_episodes), "--seed", str(EVAL_SEED), "--out", str(ev), *w]
    return {"collect": collect, "convert": convert, "train": train, "eval": evaluate}


def time_to_target(run: pathlib.Path, target: float | None = None) -> dict[str, Any] | None:
    """When a training run's rolling success first reached ``target`` (default ``report.TARGET_SUCCESS``,
    0.99) over a full window of episodes at the final curriculum level, from its own ``train_log.jsonl``
    and ``config.json``; None: it did not within its budget.

    The run's window holds only episodes played at the final level (``system.Run.receive``), so an online
    row with ``window_n`` = ``train.window`` and ``recent_success`` >= target is the moment. Returns the
    episode, ``env_steps`` (cumulative online env steps), ``cpu_s`` and ``wall_s``: the run's wall seconds
    from its start, offline phase included, summed over its processes (a resumed run's ``wall_s`` starts
    at 0 again: the time between a kill and the resume is not counted)."""
    from shield_data.training.train import TRAIN_LOG
    from shield_data.training.report import TARGET_SUCCESS, read_run_config, read_train_log, run_window

    target = TARGET_SUCCESS if target is None else target
    rows, _ = read_train_log(pathlib.Path(run) / TRAIN_LOG)
    train = read_run_config(pathlib.Path(run) / "config.json").get("train") or {}
    window = run_window(train)
    offset = last = 0.0
    processes = 1
    for r in rows:
        wall = r.get("wall_s")
        if isinstance(wall, (int, float)):
            if wall < last:  # the clock of a resumed process
                offset += last
                processes += 1
            last = float(wall)
        if r["phase"] != "online":
            continue
        if int(r.get("window_n") or 0) >= window and float(r.get("recent_success") or 0.0) >= target:
            return {"target": target, "window": window, "episode": r.get("episode"), "env_steps": r.get("env_steps"),
                    "cpu_s": r.get("cpu_s"), "wall_s": offset + last, "processes": processes}
    return None


class _Steps:
    """Runs a cell's command lines through ``cli`` and records them (``commands``: the fresh form of each
    step, ``resumed``: the steps continued from a killed attempt)."""

    def __init__(self, cli: Callable[[list[str]], int], cell: Cell) -> None:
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


def _read(path: pathlib.Path) -> dict[str, Any]:
    return json.loads(pathlib.Path(path).read_text())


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
    if not (cfg_path.is_file() and "summary" in _read(cfg_path)):
        if (run / "checkpoint" / "state.json").is_file():
            steps.resumed.append(f"train seed {seed}")
            # --out beside --resume: cli.cmd_train prints ``cfg.out``, which --resume alone leaves None
            steps.run(f"train seed {seed} (resumed)", ["train", "--resume", str(run), "--out", str(run)])
        else:
            if run.exists():  # killed before its first checkpoint: nothing to continue
                shutil.rmtree(run)
            steps.run(f"train seed {seed}", train)
    summary = _read(cfg_path)["summary"]
    if not ev.exists():
        steps.run(f"eval seed {seed}", evaluate)
    r = _read(ev)
    return {"seed": seed, "k": r["successes"], "n": r["episodes"], "success_rate": r["success_rate"],
            "wilson95": r["wilson95"], "insertion_time_s": r["insertion_time_s"],
            "validation_success": summary["selected_success"], "selected_actor": summary["selected_actor"],
            "corrections": summary["corrections"], "correction_steps": summary["correction_steps"],
            "cpu_s": summary["cpu_s"], "wall_s": summary["wall_s"], "online_episodes": summary["online_episodes"],
            "env_steps": summary["env_steps"], "stop": summary["stop"], "stop_reason": summary["stop_reason"],
            "time_to_target": time_to_target(run)}


def _sweep(steps: _Steps, cell: Cell, policy: str, path: pathlib.Path, label: str) -> dict[str, Any]:
    b = cell.budget
    argv = ["eval", "--policy", policy, *_sim_flags(cell), "--sweep", "--sweep-attempts", str(b.sweep_attempts),
            "--sweep-max-offset", repr(b.sweep_max_offset), "--seed", str(SWEEP_SEED), "--out", str(path)]
    steps.record(label, argv)
    if not path.exists():
        png = path.with_suffix(".png")
        if png.exists():  # a sweep killed between its JSON and its plot never gets here; a stray plot might
            png.unlink()
        steps.run(label, argv)
    return _read(path)


def _select(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The shipped seed: the highest success on its own validation episodes (never the held-out ones, which
    would bias the reported figure), then the lowest seed."""
    return sorted(rows, key=lambda r: (-r["validation_success"], r["seed"]))[0]


def run_cell(cell: Cell, out: pathlib.Path, cli: Callable[[list[str]], int], *, workers: int = 1) -> dict[str, Any]:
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
        _copy_sweep(work / "sweep_spiral.json", out / SWEEPS_DIR / f"{cell.name}.json")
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
        ev = _read(work / f"eval_{sel}.json")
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
            _copy_sweep(work / "sweep_trained.json", out / SWEEPS_DIR / f"{cell.name}.json")
        if cell.kind != "transfer":
            _copy_dir(runs[sel], out / POLICIES_DIR / cell.name, POLICY_FILES)
    result.update({"commands": steps.commands, "resumed": steps.resumed, "steps_run": steps.ran,
                   "wall_s": time.monotonic() - t0})
    _write_if_changed(cell_result_path(out, cell.name), json.dumps(result, indent=1))
    return result


def _source_result(cell: Cell, out: pathlib.Path, what: str) -> dict[str, Any]:
    """The finished result of the cell ``cell`` builds on (``cell.source``); ``what``: what it does with it."""
    assert cell.source is not None
    path = cell_result_path(out, cell.source)
    if not path.is_file():
        raise ReproduceError(f"cell {cell.name}: {what}; that cell is not finished ({path}): run it first")
    return _read(path)


def _transfer(steps: _Steps, cell: Cell, out: pathlib.Path, work: pathlib.Path,
              workers: int) -> tuple[dict[str, Any], dict[int, pathlib.Path], list[dict[str, Any]]]:
    """Each training seed of the source cell, its actor evaluated at this cell's location on the same held-out
    seeds; returns the source's result, its run directories by seed and the seed rows (the source's training
    figures, this location's k/n)."""
    src = _source_result(cell, out, f"tests {cell.source}'s actors at the {cell.condition} location")
    runs, rows = {}, []
    for r in src["seeds"]:
        s = r["seed"]
        run, ev = out / WORK_DIR / cell.source / f"run_{s}", work / f"eval_{s}.json"
        if not (run / "config.json").is_file():
            raise ReproduceError(f"cell {cell.name}: {cell.source}'s seed {s} run is missing ({run}); the work/ "
                                 "directory of these results holds it")
        argv = ["eval", "--policy", str(run), *_sim_flags(cell), "--epsilon", _eps(cell), "--episodes",
                str(cell.eval_episodes), "--seed", str(EVAL_SEED), "--out", str(ev), "--workers", str(workers)]
        steps.record(f"eval seed {s}", argv)
        if not ev.exists():
            steps.run(f"eval seed {s}", argv)
        e = _read(ev)
        runs[s] = run
        rows.append({**r, "k": e["successes"], "n": e["episodes"], "success_rate": e["success_rate"],
                     "wilson95": e["wilson95"], "insertion_time_s": e["insertion_time_s"],
                     "trained_at": src["cell"]["condition"]})
    return src, runs, rows


def headline_commands(cell: Cell, out: pathlib.Path, work: pathlib.Path, workers: int) -> list[list[str]]:
    """The headline cell's eval command lines: chunk c evaluates ``policies/SOURCE`` on ``HEADLINE_CHUNK``
    episodes (the last chunk the rest) from base seed ``HEADLINE_SEED + c``, at the source cell's ε."""
    assert cell.source is not None and cell.headline_episodes is not None
    argv = []
    for c, start in enumerate(range(0, cell.headline_episodes, HEADLINE_CHUNK)):
        n = min(HEADLINE_CHUNK, cell.headline_episodes - start)
        argv.append(["eval", "--policy", str(pathlib.Path(out) / POLICIES_DIR / cell.source), *_sim_flags(cell),
                     "--epsilon", _eps(cell), "--episodes", str(n), "--seed", str(HEADLINE_SEED + c),
                     "--out", str(work / f"eval_{c:03d}.json"), "--workers", str(workers)])
    return argv


def _headline(steps: _Steps, cell: Cell, out: pathlib.Path, work: pathlib.Path, workers: int) -> dict[str, Any]:
    """Re-evaluate the source cell's selected actor chunk by chunk (a finished chunk is never redone); the
    pooled k/n and its Wilson interval."""
    from shield_data.training.evaluate import wilson_interval

    src = _source_result(cell, out, f"re-evaluates {cell.source}'s selected actor")
    chunks, times, faults = [], [], 0
    for c, argv in enumerate(headline_commands(cell, out, work, workers)):
        label = f"eval chunk {c}"
        steps.record(label, argv)
        path = pathlib.Path(argv[argv.index("--out") + 1])
        if not path.exists():
            steps.run(label, argv)
        r = _read(path)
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


def _copy_sweep(src: pathlib.Path, dst: pathlib.Path) -> None:
    _write_if_changed(dst, src.read_bytes())
    if src.with_suffix(".png").is_file():
        _write_if_changed(dst.with_suffix(".png"), src.with_suffix(".png").read_bytes())


@dataclasses.dataclass(frozen=True)
class CellSetup:
    """A worker's state for cell jobs (plain values and a module-level function: it crosses to worker
    processes by reference)."""

    cli: Callable[[list[str]], int]
    out: str
    step_workers: int

    def __call__(self) -> CellSetup:
        return self


def _cell_job(state: CellSetup, job: dict[str, Any]) -> dict[str, Any]:
    res = run_cell(Cell.from_json(job["cell"]), pathlib.Path(state.out), state.cli, workers=state.step_workers)
    return {"name": res["name"], "steps_run": res["steps_run"], "resumed": res["resumed"], "wall_s": res["wall_s"]}


# ------------------------------------------------------------------------------------------ the command
def reproduce(cfg: ReproduceConfig, *, cli: Callable[[list[str]], int],
              progress: ProgressSink | None = None) -> dict[str, Any]:
    """Run the unfinished cells of ``cfg``'s matrix (in parallel up to ``cfg.workers``), then write the derived
    outputs from every finished cell. ``cli`` runs one ``shield-data`` command line (``shield_data.cli.main``).

    Returns ``{"run": [names], "skipped": [names], "resumed": {name: [steps]}, "outputs": {...}}``."""
    out = cfg.out
    cells = cfg.matrix()
    todo, skipped = [], []
    for c in cells:
        path = cell_result_path(out, c.name)
        if path.exists():
            recorded = _read(path).get("cell")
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
        _write_if_changed(out / WORK_DIR / ".gitignore", "# logs, datasets and run directories: not results\n*\n")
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


# ------------------------------------------------------------------------------------- derived outputs
def load_cells(out: pathlib.Path) -> list[dict[str, Any]]:
    """Every finished cell's result under ``out``, by name."""
    return [_read(p) for p in sorted((pathlib.Path(out) / CELLS_DIR).glob("*.json"))]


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


def _digits(n: int) -> int:
    return 1 if n < 1000 else 2 if n < 100_000 else 3


def format_rate(k: int, n: int, wilson: Sequence[float] | None = None) -> str:
    """``k/n, p% [lo, hi]`` with the Wilson 95% interval (one decimal below 1,000 episodes, two from there)."""
    from shield_data.training.evaluate import wilson_interval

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


def _mm(v: float | None) -> str:
    return "—" if v is None else f"{1e3 * v:.2f} mm"


def _setting(rows: list[dict[str, Any]]) -> str:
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
        lines.append(f"| {c['cell']['task']} | {c['cell']['condition']} | spiral | {_mm(s.get('largest_solved_m'))} | 1 |")
    for r in sorted(trained, key=lambda r: (_order(TABLE1_TASKS, r["task"]), r["condition"], r["modality"])):
        sw = r["sweep"]
        ratio = "—" if sw["ratio"] is None else f"{sw['ratio']:.2f}"
        lines.append(f"| {r['task']} | {r['condition']} | trained {r['modality']} | "
                     f"{_mm(sw['trained_largest_solved_m'])} | {ratio} |")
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
             f"Generated from `cells/*.json` ({len(cells)} finished cells; {_setting(rows) or 'no training cells'}). "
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


def render_readme_table(summary: list[dict[str, Any]]) -> str:
    """The README's results section (between the markers), from ``summary.json``'s rows alone."""
    head = [README_TITLE, ""]
    if not summary:
        return "\n".join(head + ["No results yet: `shield-data reproduce --standard --readme README.md` (or `--full`) "
                                  "writes them here from `results/summary.json` (docs/reproduce.md)."])
    lines = head + [f"Generated from `results/summary.json` by `shield-data reproduce --readme README.md` "
             f"({_setting(summary)}; held-out k/n, Wilson 95% interval, the worst training seed):", ""]
    t1 = render_table1(summary)
    kl = render_keylock(summary)
    if t1:
        lines += [t1]
    if kl:
        lines += ["", kl]
    return "\n".join(lines)


def readme_section(text: str) -> str:
    """What lies between the README's markers (stripped)."""
    if text.count(README_BEGIN) != 1 or text.count(README_END) != 1 or text.index(README_BEGIN) > text.index(README_END):
        raise ConfigError("--readme", "markers", f"needs one {README_BEGIN} followed by one {README_END}")
    return text.split(README_BEGIN, 1)[1].split(README_END, 1)[0].strip()


def update_readme(path: pathlib.Path, summary: list[dict[str, Any]]) -> bool:
    """Replace the README's section between the markers with :func:`render_readme_table`; whether it changed."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError("--readme", str(path), "no such file")
    text = path.read_text()
    readme_section(text)
    head, rest = text.split(README_BEGIN, 1)
    tail = rest.split(README_END, 1)[1]
    return _write_if_changed(path, f"{head}{README_BEGIN}\n{render_readme_table(summary)}\n{README_END}{tail}")


def _png(fig: Any) -> bytes:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None})
    plt.close(fig)
    return buf.getvalue()


def _ring_curve(sweep: dict[str, Any]) -> tuple[list[float], list[float]]:
    rings: dict[float, list[float]] = {}
    for p in sweep["points"]:
        rings.setdefault(round(p["ring_m"] * 1e3, 6), []).append(p["successes"] / max(p["attempts"], 1))
    xs = sorted(rings)
    return xs, [sum(rings[x]) / len(rings[x]) for x in xs]


def plot_sweeps(cells: list[dict[str, Any]]) -> dict[str, bytes]:
    """Per connector: success per grid ring against the ring's offset, the trained actors against the spiral
    (from the sweep JSONs); ``{file name: PNG bytes}``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves: dict[str, list[tuple[str, dict[str, Any], str]]] = {}
    for c in cells:
        for who, sw in c.get("sweep", {}).items():
            label = (f"spiral, {c['cell']['condition']}" if who == "spiral"
                     else f"trained {c['cell']['modality']}, {c['cell']['condition']}")
            curves.setdefault(c["cell"]["task"], []).append((label, sw, "--" if who == "spiral" else "-"))
    out = {}
    for task, items in sorted(curves.items()):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        for label, sw, ls in sorted(items, key=lambda t: t[0]):
            xs, ys = _ring_curve(sw)
            best = sw.get("largest_solved_m")
            ax.step(xs, ys, where="mid", ls=ls, marker="o", **({"color": "black"} if ls == "--" else {}),
                    label=f"{label} (largest solved {_mm(best)})")
        ax.set_xlabel("grid ring max(|x|, |y|) (mm)")
        ax.set_ylabel("success rate per ring")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"{task}: vendor protocol, trained actor vs spiral")
        ax.legend(fontsize=7, loc="lower left")
        fig.tight_layout()
        out[f"sweep_{task}.png"] = _png(fig)
    return out


def plot_cycle_times(cells: list[dict[str, Any]]) -> bytes:
    """A histogram of the held-out successful insertion times of each training cell's selected actor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    any_times = False
    for c in (c for c in cells if c["table"] != "ablation"):  # the ablations' actors are in tables.md
        times = c.get("insertion_times_s") or []
        if times:
            any_times = True
            ax.hist(times, bins=20, histtype="step", label=f"{c['name']} ({len(times)})")
    if any_times:
        ax.legend(fontsize=7)
    else:
        ax.text(0.5, 0.5, "no successful held-out insertions yet", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("insertion time of successful held-out episodes (s)")
    ax.set_ylabel("episodes")
    ax.set_title("cycle time, selected actor per cell")
    fig.tight_layout()
    return _png(fig)


def write_outputs(out: pathlib.Path, *, readme: pathlib.Path | None = None) -> dict[str, str]:
    """summary.json, tables.md, commands.md and plots/ from ``out/cells/*.json`` (and the README section);
    each is rewritten only if its content changed. Returns {output: path}."""
    out = pathlib.Path(out)
    cells = load_cells(out)
    rows = summary_rows(cells)
    paths = {"summary": out / SUMMARY, "tables": out / TABLES, "commands": out / COMMANDS,
             "cycle_time": out / PLOTS_DIR / "cycle_time.png"}
    _write_if_changed(paths["summary"], json.dumps(rows, indent=1) + "\n")
    _write_if_changed(paths["tables"], render_tables(rows, cells))
    _write_if_changed(paths["commands"], render_commands(cells))
    for name, png in plot_sweeps(cells).items():
        paths[name.removesuffix(".png")] = out / PLOTS_DIR / name
        _write_if_changed(out / PLOTS_DIR / name, png)
    _write_if_changed(paths["cycle_time"], plot_cycle_times(cells))
    if readme is not None:
        update_readme(readme, rows)
        paths["readme"] = pathlib.Path(readme)
    return {k: str(v) for k, v in paths.items()}


__all__ = ["ABLATIONS", "ABLATIONS_NOT_BUILT", "BUDGETS", "Cell", "ReproduceConfig", "ReproduceError", "format_rate",
           "matrix", "render_ablations", "render_headline", "render_readme_table", "render_table1", "reproduce",
           "run_cell", "seed_commands", "summary_rows", "time_to_target", "training_epsilon", "update_readme",
           "with_flags", "write_outputs"]
