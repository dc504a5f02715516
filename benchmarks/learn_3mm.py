"""Learning where a search is needed: nist-usb pose-ft trained and evaluated at +-3 mm (issue 9's target).

Per training seed: demos -> LeRobot dataset -> ``train`` (asynchronous, a CPU-time budget) -> ``eval`` on
held-out seeds (never the training or validation streams). It prints, per seed, the held-out k/n with its
Wilson 95% interval, the CPU seconds and wall seconds the training took, and the straight-plunge success
rate on the same resets (what the geometry solves by itself). Resumable: a seed whose result file exists
is not redone. Each training run is a full run directory under ``--out``.

    .venv/bin/python benchmarks/learn_3mm.py --out ~/shield-3mm --seeds 0 1 2

Ends with ``ratio: R``, the worst seed's held-out success divided by the 0.99 target.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

EPSILON = (0.003, 0.003, 0.001, 0.0)
EVAL_SEED = 900_000


class Plunge:
    """Straight down at the reset x/y: the baseline that needs no search."""

    name = "plunge"

    def reset(self, rng, info) -> None:
        pass

    def act(self, obs, info):
        from shield_data.schema import ActionSource

        return np.array([0.0, 0.0, -1.0, 0.0], np.float32), ActionSource.AGENT


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=pathlib.Path, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--demos", type=int, default=25)
    ap.add_argument("--demo-policy", default="spiral", help="scripted | spiral (a search that needs no hole position)")
    ap.add_argument("--cpu-minutes", type=float, default=15.0)
    ap.add_argument("--eval-episodes", type=int, default=500)
    ap.add_argument("--corrector", default="none")
    ap.add_argument("--sensor-noise", action="store_true",
                    help="train and evaluate with the datasheet sensor noise on (default: off, exact signals)")
    ap.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="more `shield-data train` options")
    args = ap.parse_args()

    from shield_data.cli import main as cli
    from shield_data.sim_collect.collector import run_episode
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.evaluate import wilson_interval

    out = args.out.expanduser()
    out.mkdir(parents=True, exist_ok=True)
    eps = ",".join(str(e) for e in EPSILON)
    common = ["--task", "nist-usb", "--robot", "floating", "--sensor-noise" if args.sensor_noise else "--no-sensor-noise",
              "--epsilon", eps]
    modality = ["--modality", "pose-ft"]  # collect and train (eval takes the run's own)
    worst = 1.0
    for seed in args.seeds:
        res_path = out / f"seed_{seed}.json"
        if not res_path.exists():
            logs, ds, run, ev = (out / f"{n}_{seed}" for n in ("demo_logs", "dataset", "run", "eval"))
            if not ds.exists():
                assert cli(["collect", "--policy", args.demo_policy, "--episodes", str(args.demos), "--seed",
                            str(10_000 + seed), "--out", str(logs), *common, *modality]) == 0
                assert cli(["convert", str(logs), "--repo-id", f"local/usb3-{seed}", "--root", str(ds)]) == 0
            if not (run / "config.json").exists() or "summary" not in json.loads((run / "config.json").read_text()):
                argv = ["train", "--dataset", str(ds), "--repo-id", f"local/usb3-{seed}", "--seed", str(seed),
                        "--cpu-minutes", str(args.cpu_minutes), "--online-minutes", "600", "--online-episodes",
                        "1000000", "--corrector", args.corrector, *common, *modality, *args.extra]
                if run.exists() and (run / "checkpoint" / "state.json").exists():
                    argv = ["train", "--resume", str(run)]
                else:
                    argv += ["--out", str(run)]
                assert cli(argv) == 0
            summary = json.loads((run / "config.json").read_text())["summary"]
            assert cli(["eval", "--policy", str(run), "--episodes", str(args.eval_episodes), "--seed",
                        str(EVAL_SEED + seed), "--out", str(ev.with_suffix(".json")), *common]) == 0
            r = json.loads(ev.with_suffix(".json").read_text())
            res_path.write_text(json.dumps({"seed": seed, "k": r["successes"], "n": r["episodes"],
                                            "cpu_s": summary["cpu_s"], "wall_s": summary["wall_s"],
                                            "online_episodes": summary["online_episodes"],
                                            "env_steps": summary["env_steps"], "stop": summary["stop_reason"],
                                            "selected": summary["selected_actor"],
                                            "corrections": summary["corrections"]}, indent=1))
        r = json.loads(res_path.read_text())
        lo, hi = wilson_interval(r["k"], r["n"])
        print(f"seed_{seed}_success: {r['k']}/{r['n']} = {r['k'] / r['n']:.4f} [{lo:.4f}, {hi:.4f}]")
        print(f"seed_{seed}_cpu_s: {r['cpu_s']:.0f}")
        print(f"seed_{seed}_wall_s: {r['wall_s']:.0f}")
        print(f"seed_{seed}_online_episodes: {r['online_episodes']}")
        print(f"seed_{seed}_corrections: {r['corrections']}")
        worst = min(worst, r["k"] / r["n"])
    task = get_task("nist-usb").replace(epsilon=EPSILON)
    env = InsertionEnv(task, "pose-ft", robot="floating", sensor_noise=args.sensor_noise)
    n = min(200, args.eval_episodes)
    from shield_data.sim_collect.collector import episode_seed

    k = sum(run_episode(env, Plunge(), seed=episode_seed(EVAL_SEED + args.seeds[0], i)).success for i in range(n))
    print(f"plunge_success: {k}/{n} = {k / n:.3f}")
    print(f"worst_seed_success: {worst:.4f}")
    print(f"ratio: {worst / 0.99:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
