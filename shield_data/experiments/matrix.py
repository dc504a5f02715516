"""The experiment matrix as data: presets, budgets, the seeds' streams, the cells of each preset (Table I, the
45° transfer, key-lock, the spiral baselines, the ablations, the headline cell) and their Table I bound.

A *cell* is one entry of the paper's tables: a connector, a modality, a condition (and for key-lock a
perturbation bound b). :func:`matrix` lists a preset's cells in run order; nothing here runs anything.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

from shield_data.errors import ConfigError
from shield_data.sim_collect.tasks import NIST_EPSILON, get_task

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
