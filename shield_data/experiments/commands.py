"""The ``shield-data`` command lines of a cell's steps (argv after ``shield-data``): what a cell runs, and what
``commands.md`` records, so that every step can be rerun by hand."""

from __future__ import annotations

import pathlib
from collections.abc import Sequence

from shield_data.errors import ConfigError
from shield_data.experiments.layout import POLICIES_DIR
from shield_data.experiments.matrix import (
    DEMO_SEED,
    EVAL_SEED,
    HEADLINE_CHUNK,
    HEADLINE_SEED,
    SWEEP_SEED,
    Cell,
)


def sim_flags(cell: Cell) -> list[str]:
    """The task, robot, condition and sensor-noise options every step of ``cell`` shares."""
    return ["--task", cell.task, "--robot", cell.robot, "--condition", cell.condition,
            *([] if cell.sensor_noise else ["--no-sensor-noise"])]


def epsilon_arg(cell: Cell, epsilon: Sequence[float] | None = None) -> str:
    """``--epsilon``'s value: ``epsilon``, else the cell's held-out bound."""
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


def eval_command(cell: Cell, policy: str | pathlib.Path, out: pathlib.Path, workers: int, *,
                 episodes: int | None = None, seed: int = EVAL_SEED) -> list[str]:
    """A held-out ``eval`` of ``policy`` at the cell's ε: ``episodes`` (default the cell's) from base ``seed``."""
    n = cell.eval_episodes if episodes is None else episodes
    return ["eval", "--policy", str(policy), *sim_flags(cell), "--epsilon", epsilon_arg(cell),
            "--episodes", str(n), "--seed", str(seed), "--out", str(out), "--workers", str(workers)]


def seed_commands(cell: Cell, work: pathlib.Path, seed: int, workers: int) -> dict[str, list[str]]:
    """The collect, convert, train and eval command lines of one training seed.

    The demonstrations and the training run use the cell's ``fit_epsilon``, the held-out eval its
    ``epsilon``; ``train_flags`` are set on the train command."""
    b = cell.budget
    logs, ds, run, ev = work / f"demo_logs_{seed}", work / f"dataset_{seed}", work / f"run_{seed}", \
        work / f"eval_{seed}.json"
    repo = f"local/{cell.name}-{seed}"
    w = ["--workers", str(workers)]
    fit = epsilon_arg(cell, cell.fit_epsilon)
    collect = ["collect", "--policy", cell.demo_policy, "--episodes", str(b.demos), "--seed", str(DEMO_SEED + seed),
               "--out", str(logs), *sim_flags(cell), "--epsilon", fit, "--modality", cell.modality, *w]
    convert = ["convert", str(logs), "--repo-id", repo, "--root", str(ds), *w]
    train = ["train", "--dataset", str(ds), "--repo-id", repo, "--seed", str(seed), "--out", str(run),
             *sim_flags(cell), "--epsilon", fit, "--modality", cell.modality,
             "--corrector", cell.corrector, "--cpu-minutes", repr(b.cpu_minutes),
             "--online-minutes", repr(b.online_minutes), "--online-episodes", str(b.online_episodes),
             "--offline-steps", str(b.offline_steps), "--validation-episodes", str(b.validation_episodes),
             *b.train_extra]
    train = with_flags(train, cell.train_flags)
    if not cell.demos:  # no dataset: the run learns from its own online episodes only
        train = with_flags(without_options(train, ("--dataset", "--repo-id")), ("--no-demos", "--offline-steps", "0"))
    return {"collect": collect, "convert": convert, "train": train, "eval": eval_command(cell, run, ev, workers)}


def resume_command(run: pathlib.Path) -> list[str]:
    """Continue a killed training run from its checkpoint."""
    # --out beside --resume: cli.cmd_train prints ``cfg.out``, which --resume alone leaves None
    return ["train", "--resume", str(run), "--out", str(run)]


def sweep_command(cell: Cell, policy: str, out: pathlib.Path) -> list[str]:
    """The vendor protocol's sweep of ``policy`` (``eval --sweep``) at the cell's robot, noise and condition."""
    b = cell.budget
    return ["eval", "--policy", policy, *sim_flags(cell), "--sweep", "--sweep-attempts", str(b.sweep_attempts),
            "--sweep-max-offset", repr(b.sweep_max_offset), "--seed", str(SWEEP_SEED), "--out", str(out)]


def headline_commands(cell: Cell, out: pathlib.Path, work: pathlib.Path, workers: int) -> list[list[str]]:
    """The headline cell's eval command lines: chunk c evaluates ``policies/SOURCE`` on ``HEADLINE_CHUNK``
    episodes (the last chunk the rest) from base seed ``HEADLINE_SEED + c``, at the source cell's ε."""
    assert cell.source is not None and cell.headline_episodes is not None
    policy = pathlib.Path(out) / POLICIES_DIR / cell.source
    return [eval_command(cell, policy, work / f"eval_{c:03d}.json", workers,
                         episodes=min(HEADLINE_CHUNK, cell.headline_episodes - start), seed=HEADLINE_SEED + c)
            for c, start in enumerate(range(0, cell.headline_episodes, HEADLINE_CHUNK))]
