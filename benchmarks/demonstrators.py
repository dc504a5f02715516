"""Scripted-demonstrator and spiral-baseline success rates per task and condition (issue 3's >= 95% of 500).

Runs ``--episodes`` seeded episodes of each policy on every task x condition it supports, in ``--jobs``
processes, and prints ``<policy>.<task>.<condition>.success: k/n`` with the Wilson 95% interval and the
mean insertion time. Ends with ``ratio: R``, the smallest demonstrator success rate over the suite.
``--robot`` picks the embodiment (``floating`` or ``iiwa`` where the env has it), ``--no-noise`` turns the
sensor noise off, ``--yaw-deg`` sets the rz bound of the NIST tasks' reset perturbation (default: the task's).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import math
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.tasks import get_task, supported_pairs
from shield_data.training.evaluate import evaluate_policy


def make_env(name: str, cond: str, robot: str, noise: bool, yaw_deg: float | None) -> InsertionEnv:
    task = get_task(name)
    if yaw_deg is not None and name.startswith("nist-"):
        task = task.replace(epsilon=(*task.epsilon[:3], math.radians(yaw_deg)))
    kw = {} if robot == "floating" else {"robot": robot}  # an env without the option has the floating plug only
    return InsertionEnv(task, condition=cond, sensor_noise=noise, **kw)


def run_one(args: tuple) -> tuple[str, str, str, dict, float]:
    policy, name, cond, episodes, seed, robot, noise, yaw_deg = args
    env = make_env(name, cond, robot, noise, yaw_deg)
    t0 = time.perf_counter()
    r = evaluate_policy(env, make_scripted_policy(policy, env.spec_task), episodes=episodes, seed=seed,
                        policy_id=policy)
    env.close()
    return policy, name, cond, r, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--policies", default="scripted", help="comma-separated: scripted,spiral")
    ap.add_argument("--tasks", default=None, help="comma-separated task names (default: all)")
    ap.add_argument("--conditions", default=None, help="comma-separated conditions (default: all)")
    ap.add_argument("--robot", default="floating", help="floating | iiwa")
    ap.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True,
                    help="sensor noise (sim_collect.noise.SensorNoise defaults)")
    ap.add_argument("--yaw-deg", type=float, default=None,
                    help="rz bound of the NIST tasks' reset perturbation in degrees (default: the task's)")
    a = ap.parse_args()
    tasks = None if a.tasks is None else set(a.tasks.split(","))
    conds = None if a.conditions is None else set(a.conditions.split(","))
    jobs = [(p, n, c, a.episodes, a.seed, a.robot, a.noise, a.yaw_deg) for p in a.policies.split(",")
            for n, c in supported_pairs() if (tasks is None or n in tasks) and (conds is None or c in conds)]
    print(f"robot {a.robot}, sensor noise {'on' if a.noise else 'off'}, NIST yaw bound "
          f"{'the task default' if a.yaw_deg is None else f'+-{a.yaw_deg:g} deg'}", flush=True)
    worst = 1.0
    with cf.ProcessPoolExecutor(a.jobs) as pool:
        for policy, name, cond, r, wall in pool.map(run_one, jobs):
            lo, hi = r["wilson95"]
            t = r["insertion_time_s"]["mean"]
            print(f"{policy}.{name}.{cond}.success: {r['successes']}/{r['episodes']} "
                  f"({100 * r['success_rate']:.1f}%, wilson95 [{100 * lo:.1f}, {100 * hi:.1f}]%, "
                  f"mean time {t if t is None else round(t, 2)} s, faults {r['sim_faults']}, wall {wall:.0f} s)",
                  flush=True)
            if policy == "scripted":
                worst = min(worst, r["success_rate"])
    print(f"ratio: {worst:.4f}")


if __name__ == "__main__":
    main()
