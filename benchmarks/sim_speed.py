"""Env steps/s of the full InsertionEnv against a bare ``mj_step(m, d, nstep)`` loop on the same model.

Both run in this process on the same physics: the env is driven by the scripted demonstrator's recorded
actions (recorded first, so policy time is not counted), and the bare loop replays the exact controls the
env applied, with the same resets. Prints ``name: value`` lines and ends with ``ratio: R``
(target >= 0.9).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from shield_data.sim_collect.collector import episode_seed
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy


def record_actions(env: InsertionEnv, episodes: int) -> list[tuple[int, np.ndarray]]:
    pol = make_scripted_policy("scripted", env.spec_task)
    out = []
    for i in range(episodes):
        seed = episode_seed(0, i)
        obs, info = env.reset(seed=seed)
        pol.reset(np.random.default_rng(seed), info)
        acts = []
        while True:
            a, _ = pol.act(obs, info)
            acts.append(a)
            obs, r, te, tr, info = env.step(a)
            if te or tr:
                break
        out.append((seed, np.array(acts)))
    return out


def time_env(env: InsertionEnv, plan: list[tuple[int, np.ndarray]]):
    steps, total, ctrls = 0, 0.0, []
    for seed, acts in plan:
        env.reset(seed=seed)
        qpos0 = env.physics.data.qpos.copy()
        ep_ctrl = []
        t0 = time.perf_counter()
        for a in acts:
            env.step(a)
            ep_ctrl.append(env.physics.data.ctrl.copy())
        total += time.perf_counter() - t0
        steps += len(acts)
        ctrls.append((qpos0, np.array(ep_ctrl)))
    return steps, total, ctrls


def time_bare(model: mujoco.MjModel, nstep: int, ctrls) -> tuple[int, float]:
    d = mujoco.MjData(model)
    steps, total = 0, 0.0
    for qpos0, ep_ctrl in ctrls:
        mujoco.mj_resetData(model, d)
        d.qpos[:] = qpos0
        d.act[:] = qpos0
        mujoco.mj_forward(model, d)
        t0 = time.perf_counter()
        for c in ep_ctrl:
            d.ctrl[:] = c
            mujoco.mj_step(model, d, nstep)
        total += time.perf_counter() - t0
        steps += len(ep_ctrl)
    return steps, total


def main() -> None:
    env = InsertionEnv("nist-usb", "pose-ft")
    plan = record_actions(env, 40)
    best_env, best_bare = 0.0, 0.0
    for _ in range(3):  # interleave and keep the best of each, against machine noise
        n, t, ctrls = time_env(env, plan)
        best_env = max(best_env, n / t)
        nb, tb = time_bare(env.physics.model, env.nstep, ctrls)
        best_bare = max(best_bare, nb / tb)
    print("task: nist-usb")
    print(f"control_steps: {n}")
    print(f"physics_steps_per_control_step: {env.nstep}")
    print(f"env_steps_per_s: {best_env:.1f}")
    print(f"bare_mj_step_nstep_per_s: {best_bare:.1f}")
    print(f"ratio: {best_env / best_bare:.3f}")


if __name__ == "__main__":
    main()
