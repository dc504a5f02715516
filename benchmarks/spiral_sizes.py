"""The spiral's reach against the reset bound: the task's tuning beside spirals sized to the square (issue 20).

The task's spiral tuning (``TaskSpec.spiral``) was fitted under the vendors' grid protocol: 10 mm/s along a
0.5 mm-pitch spiral that restarts past 5 mm. Its path to radius r is about pi r^2 / pitch long, so in the
10 s episode it reaches about 3.9 mm, short of a +-4 mm square's corners (5.66 mm out). An integrator facing
a wider bound would size the spiral to it: faster, wider and restarting past the corners. This measures
each spec on the CLI's cell (iiwa, sensor noise, yaw +-2 deg) at each bound, on probe seeds (30000, which
no training, validation or held-out stream uses), with a straight plunge for the geometry alone.

    .venv/bin/python benchmarks/spiral_sizes.py --episodes 200 --out benchmarks/results/spiral_sizes.json

Prints ``<eps>mm.<spec>.success: k/n`` with the Wilson 95 % interval and the mean insertion time of the
successes; ends with ``ratio: R``, the best sized spec's success at +-4 mm over the tuned spiral's there.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import functools
import json
import math
import pathlib
import sys
import time

from learn_3mm import Plunge  # the straight plunge, as learn_3mm and learn_cell run it

SPECS = {
    "tuned": "spiral",
    "sized-4mm": "spiral:pitch=0.0007,spiral_speed=0.015,max_radius=0.006",
    "sized-6mm": "spiral:pitch=0.0008,spiral_speed=0.02,max_radius=0.009",
}
"""The task's tuning, and two spirals sized by hand on these probe seeds: restart past the square's corner
(5.66 mm at +-4 mm, 8.5 mm at +-6 mm), and a speed and pitch that reach it inside the episode."""
PROBE_SEED = 30_000


def run_one(job: tuple[str, float, str, int, str]) -> dict:
    from shield_data.sim_collect.collector import episode_seed, run_episode
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.evaluate import wilson_interval

    task_name, eps_mm, key, n, robot = job
    e = eps_mm / 1e3
    task = get_task(task_name).replace(epsilon=(e, e, 0.001, math.radians(2.0)))
    env = InsertionEnv(task, "pose-ft", robot=robot, sensor_noise=True)
    spec = SPECS.get(key, key)
    t0 = time.process_time()
    make = Plunge if key == "plunge" else functools.partial(make_scripted_policy, spec, task)
    res = [run_episode(env, make(), seed=episode_seed(PROBE_SEED, i)) for i in range(n)]
    k = sum(r.success for r in res)
    times = [r.steps / task.control_hz for r in res if r.success]
    return {"epsilon_mm": eps_mm, "policy": key, "spec": spec, "k": k, "n": n,
            "wilson95": list(wilson_interval(k, n)), "time_mean_s": sum(times) / len(times) if times else None,
            "cpu_s": time.process_time() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="nist-usb")
    ap.add_argument("--robot", default="iiwa", choices=("iiwa", "floating"))
    ap.add_argument("--epsilon-mm", type=float, nargs="+", default=[3.0, 4.0, 6.0])
    ap.add_argument("--specs", nargs="+", default=[*SPECS, "plunge"], help="names in SPECS, spiral specs, plunge")
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", type=pathlib.Path, default=None, help="write the rows as JSON (refuses to overwrite)")
    args = ap.parse_args(argv)
    if args.out is not None and args.out.exists():
        print(f"spiral_sizes: error: --out={str(args.out)!r}: exists already, not overwriting", file=sys.stderr)
        return 2
    jobs = [(args.task, e, key, args.episodes, args.robot) for e in args.epsilon_mm for key in args.specs]
    with cf.ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(run_one, jobs))
    for r in rows:
        t = "-" if r["time_mean_s"] is None else f"{r['time_mean_s']:.2f} s"
        lo, hi = r["wilson95"]
        print(f"{r['epsilon_mm']:g}mm.{r['policy']}.success: {r['k']}/{r['n']} [{100 * lo:.1f}, {100 * hi:.1f}] %  {t}")
    if args.out is not None:
        from shield_data.files import write_atomic

        write_atomic(args.out, json.dumps({"task": args.task, "robot": args.robot, "sensor_noise": True, "yaw_deg": 2.0,
                                        "probe_seed": PROBE_SEED, "rows": rows}, indent=1))
    at4 = {r["policy"]: r["k"] / r["n"] for r in rows if r["epsilon_mm"] == 4.0}
    sized = [v for k, v in at4.items() if k not in ("tuned", "plunge")]
    if "tuned" in at4 and sized and at4["tuned"] > 0:
        print(f"ratio: {max(sized) / at4['tuned']:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
