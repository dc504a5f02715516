"""The vendor's perturbation-grid protocol (paper Sec. V-B), one protocol for every policy.

Start at the nominal pose and make ``attempts`` insertions with an rz error below ``rz_max_deg``; then widen
the x/y perturbation in ``step`` increments along an outward square spiral on the 2-D grid, ``attempts`` at
each grid point, until ``stop_after`` consecutive attempts fail. The result is the largest perturbation
solved (every attempt at that grid point succeeded, or ``solve_rate`` of them) and the largest with any
success. :func:`plot_sweep` draws success against offset. :func:`vendor_sweep` takes any policy (the
spiral baseline, the demonstrator or a trained actor) and gives each the same grid, the same rz error draws
for the same seed and the same stopping rule (``spiral_sweep`` is its former name).

Usage::

    result = vendor_sweep("nist-usb", attempts=10)
    print(result["largest_solved_m"])
    plot_sweep(result, "sweep.png")
"""

from __future__ import annotations

import math
import pathlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from shield_data.errors import ConfigError
from shield_data.progress import Note, ProgressSink, StageAdvanced, StageFinished, StageStarted, emit
from shield_data.sim_collect.collector import episode_seed, run_episode
from shield_data.sim_collect.policies import Policy, make_scripted_policy
from shield_data.sim_collect.tasks import TaskSpec, apply_condition, get_task


def spiral_grid(max_ring: int) -> Iterator[tuple[int, int]]:
    """Grid points (i, j) from the centre outward on a square spiral, ring by ring up to ``max_ring``:
    (0,0), (1,0), (1,1), (0,1), (-1,1), (-1,0), (-1,-1), (0,-1), (1,-1), (2,-1), ..."""
    yield 0, 0
    for n in range(1, max_ring + 1):
        i, j = n, -(n - 1)
        for _ in range(2 * n - 1):  # up the right side
            yield i, j
            j += 1
        for _ in range(2 * n):  # along the top, leftward
            yield i, j
            i -= 1
        for _ in range(2 * n):  # down the left side
            yield i, j
            j -= 1
        for _ in range(2 * n + 1):  # along the bottom, rightward (ends at (n, -n))
            yield i, j
            i += 1


def _sweep(points: Iterator[tuple[float, float]], attempt: Callable[[float, float, int], bool], *, attempts: int,
           stop_after: int, solve_rate: float,
           progress: ProgressSink | None = None) -> tuple[list[dict[str, Any]], str]:
    """The protocol's loop over grid offsets; ``attempt(x, y, k)`` runs attempt k at offset (x, y).

    Stops after ``stop_after`` failed attempts in a row (across grid points); the grid point it stops at is
    recorded with the attempts made and is not counted as solved."""
    out: list[dict[str, Any]] = []
    failed_in_a_row, k = 0, 0
    for x, y in points:
        ok = done = 0
        stop = False
        for _ in range(attempts):
            success = bool(attempt(x, y, k))
            ok, done, k = ok + success, done + 1, k + 1
            failed_in_a_row = 0 if success else failed_in_a_row + 1
            if failed_in_a_row >= stop_after:
                stop = True
                break
        solved = done == attempts and ok >= solve_rate * attempts - 1e-9
        out.append({"offset_m": [x, y], "radius_m": math.hypot(x, y), "ring_m": max(abs(x), abs(y)),
                    "successes": ok, "attempts": done, "solved": solved})
        emit(progress, Note(f"sweep offset {1e3 * out[-1]['radius_m']:.2f} mm: {ok}/{done}"))
        emit(progress, StageAdvanced("sweep", done=len(out)))
        if stop:
            return out, "consecutive_failures"
    return out, "max_offset"


def vendor_sweep(task: str | TaskSpec = "nist-usb", *, policy: str | Policy = "spiral", step: float = 0.0005,
                 attempts: int = 10, rz_max_deg: float = 2.0, stop_after: int = 2, solve_rate: float = 1.0,
                 max_offset: float = 0.01, seed: int = 0, condition: str = "perturbation", robot: str = "floating",
                 sensor_noise: bool | None = None, progress: ProgressSink | None = None) -> dict[str, Any]:
    """Run the vendor's perturbation-grid protocol and report the largest perturbation solved.

    Args:
        task: task name or spec.
        policy: ``spiral`` / ``scripted``, or any Policy (e.g. a trained actor).
        step: grid spacing in x and y (m), 0.5 mm in the protocol.
        attempts: insertions per grid point (10).
        rz_max_deg: each attempt's rz error is drawn from U[-rz_max, rz_max] (degrees; the protocol's < 2).
        stop_after: consecutive failed attempts that end the sweep.
        solve_rate: fraction of a point's attempts that must succeed for it to count as solved (1.0: all).
        max_offset: the sweep also ends beyond this ring (m), a safety bound.
        seed: seeds the rz errors and the episodes.
        condition: the task condition (``tasks.CONDITIONS``).
        robot: the env's robot (``arm.ROBOTS``: floating | iiwa).
        sensor_noise: the env's sensor noise (None: the env's default, on; False: exact signals).
        progress: gets the ``sweep`` stage's events: a ``Note`` with each grid point's result as it finishes.

    Returns:
        A JSON-able dict: the settings, ``points`` (offset, radius, ring, successes, attempts, solved, the
        attempts' rz errors ``rz_deg``, in sweep order), ``largest_solved_m`` (Euclidean radius of the
        farthest solved point), ``largest_solved_ring_m`` (its max(|x|, |y|)), ``solved_square_m`` (the
        largest ring up to which every grid point is solved: the square around the nominal pose solved
        throughout; None if the nominal point fails), ``largest_success_m`` (the farthest point with any
        success), ``stopped`` and totals.
    """
    from shield_data.sim_collect.env import InsertionEnv

    if step <= 0 or attempts < 1 or stop_after < 1 or not 0 < solve_rate <= 1 or max_offset < 0:
        settings = {"step": step, "attempts": attempts, "stop_after": stop_after, "solve_rate": solve_rate,
                    "max_offset": max_offset}
        raise ConfigError("sweep", settings, "needs step > 0, attempts >= 1, stop_after >= 1, 0 < solve_rate <= 1, "
                                             "max_offset >= 0")
    spec = get_task(task) if isinstance(task, str) else task
    pol = make_scripted_policy(policy, apply_condition(spec, condition)) if isinstance(policy, str) else policy
    env = InsertionEnv(spec, getattr(pol, "modality", None) or "pose-ft", condition=condition, robot=robot,
                       sensor_noise=sensor_noise)
    rng = np.random.default_rng([seed, 2])
    rz_max = math.radians(rz_max_deg)
    rz_drawn: list[float] = []

    def attempt(x: float, y: float, k: int) -> bool:
        rz = float(rng.uniform(-rz_max, rz_max))  # one draw per attempt whatever the policy: the same errors
        rz_drawn.append(math.degrees(rz))
        return run_episode(env, pol, seed=episode_seed(seed, k), index=k,
                           options={"offset": (x, y, 0.0, rz)}).success

    max_ring = math.floor(max_offset / step + 1e-9)
    points = ((i * step, j * step) for i, j in spiral_grid(max_ring))
    emit(progress, StageStarted("sweep", unit="pt"))
    records, stopped = _sweep(points, attempt, attempts=attempts, stop_after=stop_after, solve_rate=solve_rate,
                              progress=progress)
    emit(progress, StageFinished("sweep"))
    env.close()
    k0 = 0
    for r in records:
        r["rz_deg"], k0 = rz_drawn[k0:k0 + r["attempts"]], k0 + r["attempts"]
    solved = [r for r in records if r["solved"]]
    return {
        "task": env.spec_task.name, "condition": env.condition, "policy": getattr(pol, "name", str(policy)),
        "robot": env.robot, "sensor_noise": env.sensor_noise.enabled,
        "protocol": "perturbation grid, outward square spiral (paper Sec. V-B, vendor 2)",
        "step_m": step, "attempts": attempts, "rz_max_deg": rz_max_deg, "stop_after": stop_after,
        "solve_rate": solve_rate, "max_offset_m": max_offset, "seed": seed,
        "points": records, "stopped": stopped,
        "largest_solved_m": max((r["radius_m"] for r in solved), default=None),
        "largest_solved_ring_m": max((r["ring_m"] for r in solved), default=None),
        "solved_square_m": _solved_square(records, step),
        "largest_success_m": max((r["radius_m"] for r in records if r["successes"]), default=None),
        "episodes": sum(r["attempts"] for r in records), "successes": sum(r["successes"] for r in records),
    }


spiral_sweep = vendor_sweep
"""The former name of :func:`vendor_sweep` (it always took any policy)."""


def _solved_square(records: list[dict[str, Any]], step: float) -> float | None:
    """The largest ring n * step such that every grid point of rings 0..n was swept and solved."""
    rings: dict[int, list[bool]] = {}
    for r in records:
        rings.setdefault(round(r["ring_m"] / step), []).append(r["solved"])
    best = None
    for n in range(max(rings, default=-1) + 1):
        full = len(rings.get(n, [])) == max(1, 8 * n)  # ring n of the square spiral has 8n points
        if not (full and all(rings[n])):
            break
        best = n * step
    return best


def plot_sweep(result: dict[str, Any], png_path: str | pathlib.Path) -> pathlib.Path:
    """Save success against offset (left: each grid point, and each ring's mean as a step line, the shape of
    the paper's vendor comparison) and the grid map (right) as a PNG; returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = result["points"]
    if not pts:
        raise ConfigError("result.points", pts, "the sweep has no grid points to plot")
    xy = np.array([p["offset_m"] for p in pts]) * 1e3
    rate = np.array([p["successes"] / max(p["attempts"], 1) for p in pts])
    radius = np.array([p["radius_m"] for p in pts]) * 1e3
    solved = np.array([p["solved"] for p in pts])
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4.2))
    ax1.scatter(radius[solved], rate[solved], c="tab:green",
                label=f"solved (>= {result['solve_rate']:.0%} of attempts)")
    ax1.scatter(radius[~solved], rate[~solved], c="tab:red", marker="x", label="not solved")
    ring = np.array([p["ring_m"] for p in pts]) * 1e3
    levels = np.unique(ring)
    ax1.step(levels, [rate[ring == v].mean() for v in levels], where="mid", color="tab:blue",
             label="mean per ring (max(|x|, |y|))")
    if result.get("largest_solved_m") is not None:
        ax1.axvline(result["largest_solved_m"] * 1e3, color="gray", ls="--",
                    label=f"largest solved {result['largest_solved_m'] * 1e3:.2f} mm")
    if result.get("solved_square_m") is not None:
        ax1.axvline(result["solved_square_m"] * 1e3, color="tab:green", ls=":",
                    label=f"solved throughout to ring {result['solved_square_m'] * 1e3:.2f} mm")
    ax1.set_xlabel("x/y perturbation |offset| (mm)")
    ax1.set_ylabel(f"success rate (up to {result['attempts']} attempts)")
    ax1.set_ylim(-0.05, 1.05)
    ax1.legend(loc="lower left")
    sc = ax2.scatter(xy[:, 0], xy[:, 1], c=rate, cmap="RdYlGn", vmin=0, vmax=1, s=80, edgecolors="k")
    ax2.plot(xy[:, 0], xy[:, 1], color="gray", lw=0.5)
    ax2.set_aspect("equal")
    ax2.set_xlabel("x offset (mm)")
    ax2.set_ylabel("y offset (mm)")
    fig.colorbar(sc, ax=ax2, label="success rate")
    robot = f", {result['robot']}" + (", noise" if result.get("sensor_noise") else "") if "robot" in result else ""
    fig.suptitle(f"{result['task']} ({result['condition']}{robot}), {result['policy']}: perturbation-grid sweep, "
                 f"step {result['step_m'] * 1e3:g} mm, rz < {result['rz_max_deg']:g} deg")
    fig.tight_layout()
    path = pathlib.Path(png_path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_comparison(results: list[dict[str, Any]], png_path: str | pathlib.Path, *,
                    reference_m: float | None = 0.002) -> pathlib.Path:
    """Bars of each sweep's largest solved offset, grouped by task, one colour per policy (the paper's Fig.
    "comparison of maximum perturbation"); ``reference_m`` draws the vendors' reported range. Returns the path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not results:
        raise ConfigError("results", results, "no sweep results to compare")
    tasks = list(dict.fromkeys(r["task"] for r in results))
    policies = list(dict.fromkeys(r["policy"] for r in results))
    width = 0.8 / len(policies)
    fig, ax = plt.subplots(figsize=(max(5.0, 1.8 * len(tasks) + 2), 4))
    for k, pol in enumerate(policies):
        label: str | None = pol
        for i, task in enumerate(tasks):
            r = next((r for r in results if r["task"] == task and r["policy"] == pol), None)
            if r is None:
                continue
            v = 1e3 * (r.get("largest_solved_m") or 0.0)
            ax.bar(i + (k - (len(policies) - 1) / 2) * width, v, width, color=f"C{k}", label=label)
            label = None
    if reference_m is not None:
        ax.axhline(1e3 * reference_m, color="gray", ls="--", label=f"vendors (paper) ~{1e3 * reference_m:g} mm")
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("largest solved x/y perturbation (mm)")
    ax.legend()
    fig.tight_layout()
    path = pathlib.Path(png_path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
