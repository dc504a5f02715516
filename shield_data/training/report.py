"""``shield-data report``: a training run's metrics as PNG plots (wall time and env steps) and a one-screen summary.

Reads what ``training.train.train`` leaves in a run directory: ``train_log.jsonl`` (one JSON object per offline
chunk, online episode and validation) and ``config.json`` (the run's config, with a ``summary`` once the run
has finished). A killed run is reported too: its partial last log line is skipped and it has no summary.
The newer trainer's optional columns (``env_steps``, ``action_scale``, ``corrections``, ``replay_sources``,
...) are plotted where present. Usage::

    result = report(ReportConfig(run_dir))      # writes run_dir/report/report_{wall,env_steps}.png
    print(summary_text(result))
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

import numpy as np

from shield_data.errors import ConfigError, ShieldDataError

TARGET_SUCCESS = 0.99
"""The rolling success rate whose first full window the summary times ("time to 99%")."""
PLOTS = {"wall_s": "report_wall.png", "env_steps": "report_env_steps.png"}
"""The figure written per x-axis: wall time since the run started (s) and cumulative online env steps."""
SOURCES = ("demo", "agent", "correction")
"""The replay sources, bottom to top of the stacked replay plot (``schema.ActionSource`` labels)."""
INCOMPLETE = "no summary: run incomplete or still running"


class ReportError(ShieldDataError):
    """A run's training log or config is missing, empty or malformed (names the file and the line)."""

    def __init__(self, path: object, why: str, line: int | None = None) -> None:
        self.path, self.line = path, line
        super().__init__(f"{path}{'' if line is None else f':{line}'}: {why}")


@dataclasses.dataclass
class ReportConfig:
    """``shield-data report``: plot a training run against wall time and env steps (PNG) and summarise it."""

    run_dir: pathlib.Path
    """the training run directory (what shield-data train --out wrote), finished, killed or still running."""
    out: pathlib.Path | None = None
    """directory for the PNGs (default RUN_DIR/report); must not exist, or be empty."""

    def __post_init__(self) -> None:
        self.run_dir = pathlib.Path(self.run_dir)
        self.out = self.run_dir / "report" if self.out is None else pathlib.Path(self.out)


# ------------------------------------------------------------------------------------------------ reading
def read_train_log(path: pathlib.Path) -> tuple[list[dict[str, Any]], bool]:
    """The rows of ``train_log.jsonl`` and whether a partial last line (a killed run's) was skipped.

    Raises:
        ReportError: the file is missing or has no rows, or a line other than an unterminated last one is
            not a JSON object with a ``phase``.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ReportError(path, "no training log: not a run directory, or the run has not started")
    text = path.read_text()
    lines = text.split("\n")
    rows: list[dict[str, Any]] = []
    skipped = False
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines) and not text.endswith("\n"):  # cut off mid-write: the run was killed
                skipped = True
                continue
            raise ReportError(path, f"not JSON ({exc.msg}): {line[:80]!r}", line=i) from None
        if not isinstance(row, dict) or not isinstance(row.get("phase"), str):
            raise ReportError(path, f"not a metrics row (a JSON object with a 'phase'): {line[:80]!r}", line=i)
        rows.append(row)
    if not rows:
        raise ReportError(path, "empty: no metrics logged yet")
    return rows, skipped


def _run_config(run_dir: pathlib.Path) -> dict[str, Any]:
    """``config.json`` of a run ({} when absent: a run killed before its first checkpoint)."""
    from shield_data.training.run_dir import RunDir

    return RunDir(run_dir).read_config(missing_ok=True, error=ReportError)


def _col(rows: list[dict[str, Any]], key: str) -> np.ndarray:
    """Column ``key`` as floats, NaN where a row lacks it (or holds null)."""
    out = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        v = r.get(key)
        if isinstance(v, (bool, int, float)):
            out[i] = float(v)
    return out


def _has(rows: list[dict[str, Any]], key: str) -> bool:
    return any(r.get(key) is not None for r in rows)


def _env_steps(online: list[dict[str, Any]]) -> np.ndarray:
    """Cumulative env steps after each online episode: the logged ``env_steps``, else the running sum of
    ``steps``."""
    out, total = np.zeros(len(online)), 0.0
    for i, r in enumerate(online):
        if isinstance(r.get("env_steps"), (int, float)):
            total = float(r["env_steps"])
        else:
            total += float(r.get("steps") or 0)
        out[i] = total
    return out


# ------------------------------------------------------------------------------------------------ summary
def run_window(train: dict[str, Any]) -> int:
    """The rolling-success window of a run from its config.json ``train`` section; ``TrainConfig.window``'s
    default where the section has none (a run written before it was recorded)."""
    from shield_data.training.config import ValidationConfig

    return int(train.get("window") or 0) or int(ValidationConfig.__dataclass_fields__["window"].default)


def _window_fill(online: list[dict[str, Any]], train: dict[str, Any]) -> np.ndarray:
    """Per online row, the episodes in the run's rolling window: the logged ``window_n``, else (a log written
    before it was logged) the final-level episodes so far. The loop's window counts only episodes at the
    final curriculum level; it is full once that many of them have run (a partial window's rate says little:
    one success reads 1.0)."""
    level = _col(online, "curriculum_level")
    levels = (train.get("curriculum") or {}).get("levels") if isinstance(train.get("curriculum"), dict) else None
    final_level = (int(levels) - 1) if levels else (float(np.nanmax(level)) if online and
                                                     not np.all(np.isnan(level)) else None)
    at_final = np.cumsum(level == final_level) if final_level is not None else np.zeros(len(online))
    logged = _col(online, "window_n")
    return np.where(np.isnan(logged), at_final, logged)


def _run_wall(rows: list[dict[str, Any]]) -> tuple[list[float], list[int]]:
    """Per row, the run's wall seconds since it started and the processes it has run in so far: a resumed
    process's clock starts at 0 again, so the seconds add up over processes (the time between a kill and the
    resume is not counted)."""
    offset = last = 0.0
    processes = 1
    walls, procs = [], []
    for r in rows:
        wall = r.get("wall_s")
        if isinstance(wall, (int, float)):
            if wall < last:  # the clock of a resumed process
                offset += last
                processes += 1
            last = float(wall)
        walls.append(offset + last)
        procs.append(processes)
    return walls, procs


def time_to_target(rows: list[dict[str, Any]], train: dict[str, Any],
                   target: float | None = None) -> dict[str, Any] | None:
    """When a run's rolling success first reached ``target`` (default :data:`TARGET_SUCCESS`) over a full
    window of episodes at the final curriculum level, from its log rows and its config.json ``train``
    section; None: it did not (within its budget).

    Returns the episode, ``env_steps`` (cumulative online env steps), ``cpu_s`` and ``wall_s``: the run's
    wall seconds from its start, offline phase included, summed over its processes (``processes``)."""
    target = TARGET_SUCCESS if target is None else target
    window = run_window(train)
    at = [i for i, r in enumerate(rows) if r["phase"] == "online"]
    online = [rows[i] for i in at]
    fill, rolling, env = _window_fill(online, train), _col(online, "recent_success"), _env_steps(online)
    walls, procs = _run_wall(rows)
    for j, i in enumerate(at):
        if fill[j] >= window and rolling[j] >= target:
            r = rows[i]
            return {"target": target, "window": window, "episode": r.get("episode", j), "env_steps": int(env[j]),
                    "cpu_s": r.get("cpu_s"), "wall_s": walls[i], "processes": procs[i]}
    return None


def read_time_to_target(run_dir: pathlib.Path, target: float | None = None) -> dict[str, Any] | None:
    """:func:`time_to_target` of a run directory (its ``train_log.jsonl`` and ``config.json``)."""
    from shield_data.training.run_dir import TRAIN_LOG

    run_dir = pathlib.Path(run_dir)
    rows, _ = read_train_log(run_dir / TRAIN_LOG)
    return time_to_target(rows, _run_config(run_dir).get("train") or {}, target)


def _rate(x: float | None) -> str:
    return "-" if x is None else f"{x:.3f}"


def summarize(run_dir: pathlib.Path, rows: list[dict[str, Any]], config: dict[str, Any],
              skipped_partial: bool = False) -> dict[str, Any]:
    """The summary numbers of a run from its log rows and config (what :func:`summary_text` prints)."""
    train = config.get("train") if isinstance(config.get("train"), dict) else {}
    summary = config.get("summary") if isinstance(config.get("summary"), dict) else None
    online = [r for r in rows if r["phase"] == "online"]
    validation = [r for r in rows if r["phase"] == "validation"]
    phases: dict[str, int] = {}
    for r in rows:
        phases[r["phase"]] = phases.get(r["phase"], 0) + 1
    env = _env_steps(online)
    level = _col(online, "curriculum_level")
    rolling = _col(online, "recent_success")
    window = run_window(train)
    levels = (train.get("curriculum") or {}).get("levels") if isinstance(train.get("curriculum"), dict) else None
    fill = _window_fill(online, train)
    ok = (fill >= window) & ~np.isnan(rolling)
    best = float(np.max(rolling[ok])) if ok.any() else None
    hit = time_to_target(rows, train)
    first = None if hit is None else {k: hit[k] for k in ("episode", "wall_s", "env_steps")}
    last = online[-1] if online else {}
    replay: dict[str, int] | None = None
    if isinstance(last.get("replay_sources"), dict):
        replay = {str(k): int(v) for k, v in last["replay_sources"].items()}
    elif summary and isinstance(summary.get("replay_source_counts"), dict):
        replay = {str(k): int(v) for k, v in summary["replay_source_counts"].items()}
    replay_total = last.get("replay", summary.get("replay_size") if summary else None)
    val_last = validation[-1] if validation else None
    return {
        "run_dir": str(run_dir),
        "task": train.get("task", config.get("task")), "modality": train.get("modality", config.get("modality")),
        "robot": train.get("robot"), "seed": train.get("seed", summary.get("seed") if summary else None),
        "phases": phases,
        "online_episodes": len(online),
        "successes": sum(bool(r.get("success")) for r in online),
        "env_steps": int(env[-1]) if online else 0,
        "wall_s": max((float(r["wall_s"]) for r in rows if isinstance(r.get("wall_s"), (int, float))),
                      default=None),
        "window": window,
        "window_fill": int(min(fill[-1], window)) if online else 0,
        "final_rolling_success": None if not online or math.isnan(rolling[-1]) else float(rolling[-1]),
        "best_rolling_success": best,
        "first_target": first,
        "curriculum_level": None if not online or math.isnan(level[-1]) else int(level[-1]),
        "curriculum_levels": int(levels) if levels else None,
        "action_scale": last.get("action_scale"),
        "corrections": last.get("corrections"),
        "correction_steps": last.get("correction_steps"),
        "actors": len({r["actor"] for r in online if "actor" in r}) or None,
        "replay_sources": replay,
        "replay": replay_total,
        "learner_steps": rows[-1].get("learner_steps"),
        "validations": len(validation),
        "last_validation": None if val_last is None else {k: val_last.get(k) for k in
                                                          ("successes", "episodes", "passed", "learner_steps")},
        "stop_reason": summary.get("stop_reason") if summary else None,
        "skipped_partial_line": skipped_partial,
    }


def summary_text(s: dict[str, Any]) -> str:
    """The one-screen summary of :func:`summarize`'s numbers (under 25 lines)."""
    eps, succ = s["online_episodes"], s["successes"]
    pct = f" ({100 * succ / eps:.1f}%)" if eps else ""
    wl = f" (window {s['window_fill']}/{s['window']} at final level)"
    first = s["first_target"]
    reach = ("not reached" if first is None else
             f"{first['wall_s']:.1f} s wall, {first['env_steps']} env steps (episode {first['episode']})")
    level = "-" if s["curriculum_level"] is None else str(s["curriculum_level"])
    if s["curriculum_levels"] is not None:
        level += f" of 0..{s['curriculum_levels'] - 1}"
    if s["action_scale"] is not None:
        level += f", action scale {s['action_scale']:.3g}"
    corr = "not logged" if s["corrections"] is None else str(s["corrections"])
    if s["correction_steps"] is not None:
        corr += f" ({s['correction_steps']} steps)"
    replay = (", ".join(f"{k} {v}" for k, v in s["replay_sources"].items()) if s["replay_sources"] else
              "by source not logged")
    if s["replay"] is not None:
        replay += f"; total {s['replay']}"
    wall = "-" if s["wall_s"] is None else f"{s['wall_s']:.1f} s"
    lines = [
        f"run: {s['run_dir']}",
        f"task {s['task']}  modality {s['modality']}  robot {s['robot']}  seed {s['seed']}",
        "phases: " + ", ".join(f"{p} ({n} rows)" for p, n in s["phases"].items()),
        f"online episodes: {eps}, successes {succ}{pct}; {s['env_steps']} env steps, {wall} wall",
        f"rolling success: final {_rate(s['final_rolling_success'])}{wl}, "
        f"best full window {_rate(s['best_rolling_success'])}",
        f"first rolling >= {TARGET_SUCCESS:.0%}: {reach}",
        f"curriculum level: {level}",
        f"corrections: {corr}",
        f"replay: {replay}",
        f"learner steps: {s['learner_steps']}",
    ]
    if s["actors"]:
        lines.append(f"actors: {s['actors']}")
    if s["validations"]:
        v = s["last_validation"]
        lines.append(f"validations: {s['validations']}; last {v['successes']}/{v['episodes']} "
                     f"({'passed' if v['passed'] else 'not passed'}) at {v['learner_steps']} learner steps")
    lines.append(f"stop: {s['stop_reason'] or INCOMPLETE}")
    if s["skipped_partial_line"]:
        lines.append("note: skipped a partial last line of train_log.jsonl (the run was killed mid-write)")
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ plots
def _plot(path: pathlib.Path, xkey: str, rows: list[dict[str, Any]], s: dict[str, Any]) -> None:
    """One figure, a panel per quantity, against ``xkey`` (wall_s | env_steps); created exclusively."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    online = [r for r in rows if r["phase"] == "online"]
    env = _env_steps(online)
    by_wall = xkey == "wall_s"

    def x(sub: list[dict[str, Any]]) -> np.ndarray:
        return _col(sub, "wall_s") if by_wall else env

    # losses and Q: offline chunks too on the wall-time axis (they take no env steps)
    learn = [r for r in rows if r["phase"] in ("offline", "online")] if by_wall else online
    lx = _col(learn, "wall_s") if by_wall else env
    ox = x(online)
    panels = ["success", "curriculum"] + (["corrections"] if _has(online, "corrections") else []) + \
             ["critic", "actor", "q", "replay"]
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(10, 1.9 * len(panels) + 0.6),
                             constrained_layout=True, squeeze=False)
    ax = dict(zip(panels, axes[:, 0]))
    where = f"{s['task']} · {s['modality']} · {s['robot']} · seed {s['seed']}"
    fig.suptitle(f"{where}: against {'wall time' if by_wall else 'env steps'}")

    a = ax["success"]
    if online:
        a.scatter(ox, _col(online, "success"), s=6, alpha=0.35, color="tab:gray", label="episode success")
        a.plot(ox, _col(online, "recent_success"), color="tab:blue", label="rolling success")
    a.axhline(TARGET_SUCCESS, color="tab:green", lw=0.8, ls=":", label=f"{TARGET_SUCCESS:.0%}")
    val = [r for r in rows if r["phase"] == "validation"]
    if val:
        if by_wall:
            vx = _col(val, "wall_s")
        else:  # a validation sits at the env steps of the online episode logged before it
            seen, vx, k = 0.0, [], 0
            for r in rows:
                if r["phase"] == "online":
                    seen, k = env[k], k + 1
                elif r["phase"] == "validation":
                    vx.append(seen)
            vx = np.asarray(vx)
        rate = _col(val, "successes") / np.maximum(_col(val, "episodes"), 1)
        passed = np.array([bool(r.get("passed")) for r in val])
        a.scatter(vx[passed], rate[passed], marker="*", s=90, color="tab:green", label="validation passed", zorder=3)
        a.scatter(vx[~passed], rate[~passed], marker="X", s=60, color="tab:red", label="validation failed", zorder=3)
    a.set_ylim(-0.05, 1.05)
    a.set_ylabel("success")
    a.legend(loc="center right", fontsize=7, ncols=3, framealpha=0.8)

    a = ax["curriculum"]
    if online:
        a.step(ox, _col(online, "curriculum_level"), where="post", color="tab:purple")
    a.set_ylabel("curriculum level", color="tab:purple")
    if _has(online, "action_scale"):
        b = a.twinx()
        b.plot(ox, _col(online, "action_scale"), color="tab:orange")
        b.set_ylabel("action scale", color="tab:orange")

    if "corrections" in ax:
        a = ax["corrections"]
        a.plot(ox, _col(online, "corrections"), color="tab:red")
        a.set_ylabel("corrections (cum.)", color="tab:red")
        if _has(online, "correction_steps"):
            b = a.twinx()
            b.plot(ox, _col(online, "correction_steps"), color="tab:brown", ls="--")
            b.set_ylabel("correction steps", color="tab:brown")

    for key, col, label in (("critic", "critic_loss", "critic loss"), ("actor", "actor_loss", "actor loss"),
                            ("q", "q_mean", "Q mean")):
        a = ax[key]
        y = _col(learn, col)
        a.plot(lx, y, color="tab:blue", marker="." if len(learn) < 50 else None)
        if key == "critic" and np.nanmin(y, initial=np.inf) > 0 and np.isfinite(np.nanmax(y, initial=-np.inf)):
            a.set_yscale("log")
        a.set_ylabel(label)

    a = ax["replay"]
    if _has(online, "replay_sources"):
        srcs = [r.get("replay_sources") or {} for r in online]
        names = [n for n in SOURCES if any(n in d for d in srcs)]
        names += sorted({n for d in srcs for n in d} - set(names))
        a.stackplot(ox, *[[float(d.get(n, 0)) for d in srcs] for n in names], labels=names, alpha=0.8)
        a.legend(loc="upper left", fontsize=7)
        a.set_ylabel("replay by source")
    else:
        if online:
            a.plot(ox, _col(online, "replay"), color="tab:cyan")
        a.set_ylabel("replay size")
    if by_wall and online and learn and learn[0]["phase"] == "offline":
        for a in ax.values():  # where the online phase begins
            a.axvline(float(_col(online[:1], "wall_s")[0]), color="k", lw=0.6, ls="--", alpha=0.5)
    if not online:
        ax["success"].text(0.5, 0.5, "no online episodes", transform=ax["success"].transAxes, ha="center")
    axes[-1, 0].set_xlabel("wall time since start (s)" if by_wall else "env steps (cumulative, online)")
    for a in axes[:, 0]:
        a.grid(alpha=0.3)
    with open(path, "xb") as fh:  # the out directory was checked empty; never overwrite a file
        fig.savefig(fh, format="png", dpi=100)
    plt.close(fig)


def _check_out(out: pathlib.Path) -> None:
    if out.exists() and not out.is_dir():
        raise ConfigError("out", str(out), "exists already and is a file, not a directory; not overwriting")
    if out.exists() and any(out.iterdir()):
        raise ConfigError("out", str(out), "exists already and is not empty, not overwriting")


def report(cfg: ReportConfig) -> dict[str, Any]:
    """Write ``cfg.out/report_wall.png`` and ``report_env_steps.png``; returns :func:`summarize`'s numbers
    with ``plots`` (the PNG paths) added.

    Raises:
        ConfigError: ``cfg.out`` exists and is not an empty directory (checked before anything is read).
        ReportError: the run's training log is missing, empty or malformed, or its config is not JSON.
    """
    from shield_data.training.run_dir import TRAIN_LOG

    assert cfg.out is not None  # __post_init__ fills it
    _check_out(cfg.out)
    rows, skipped = read_train_log(cfg.run_dir / TRAIN_LOG)
    config = _run_config(cfg.run_dir)
    s = summarize(cfg.run_dir, rows, config, skipped)
    cfg.out.mkdir(parents=True, exist_ok=True)
    s["plots"] = []
    for xkey, name in PLOTS.items():
        _plot(cfg.out / name, xkey, rows, s)
        s["plots"].append(str(cfg.out / name))
    return s
