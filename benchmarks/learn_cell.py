"""Learning on any cell: robot x sensor noise x yaw error x epsilon x task, held out, with diagnoses.

Generalises ``learn_3mm.py`` (issue 20's factorial). Per (cell, training seed), one resumable unit:
demos (the spiral, which needs no hole position) -> LeRobot dataset -> ``train`` (asynchronous, a CPU
budget, the protocol's options) -> ``eval`` on held-out seeds (never the training or validation streams),
the spiral and a straight plunge on the same episodes, and a diagnosis of the run:

- ``levels``: online episodes and successes per curriculum level, with the critic loss and Q there;
- ``blocks``: the final level's online successes by blocks of 200 online episodes, with the BC term's weight
  at each block's end and its mean loss (how far the actor has moved from the demonstrations' actions);
- ``q_vs_return``: the run's final critic on the first ``--diagnose-episodes`` held-out episodes,
  Q(s_t, a_t) against the discounted return the episode actually got (sparse reward: gamma^(T-1-t) on a
  success, 0 otherwise), and Q at the first state of successes against failures;
- ``failures``: how each diagnosed failure ended: ``force_limit``, ``workspace_exit``, ``sim_fault``, or a
  timeout split by where the plug was: ``yaw`` (over the hole within 1 mm but more than 1 deg off the
  socket's yaw), ``jam`` (over the hole within 1 mm, aligned, not at depth) or ``lost`` (more than 1 mm
  from the hole).

A unit's result is one JSON file under ``--results`` (committed: small) beside its shipped actor and
critic (safetensors + config.json: an ``eval --policy`` run directory); its working files (logs,
dataset, run directory) stay under ``--out``. A unit whose result exists is not redone; a killed
training resumes from its checkpoint.

    .venv/bin/python benchmarks/learn_cell.py --out ~/cells --robot iiwa --noise --yaw-deg 2 --seeds 0 1 2
    .venv/bin/python benchmarks/learn_cell.py --out ~/cells --factorial --seeds 0 1 2   # the 2x2x2 at +-3 mm
    .venv/bin/python benchmarks/learn_cell.py --out ~/cells --factorial --seeds 0 1 2 --summary-only

Ends with ``ratio: R``, the worst unit's held-out success divided by ``--target``.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import pathlib
import shlex
import shutil
import sys
from typing import Any

import numpy as np
from learn_3mm import EVAL_SEED, Plunge  # held-out seeds (EVAL_SEED + training seed) and the plunge, as there

_PLAIN = "--ddpg.bc-weight 0 --ddpg.bc-filter --ddpg.bc-half-life None --wrench.no-tare --wrench.ema 0"
PROTOCOLS = {
    "H": "--corrector scripted --validation-episodes 400 --target-success 0.995 --validation-rounds 2 "
         "--ddpg.hidden 128 128 " + _PLAIN,
}
PROTOCOLS["HBC"] = PROTOCOLS["H"] + " --ddpg.bc-weight 10 --ddpg.no-bc-filter"
PROTOCOLS["HBCT"] = PROTOCOLS["HBC"] + " --wrench.tare --wrench.ema 0.5"
PROTOCOLS["default"] = ""
"""Named ``train`` option sets, each whole (``train``'s own defaults changed under them); H is issue 9's best
protocol (``learn_3mm.py``); HBC adds issue 20's first remedy, unfiltered behaviour cloning of the
demonstrations at weight 10; HBCT its second, the wrench tared at reset and low-passed; ``default`` is
``train``'s defaults since issue 20: HBCT with the BC weight halving every 20,000 updates (the units tagged
``HBCT-hl20k`` ran it as HBCT + ``--ddpg.bc-half-life 20000``). From fa378e6 until 07e1f46 the
defaults decayed toward a floor of 1 (the unit tagged ``floor1-df25`` ran them); before and since, to 0."""
LATERAL_TOL = 0.001
"""m: a timed-out plug this close to the hole (x/y) was over it (a jam or a yaw misalignment), else lost."""
YAW_TOL = math.radians(1.0)
"""rad: a timed-out plug over the hole and further than this from the socket's yaw was misaligned."""
FACTORIAL = [(robot, noise, yaw) for noise, yaw, robot in itertools.product((True, False), (2.0, 0.0),
                                                                            ("iiwa", "floating"))]
"""The 2 x 2 x 2 cells, the CLI's default cell (iiwa, noise, yaw 2 deg) first."""


def cell_name(robot: str, noise: bool, yaw_deg: float) -> str:
    return f"{robot}-{'noise' if noise else 'exact'}-yaw{yaw_deg:g}"


def unit_name(task: str, cell: str, eps_mm: float, tag: str, seed: int) -> str:
    return f"{task}_{cell}_eps{eps_mm:g}mm_{tag}_seed{seed}"


def sim_tree() -> str | None:
    """The git tree id of this checkout's ``shield_data/sim_collect`` (None outside git, or where the sim's
    code has uncommitted changes: nothing cached is then shared)."""
    import subprocess

    here = pathlib.Path(__file__).resolve().parent
    try:
        tree = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD:shield_data/sim_collect"],
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--", "../shield_data/sim_collect"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return None if dirty else tree[:12]


def code_version() -> dict[str, Any]:
    """The commit this script's checkout is at, and the tracked files it changes (a unit's provenance)."""
    import subprocess

    here = pathlib.Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        diff = subprocess.run(["git", "-C", str(here), "diff", "HEAD", "--stat"], capture_output=True, text=True,
                              check=True).stdout.strip().splitlines()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "changed": None}
    return {"commit": head, "changed": diff[:-1]}


# --------------------------------------------------------------------------------------------- diagnosis
def level_books(run: pathlib.Path) -> dict[str, Any]:
    """Per curriculum level, from the run's ``train_log.jsonl``: episodes, successes, critic loss, Q."""
    from shield_data.training.report import read_train_log

    rows, _ = read_train_log(run / "train_log.jsonl")
    online = [r for r in rows if r.get("phase") == "online"]
    levels: dict[str, dict[str, Any]] = {}
    for r in online:
        b = levels.setdefault(str(r.get("curriculum_level", 0)), {"episodes": 0, "successes": 0, "q": [], "loss": [],
                                                                  "epsilon": r.get("epsilon")})
        b["episodes"] += 1
        b["successes"] += int(bool(r["success"]))
        for k, key in (("q", "q_mean"), ("loss", "critic_loss")):
            if r.get(key) is not None:
                b[k].append(float(r[key]))
    for b in levels.values():
        for k in ("q", "loss"):
            v = b.pop(k)
            b[f"{'q_mean' if k == 'q' else 'critic_loss'}"] = float(np.mean(v)) if v else None
    offline = [r for r in rows if r.get("phase") == "offline" and r.get("critic_loss") is not None]
    first60 = online[:60]
    blocks = []  # the final level's online success by blocks of 200 episodes, beside the BC term's weight and loss
    final = max((int(k) for k in levels), default=0)
    for i in range(0, len(online), 200):
        chunk = online[i:i + 200]
        fin = [r for r in chunk if r.get("curriculum_level", 0) == final]
        bc = [float(r["bc_loss"]) for r in chunk if r.get("bc_loss") is not None]
        blocks.append({"from_episode": i, "final_level_episodes": len(fin),
                       "final_level_successes": sum(bool(r["success"]) for r in fin),
                       "learner_steps": chunk[-1].get("learner_steps"), "bc_weight": chunk[-1].get("bc_weight"),
                       "bc_loss": float(np.mean(bc)) if bc else None})
    return {"levels": levels, "first_60_online_successes": sum(bool(r["success"]) for r in first60), "blocks": blocks,
            "offline_last": ({k: offline[-1].get(k) for k in ("critic_loss", "q_mean", "learner_steps")}
                             if offline else None),
            "trace": [{k: r.get(k) for k in ("episode", "cpu_s", "curriculum_level", "recent_success", "q_mean",
                                              "critic_loss", "learner_steps")}
                      for r in online[:: max(1, len(online) // 20)]]}


def load_critic(run: pathlib.Path):
    """The run's saved critic (``critic.safetensors``), its encoder's columns and scale read from the saved
    buffers (an asymmetric critic's add the privileged goal to the actor's), and whether it is privileged."""
    from safetensors.torch import load_file

    from shield_data.training.agents.ddpg import DDPGConfig
    from shield_data.training.agents.networks import Critic, ObsEncoder

    cfg = json.loads((run / "config.json").read_text())
    d = DDPGConfig(**cfg["ddpg"])
    state = load_file(str(run / "critic.safetensors"))
    enc = ObsEncoder(state["encoder.indices"].tolist(), (1.0 / state["encoder.inv_scale"]).tolist())
    critic = Critic(enc, len(cfg["action_names"]), d.hidden, layer_norm=d.critic_layer_norm, ensemble=d.critics)
    critic.load_state_dict(state)
    return critic.eval(), d.gamma, bool(cfg.get("critic_privileged"))


def diagnose(env, policy, critic, gamma: float, seeds: list[tuple[int, int]],
             privileged: bool = False) -> list[dict[str, Any]]:
    """Re-run held-out episodes (index, seed) as ``run_episode`` does, recording what the summary needs;
    ``privileged``: the critic also sees the episode's goal (an asymmetric critic), appended to each row."""
    import torch

    from shield_data.training.data.features import goal_in_reset_frame

    out = []
    for index, seed in seeds:
        obs, info = env.reset(seed=seed)
        meta = env.episode_meta()
        policy.reset(np.random.default_rng([seed, 1]), {**info, "reset_pose": meta["reset_pose"]})
        goal = goal_in_reset_frame(meta).astype(np.float32) if privileged else None
        rows, acts, fmax = [], [], 0.0
        stream = None if policy.featurizer is None else policy.featurizer.stream()  # the critic's rows
        while True:
            a, _ = policy.act(obs, info)
            row = np.asarray(info["state"], np.float32)
            if stream is not None:
                row = stream.row(row, info.get("image"), reset_pose=meta["reset_pose"])
            rows.append(row if goal is None else np.concatenate([row, goal]))
            acts.append(np.asarray(a, np.float32))
            obs, r, term, trunc, info = env.step(a)
            ts = info["true_state"]
            fmax = max(fmax, float(np.linalg.norm(ts[12:15])))
            if term or trunc:
                break
        with torch.no_grad():
            q = critic(torch.from_numpy(np.stack(rows)), torch.from_numpy(np.stack(acts))).numpy()
        T = len(rows)
        ret = (gamma ** np.arange(T - 1, -1, -1)) * float(info["success"])
        ts, hole = info["true_state"], info["hole_rel"]
        lateral = float(np.hypot(ts[0] - hole[0], ts[1] - hole[1]))
        yaw_err = float(ts[5] - info["hole_yaw_rel"])
        end = "success"
        if not info["success"]:
            if info.get("sim_fault"):
                end = "sim_fault"
            elif info.get("force_limit"):
                end = "force_limit"
            elif info.get("workspace_exit"):
                end = "workspace_exit"
            elif lateral > LATERAL_TOL:
                end = "lost"
            elif abs(yaw_err) > YAW_TOL:
                end = "yaw"
            else:
                end = "jam"
        out.append({"index": index, "success": bool(info["success"]), "end": end, "steps": T,
                    "lateral_mm": 1e3 * lateral, "yaw_err_deg": math.degrees(yaw_err),
                    "depth_mm": 1e3 * float(hole[2] - ts[2]), "max_force_n": fmax,
                    "q0": float(q[0]), "q_mean": float(q.mean()), "return_mean": float(ret.mean()),
                    "q_sq_err": float(((q - ret) ** 2).mean())})
    return out


def summarise_diagnosis(eps: list[dict[str, Any]]) -> dict[str, Any]:
    succ = [e for e in eps if e["success"]]
    fail = [e for e in eps if not e["success"]]
    ends: dict[str, int] = {}
    for e in fail:
        ends[e["end"]] = ends.get(e["end"], 0) + 1
    mean = lambda xs: float(np.mean(xs)) if xs else None  # noqa: E731
    return {"episodes": len(eps), "failures": len(fail), "ends": ends,
            "q_vs_return": {"q_mean": mean([e["q_mean"] for e in eps]),
                            "return_mean": mean([e["return_mean"] for e in eps]),
                            "rmse": math.sqrt(np.mean([e["q_sq_err"] for e in eps])) if eps else None,
                            "q0_success": mean([e["q0"] for e in succ]), "q0_failure": mean([e["q0"] for e in fail])},
            "failure_lateral_mm": mean([e["lateral_mm"] for e in fail]),
            "failure_yaw_err_deg": mean([abs(e["yaw_err_deg"]) for e in fail]),
            "failure_max_force_n": mean([e["max_force_n"] for e in fail])}


def spiral_file(spec: str) -> str:
    """The baseline file of a spiral spec: ``eval_spiral.json`` for the task's tuning, else keyed by the spec."""
    if spec == "spiral":
        return "eval_spiral.json"
    import hashlib

    return f"eval_spiral_{hashlib.sha1(spec.encode()).hexdigest()[:10]}.json"


# ----------------------------------------------------------------------------------------------- one unit
def run_unit(args: argparse.Namespace, robot: str, noise: bool, yaw_deg: float, seed: int) -> dict[str, Any]:
    from shield_data.cli import main as cli
    from shield_data.files import write_atomic
    from shield_data.sim_collect.collector import episode_seed, run_episode
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy

    cell = cell_name(robot, noise, yaw_deg)
    name = unit_name(args.task, cell, args.epsilon_mm, args.tag, seed)
    res_path = args.results / f"{name}.json"
    if res_path.exists():
        return json.loads(res_path.read_text())
    work = args.out / name
    work.mkdir(parents=True, exist_ok=True)
    e = args.epsilon_mm / 1e3
    eps = (e, e, args.z_mm / 1e3, math.radians(yaw_deg))
    common = ["--task", args.task, "--robot", robot, "--sensor-noise" if noise else "--no-sensor-noise",
              "--epsilon", ",".join(repr(float(x)) for x in eps)]
    modality = ["--modality", args.modality]
    logs, ds, run = work / "demo_logs", work / "dataset", work / "run"
    if not (ds / "meta" / "info.json").exists():
        shutil.rmtree(logs, ignore_errors=True)
        shutil.rmtree(ds, ignore_errors=True)
        assert cli(["collect", "--policy", args.demo_policy, "--episodes", str(args.demos), "--seed",
                    str(10_000 + seed), "--out", str(logs), *common, *modality]) == 0
        assert cli(["convert", str(logs), "--repo-id", f"local/{name}", "--root", str(ds)]) == 0
    train_opts = shlex.split(PROTOCOLS.get(args.protocol, args.protocol)) + list(args.extra)
    cfg_path = run / "config.json"
    if not cfg_path.exists() or "summary" not in json.loads(cfg_path.read_text()):
        if (run / "checkpoint" / "state.json").exists():
            argv = ["train", "--resume", str(run)]
        else:
            shutil.rmtree(run, ignore_errors=True)
            argv = ["train", "--dataset", str(ds), "--repo-id", f"local/{name}", "--seed", str(seed),
                    "--cpu-minutes", str(args.cpu_minutes), "--online-minutes", "600", "--online-episodes",
                    "1000000", *common, *modality, *train_opts, "--out", str(run)]
        assert cli(argv) == 0
    summary = json.loads(cfg_path.read_text())["summary"]
    # the spiral's and the plunge's results depend on the cell, the episodes and the sim alone: every protocol
    # tried on a cell shares them (kept under --out, keyed by the git tree of the sim's code)
    tree = sim_tree()
    base = work if tree is None else (
        args.out / "baselines" / f"{args.task}_{cell}_eps{args.epsilon_mm:g}mm_seed{seed}_n{args.eval_episodes}_{tree}")
    base.mkdir(parents=True, exist_ok=True)
    evals = {}
    for pol in (str(run), "spiral", *args.spirals):
        key = "policy" if pol == str(run) else pol
        ev = work / "eval_policy.json" if key == "policy" else base / spiral_file(pol)
        if not ev.exists():
            assert cli(["eval", "--policy", pol, "--episodes", str(args.eval_episodes), "--seed", str(EVAL_SEED + seed),
                        "--out", str(ev), *common]) == 0
        r = json.loads(ev.read_text())
        evals[key] = r
    task = get_task(args.task).replace(epsilon=eps)
    env = InsertionEnv(task, args.modality, robot=robot, sensor_noise=noise)
    n_plunge = min(200, args.eval_episodes)
    plunge_file = base / "plunge.json"
    if not plunge_file.exists():
        write_atomic(plunge_file, json.dumps([run_episode(env, Plunge(), seed=episode_seed(EVAL_SEED + seed, i)).success
                                              for i in range(n_plunge)]))
    plunge = json.loads(plunge_file.read_text())
    policy, _ = resolve_policy(str(run), task)
    critic, gamma, privileged = load_critic(run)
    per = evals["policy"]["per_episode"]
    pick = list(range(min(args.diagnose_episodes, len(per))))
    extra_fail = [i for i in range(len(pick), len(per)) if not per[i]["success"]][: args.diagnose_episodes]
    diag = diagnose(env, policy, critic, gamma, [(i, per[i]["seed"]) for i in pick + extra_fail], privileged)
    mismatch = sum(d["success"] != per[d["index"]]["success"] for d in diag)
    first = [d for d in diag if d["index"] < len(pick)]
    from shield_data.training.evaluate import wilson_interval

    def row(r: dict[str, Any]) -> dict[str, Any]:
        return {"k": r["successes"], "n": r["episodes"], "wilson95": r["wilson95"],
                "time_mean_s": r["insertion_time_s"]["mean"]}

    def paired(spiral: str) -> dict[str, int]:  # a spiral and the policy on the same episodes: who solved which
        both = [(p["success"], s["success"]) for p, s in zip(per, evals[spiral]["per_episode"])]
        return {"policy_only": sum(p and not s for p, s in both), "spiral_only": sum(s and not p for p, s in both)}

    result = {
        "code": code_version(),
        "unit": name, "task": args.task, "robot": robot, "sensor_noise": noise, "yaw_deg": yaw_deg,
        "epsilon": list(eps), "modality": args.modality, "seed": seed, "protocol": args.protocol,
        "train_options": train_opts, "cpu_minutes": args.cpu_minutes, "demos": args.demos,
        "demo_policy": args.demo_policy, "eval_seed": EVAL_SEED + seed,
        "policy": row(evals["policy"]), "spiral": row(evals["spiral"]),
        "paired": paired("spiral"),
        "spirals": {sp: {**row(evals[sp]), "paired": paired(sp)} for sp in args.spirals},
        "plunge": {"k": int(sum(plunge)), "n": n_plunge, "wilson95": list(wilson_interval(int(sum(plunge)), n_plunge))},
        "train": {k: summary.get(k) for k in ("cpu_s", "wall_s", "online_episodes", "env_steps", "stop_reason",
                                              "selected_actor", "corrections")},
        "cpu_ratio": summary["cpu_s"] / (60 * args.cpu_minutes),
        "books": level_books(run),
        "diagnosis_first": summarise_diagnosis(first),
        "diagnosis_failures": summarise_diagnosis([d for d in diag if not d["success"]]),
        "diagnosis_replay_mismatches": mismatch,
    }
    keep = args.results / name
    keep.mkdir(parents=True, exist_ok=True)
    for f in ("actor.safetensors", "critic.safetensors", "config.json"):
        shutil.copy2(run / f, keep / f)
    write_atomic(res_path, json.dumps(result, indent=1))
    return result


def report(r: dict[str, Any]) -> None:
    p, s, pl = r["policy"], r["spiral"], r["plunge"]
    u = r["unit"]
    print(f"{u}_success: {p['k']}/{p['n']} = {p['k'] / p['n']:.4f} [{p['wilson95'][0]:.4f}, {p['wilson95'][1]:.4f}]")
    print(f"{u}_time_s: {p['time_mean_s'] if p['time_mean_s'] is None else round(p['time_mean_s'], 3)}")
    print(f"{u}_spiral: {s['k']}/{s['n']} = {s['k'] / s['n']:.4f}  time_s {s['time_mean_s']:.3f}")
    for sp, x in r.get("spirals", {}).items():
        print(f"{u}_spiral[{sp}]: {x['k']}/{x['n']} = {x['k'] / x['n']:.4f}  time_s {x['time_mean_s']:.3f}  "
              f"paired policy-only {x['paired']['policy_only']} spiral-only {x['paired']['spiral_only']}")
    print(f"{u}_plunge: {pl['k']}/{pl['n']}")
    print(f"{u}_cpu_s: {r['train']['cpu_s']:.0f} (ratio {r['cpu_ratio']:.3f})")
    d = r["diagnosis_failures"]
    print(f"{u}_failure_ends: {json.dumps(d['ends'])}")
    q = r["diagnosis_first"]["q_vs_return"]
    print(f"{u}_q_vs_return: Q {q['q_mean']:.3f} vs G {q['return_mean']:.3f} (rmse {q['rmse']:.3f}); "
          f"Q0 success {q['q0_success']} failure {q['q0_failure']}")
    lv = r["books"]["levels"]
    print(f"{u}_levels: " + ", ".join(f"L{k} {b['successes']}/{b['episodes']}" for k, b in sorted(lv.items())))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True, help="working files (logs, datasets, runs)")
    ap.add_argument("--results", type=pathlib.Path,
                    default=pathlib.Path(__file__).resolve().parent / "results" / "learn_cell",
                    help="one JSON + the shipped actor per unit (small; committed)")
    ap.add_argument("--task", default="nist-usb")
    ap.add_argument("--modality", default="pose-ft")
    ap.add_argument("--robot", default="iiwa", choices=("iiwa", "floating"))
    ap.add_argument("--noise", action=argparse.BooleanOptionalAction, default=True, help="datasheet sensor noise")
    ap.add_argument("--yaw-deg", type=float, default=2.0, help="reset yaw error bound (deg)")
    ap.add_argument("--epsilon-mm", type=float, default=3.0, help="x/y reset offset bound (mm)")
    ap.add_argument("--z-mm", type=float, default=1.0)
    ap.add_argument("--factorial", action="store_true", help="all 8 robot x noise x yaw cells, seed by seed")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--demos", type=int, default=25)
    ap.add_argument("--demo-policy", default="spiral",
                    help="the demonstrations' policy: spiral, scripted, or either with overrides (spiral:pitch=0.0007)")
    ap.add_argument("--spirals", nargs="*", default=[],
                    help="more spiral specs (spiral:key=value,...) evaluated on the same held-out episodes")
    ap.add_argument("--cpu-minutes", type=float, default=15.0)
    ap.add_argument("--eval-episodes", type=int, default=500)
    ap.add_argument("--diagnose-episodes", type=int, default=100)
    ap.add_argument("--protocol", default="H", help=f"a name ({', '.join(PROTOCOLS)}) or train options")
    ap.add_argument("--tag", default=None, help="the units' name tag (default: the protocol's name)")
    ap.add_argument("--target", type=float, default=0.99)
    ap.add_argument("--summary-only", action="store_true", help="print the finished units; run nothing")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `shield-data train` options")
    args = ap.parse_args(argv)
    args.out = args.out.expanduser()
    args.results = args.results.expanduser()
    args.tag = args.tag or (args.protocol if args.protocol in PROTOCOLS else "custom")
    args.results.mkdir(parents=True, exist_ok=True)
    cells = FACTORIAL if args.factorial else [(args.robot, args.noise, args.yaw_deg)]
    worst: float | None = None
    for seed in args.seeds:
        for robot, noise, yaw in cells:
            name = unit_name(args.task, cell_name(robot, noise, yaw), args.epsilon_mm, args.tag, seed)
            if args.summary_only:
                path = args.results / f"{name}.json"
                if not path.exists():
                    continue
                r = json.loads(path.read_text())
            else:
                r = run_unit(args, robot, noise, yaw, seed)
            report(r)
            rate = r["policy"]["k"] / r["policy"]["n"]
            worst = rate if worst is None else min(worst, rate)
            sys.stdout.flush()
    if worst is None:  # --summary-only before any unit finished: no figure to give
        print("units: 0 finished")
        return 1
    print(f"worst_unit_success: {worst:.4f}")
    print(f"ratio: {worst / args.target:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
