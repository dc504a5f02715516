"""Sim speed per task: the env's overhead over bare MuJoCo, with and without the wrist camera, and its
scaling to two processes, for each robot (``--robots floating iiwa``).

For every task (scripted-demonstrator actions recorded first, so policy time is not counted):

* ``<task>.physics_ratio``: env steps/s of the full InsertionEnv ÷ a bare ``mj_step(m, d, nstep)`` loop on
  the same model replaying the exact controls the env applied, with the same resets (target >= 0.9);
* ``<task>.camera_ratio``: env steps/s with the 64x64 wrist camera on ÷ 1 / (bare physics + bare rendering)
  time per step, the bare rendering being ``mj_kinematics + mj_camlight + update_scene + render`` of the
  same states on a bare ``mujoco.Renderer`` (target >= 0.8);
* ``<task>.iiwa.*``: the same for the plug on the iiwa arm (``arm.ArmPhysics``). Its bare loop replays
  everything the controller hands MuJoCo at each ``mj_step`` call: ``ctrl``, the Cartesian set points
  (``act``), the Jacobian tendon coefficients (``wrap_prm``) and the Coriolis feed-forward
  (``qfrc_applied``) (target >= 0.8), and ``<task>.iiwa_over_floating`` divides its env steps/s by the
  floating plug's (target >= 0.5);
* ``<task>.two_process_ratio``: env steps/s of two processes run at once ÷ one process alone, the median
  of three back-to-back trials (target >= 1.8; needs two idle cores).

Timings go episode by episode (env, bare physics, camera env, bare rendering in turn) and keep each
episode's best of ``--repeats``, so that a busy neighbour process slows all four alike. Prints ``name: value`` lines and
ends with ``ratio: R``, the smallest physics ratio over the tasks.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from shield_data.sim_collect.collector import episode_seed
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.sim_collect.tasks import TASKS

Plan = list[tuple[int, np.ndarray]]


def record_actions(env: InsertionEnv, episodes: int) -> Plan:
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
            obs, _, te, tr, info = env.step(a)
            if te or tr:
                break
        out.append((seed, np.array(acts)))
    return out


def time_env(env: InsertionEnv, plan: Plan, record: bool = False):
    """Steps the env through the plan; returns (steps, seconds, per-episode (initial state, inputs, states)).

    ``inputs``: per ``mj_step`` call, what the env set on MuJoCo before it (``ctrl``; for the arm also
    ``act[:6]``, ``wrap_prm`` and ``qfrc_applied``) and the call's ``nstep``, recorded by wrapping
    ``mujoco.mj_step`` while recording (never while timing)."""
    steps, total, trace = 0, 0.0, []
    m, d = env.physics.model, env.physics.data
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    arm = env.robot != "floating"
    calls: list = []
    real_step = mujoco.mj_step

    def recording_step(model, data, nstep=1):
        calls.append((data.ctrl.copy(), data.act[:6].copy() if arm else None,
                      model.wrap_prm.copy() if arm else None, data.qfrc_applied.copy() if arm else None, nstep))
        real_step(model, data, nstep)

    for seed, acts in plan:
        env.reset(seed=seed)
        s0 = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, s0, spec)
        ep_ctrl, ep_state = [], []
        if record:
            mujoco.mj_step = recording_step
        t0 = time.perf_counter()
        for a in acts:
            env.step(a)
            if record:
                ep_ctrl.extend(calls)
                calls.clear()
                st = np.empty_like(s0)
                mujoco.mj_getState(m, d, st, spec)
                ep_state.append(st)
        total += time.perf_counter() - t0
        mujoco.mj_step = real_step
        steps += len(acts)
        if record:
            trace.append((s0, ep_ctrl, np.array(ep_state)))
    return steps, total, trace


def time_bare(model: mujoco.MjModel, nstep: int, trace) -> tuple[int, float]:
    """A bare loop replaying the recorded inputs of every ``mj_step`` call; returns (control steps, seconds)."""
    d = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    steps, total = 0, 0.0
    for s0, ep_calls, states in trace:
        mujoco.mj_resetData(model, d)
        mujoco.mj_setState(model, d, s0, spec)
        mujoco.mj_forward(model, d)
        t0 = time.perf_counter()
        if ep_calls and ep_calls[0][1] is None:  # the floating plug: controls only
            for c, _, _, _, n in ep_calls:
                d.ctrl[:] = c
                mujoco.mj_step(model, d, n)
        else:
            for c, act, wrap, frc, n in ep_calls:
                d.ctrl[:] = c
                d.act[:6] = act
                model.wrap_prm[:] = wrap
                d.qfrc_applied[:] = frc
                mujoco.mj_step(model, d, n)
        total += time.perf_counter() - t0
        steps += len(states)
    return steps, total


def time_bare_render(model: mujoco.MjModel, trace, size: tuple[int, int]) -> tuple[int, float]:
    d = mujoco.MjData(model)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    renderer = mujoco.Renderer(model, *size)
    cam = model.camera("wrist_cam").id
    frames, total = 0, 0.0
    for _, _, states in trace:
        for st in states:
            mujoco.mj_setState(model, d, st, spec)
            t0 = time.perf_counter()
            mujoco.mj_kinematics(model, d)
            mujoco.mj_camlight(model, d)
            renderer.update_scene(d, camera=cam)
            renderer.render()
            total += time.perf_counter() - t0
            frames += 1
    renderer.close()
    return frames, total


def _worker(task: str, episodes: int, repeats: int, barrier, queue) -> None:
    env = InsertionEnv(task, "pose-ft", sensor_noise=False)
    plan = record_actions(env, episodes)
    time_env(env, plan[:2])  # warm up
    barrier.wait()
    t0 = time.perf_counter()
    steps = 0
    for _ in range(repeats):
        n, _, _ = time_env(env, plan)
        steps += n
    queue.put((steps, time.perf_counter() - t0))


def _rate(ctx, task: str, episodes: int, repeats: int, nproc: int) -> float:
    barrier, queue = ctx.Barrier(nproc), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(task, episodes, repeats, barrier, queue)) for _ in range(nproc)]
    for p in procs:
        p.start()
    res = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    return sum(n for n, _ in res) / max(t for _, t in res)


def two_process_ratio(task: str, episodes: int, repeats: int, trials: int = 3) -> float:
    """Median over ``trials`` of (2 processes ÷ 1 process), the two measured back to back each trial."""
    ctx = mp.get_context("spawn")
    ratios = []
    for _ in range(trials):
        one = _rate(ctx, task, episodes, repeats, 1)
        ratios.append(_rate(ctx, task, episodes, repeats, 2) / one)
    return float(np.median(ratios))


def _episode_times(env: InsertionEnv, cam_env: InsertionEnv, plan: Plan, trace, size, repeats: int):
    """Best-of-``repeats`` seconds per episode for env, bare physics, camera env and bare rendering, timed
    episode by episode in turn so that a busy neighbour process slows all four alike."""
    best = np.full((4, len(plan)), np.inf)
    for _ in range(repeats):
        for k, item in enumerate(plan):
            best[0, k] = min(best[0, k], time_env(env, [item])[1])
            best[1, k] = min(best[1, k], time_bare(env.physics.model, env.nstep, [trace[k]])[1])
            best[2, k] = min(best[2, k], time_env(cam_env, [item])[1])
            best[3, k] = min(best[3, k], time_bare_render(cam_env.physics.model, [trace[k]], size)[1])
    return best.sum(axis=1)


def bench_task(task: str, episodes: int, repeats: int, size: tuple[int, int],
               robot: str = "floating") -> dict[str, float]:
    env = InsertionEnv(task, "pose-ft", sensor_noise=False, robot=robot)
    plan = record_actions(env, episodes)
    cam_env = InsertionEnv(task, "pose-ft", camera=True, image_size=size, sensor_noise=False, robot=robot)
    _, _, trace = time_env(env, plan, record=True)
    n = sum(len(a) for _, a in plan)
    t_env, t_bare, t_cam, t_render = _episode_times(env, cam_env, plan, trace, size, repeats)
    cam_env.close()
    bare_cam = n / (t_bare + t_render)
    return {"control_steps": n, "physics_steps_per_control_step": env.nstep,
            "env_steps_per_s": n / t_env, "bare_mj_step_nstep_per_s": n / t_bare,
            "physics_ratio": t_bare / t_env, "env_camera_steps_per_s": n / t_cam,
            "bare_render_per_s": n / t_render, "bare_physics_plus_render_per_s": bare_cam,
            "camera_ratio": (n / t_cam) / bare_cam}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="*", default=list(TASKS))
    ap.add_argument("--episodes", type=int, default=12, help="recorded demonstrator episodes per task")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--robots", nargs="*", default=["floating", "iiwa"], help="floating and/or iiwa")
    ap.add_argument("--no-two-process", action="store_true", help="skip the two-process measurement")
    args = ap.parse_args()
    size = (64, 64)
    physics, camera, scaling = [], [], []
    arm_ratio, arm_over = [], []
    for task in args.tasks:
        rates = {}
        for robot in args.robots:
            r = bench_task(task, args.episodes, args.repeats, size, robot)
            pre = task if robot == "floating" else f"{task}.{robot}"
            for k, v in r.items():
                print(f"{pre}.{k}: {v:.3f}" if isinstance(v, float) else f"{pre}.{k}: {v}", flush=True)
            rates[robot] = r["env_steps_per_s"]
            (physics if robot == "floating" else arm_ratio).append(r["physics_ratio"])
            camera.append(r["camera_ratio"])
        if len(rates) == 2:
            arm_over.append(rates["iiwa"] / rates["floating"])
            print(f"{task}.iiwa_over_floating: {arm_over[-1]:.3f}", flush=True)
        if not args.no_two_process:
            s = two_process_ratio(task, max(4, args.episodes // 2), args.repeats)
            print(f"{task}.two_process_ratio: {s:.3f}", flush=True)
            scaling.append(s)
    print(f"cpu_count: {os.cpu_count()}")
    print(f"camera_ratio_min: {min(camera):.3f}")
    if scaling:
        print(f"two_process_ratio_min: {min(scaling):.3f}")
    if arm_ratio:
        print(f"iiwa_ratio_min: {min(arm_ratio):.3f}")
    if arm_over:
        print(f"iiwa_over_floating_min: {min(arm_over):.3f}")
    if physics:
        print(f"ratio: {min(physics):.3f}")


if __name__ == "__main__":
    main()
