"""Evaluation throughput by executor: one process, local worker processes, Ray tasks (issue 12).

Runs the same ``--episodes`` seeded evaluation episodes (scripted policy, ``--task`` on ``--robot``) three
ways: in this process (today's single-process ``eval``, 1 CPU), with the local executor on ``--cpus`` worker
processes, and as Ray tasks on a local Ray started with ``--cpus`` CPUs. The worker runs include their
start-up (spawning and building the env); the Ray cluster's own start is excluded (on a cluster it is already
running). Every run must give the same RESULTS, which is checked.

Prints ``name: value`` lines and ends with the headline ``ratio: R``: episodes/s on Ray with ``--cpus`` CPUs
over the local executor with as many (target >= 0.9). ``ray_over_one_cpu`` is the speed-up over one process
(target >= 1.7 on 2 CPUs).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

from shield_data.executors import InProcess, LocalPool, RayPool, local_ray_options
from shield_data.sim_collect.collector import EpisodeSetup
from shield_data.training.evaluate import evaluate_policy


def timed(setup: EpisodeSetup, executor, episodes: int, seed: int) -> tuple[dict, float]:
    env, policy = setup.build()
    t0 = time.perf_counter()
    res = evaluate_policy(env, policy, episodes=episodes, seed=seed, policy_id=setup.policy, executor=executor,
                          setup=setup)
    return res, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--cpus", type=int, default=2)
    ap.add_argument("--task", default="nist-usb")
    ap.add_argument("--robot", default="iiwa", help="iiwa | floating")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    import ray

    setup = EpisodeSetup(task=a.task, policy="scripted", robot=a.robot)
    print(f"episodes: {a.episodes}")
    print(f"cpus: {a.cpus}")
    print(f"load_average_before: {os.getloadavg()[0]:.2f}  # other work on the machine skews the ratios")
    one, t_one = timed(setup, InProcess(), a.episodes, a.seed)
    print(f"one_process_episodes_per_s: {a.episodes / t_one:.2f}")
    local, t_local = timed(setup, LocalPool(workers=a.cpus), a.episodes, a.seed)
    print(f"local_{a.cpus}_workers_episodes_per_s: {a.episodes / t_local:.2f}")
    t0 = time.perf_counter()
    ray.init(**local_ray_options(a.cpus), include_dashboard=False, log_to_driver=False, configure_logging=False)
    print(f"ray_start_s: {time.perf_counter() - t0:.2f}")
    try:
        on_ray, t_ray = timed(setup, RayPool(workers=a.cpus), a.episodes, a.seed)
    finally:
        ray.shutdown()
    print(f"ray_{a.cpus}_cpus_episodes_per_s: {a.episodes / t_ray:.2f}")
    if not (one == local == on_ray):
        raise SystemExit("the executors' results differ")
    print("results_equal: 1")
    print(f"load_average_after: {os.getloadavg()[0]:.2f}")
    print(f"local_over_one_cpu: {t_one / t_local:.2f}")
    print(f"ray_over_one_cpu: {t_one / t_ray:.2f}")
    print(f"ratio: {t_local / t_ray:.2f}")


if __name__ == "__main__":
    main()
