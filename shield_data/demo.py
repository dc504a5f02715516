"""The embedded default preset: collect demos -> MCAP -> LeRobot -> DDPGfD -> evaluate against baselines."""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib
import sys
import time
from typing import TYPE_CHECKING

from shield_data.errors import ConfigError
from shield_data.progress import StopReason
from shield_data.progress_render import ProgressRenderer

if TYPE_CHECKING:
    from shield_data.sim_collect.tasks import TaskSpec
    from shield_data.training.config import TrainConfig


@dataclasses.dataclass
class DemoConfig:
    """``shield-data demo``: the whole pipeline on the embedded default preset (these defaults are the preset)."""

    out: pathlib.Path | None = None
    """output directory (default: a new demo_out/<timestamp>); must be empty or absent."""
    demos: int = 25
    """scripted demonstrations to collect."""
    eval_episodes: int = 200
    """evaluation episodes per policy."""
    seed: int = 0
    """base seed of the whole run."""
    online_minutes: float = 11.0
    """wall-clock budget of the online training phase."""
    online_episodes: int = 3000
    """the online episode cap over a seed's actors (``train``'s default is 600, which the preset's fast learner
    reaches in 2-3 minutes: here the time budget and the validation stop a run)."""
    offline_steps: int = 2000
    """offline gradient updates on the demonstrations."""
    train_seeds: int = 1
    """training seeds run in parallel, each an asynchronous learner process and actor process; the first
    whose actor passes validation is evaluated, else the best by validation success. One seed has both
    cores (2.0-2.4 min of training in the measured runs); two hedge against a slow seed at half the speed
    each (3.4-4.1 min; ``benchmarks/results/demo_preset.json``)."""
    validation_episodes: int = 200
    """held-out validation episodes an actor must pass before it is shipped and evaluated."""
    validation_target: float = 0.995
    """the success rate it must reach on them (199/200: stricter than the 99 % it is evaluated at, since the
    weights are validated again and again while they train, and a 98 % policy passes 198/200 by chance)."""
    validation_rounds: int = 2
    """fresh blocks of validation episodes the weights must pass in a row to ship: a 98 % policy passes one
    199/200 block with p ~ 0.09, two with p ~ 0.008 (a 99.5 % one: 0.74, 0.54)."""
    hidden: tuple[int, ...] = (128, 128)
    """hidden layer sizes of the learner's actor and critic (``--ddpg.hidden`` of ``train``, whose default is
    256 256): 2.0-2.4x the updates per second of 256 256 on one core, and the learner's updates are what the
    training phase waits for (``docs/benchmarks.md``)."""
    epsilon: tuple[float, float, float, float] = (0.0015, 0.0015, 0.001, 0.0)
    """the preset's reset perturbation bound 'x,y,z,rz' (m, m, m, rad) for demos, training and evaluation."""
    robot: str = "floating"
    """the preset's robot: floating (its measured results table predates the iiwa arm) | iiwa."""
    spiral_tuned: bool = False
    """evaluate the spiral baseline with the task registry's vendor tuning (off: the untuned SpiralConfig
    defaults the preset's measured results table was made with)."""
    sensor_noise: bool = False
    """sensor noise in collection, training and evaluation (off: the preset's measured results table)."""
    yaw_alignment: bool = False
    """the demonstrator aligns the plug's yaw with the socket's by eye, as the NIST tasks' does for their
    yaw error (off: the preset has no yaw error, and its measured results table predates it)."""


def preset_task(cfg: DemoConfig) -> TaskSpec:
    """The preset's task: nist-usb at ``cfg.epsilon``, the demonstrator's yaw alignment per ``cfg``."""
    from shield_data.sim_collect.tasks import get_task

    task = get_task("nist-usb").replace(epsilon=tuple(cfg.epsilon))
    if not cfg.yaw_alignment:
        task = task.replace(demo=tuple(kv for kv in task.demo if kv[0] != "yaw_gain"))
    return task


def preset_train_config(cfg: DemoConfig, *, dataset: pathlib.Path, repo_id: str, out: pathlib.Path,
                        **overrides: object) -> TrainConfig:
    """The preset's ``TrainConfig`` (learner, budget, validation) on ``dataset``; ``overrides`` for the
    benchmarks that vary one field (``sync``, ``online_minutes``)."""
    from shield_data.training.agents.ddpg import DDPGConfig
    from shield_data.training.config import TrainConfig
    from shield_data.training.data.features import WrenchConditioning

    # the preset's measured learner (docs/benchmarks.md), not train's later defaults: plain DDPG without BC,
    # the raw wrench, no corrector, the wall-clock budget alone
    kw: dict[str, object] = dict(corrector="none", wrench=WrenchConditioning(), cpu_minutes=None,
              dataset=dataset, repo_id=repo_id, out=out, task="nist-usb", modality="pose-ft", seed=cfg.seed,
              offline_steps=cfg.offline_steps, online_minutes=cfg.online_minutes, robot=cfg.robot,
              epsilon=tuple(cfg.epsilon), sensor_noise=cfg.sensor_noise,
              validation_episodes=cfg.validation_episodes, target_success=cfg.validation_target,
              validation_rounds=cfg.validation_rounds, online_episodes=cfg.online_episodes,
              ddpg=DDPGConfig(hidden=tuple(cfg.hidden)))
    return TrainConfig.from_flat({**kw, **overrides})


def _stage(name: str, t0: float) -> None:
    print(f"[{time.perf_counter() - t0:6.1f}s] {name}", file=sys.stderr, flush=True)


def run_demo(cfg: DemoConfig) -> int:
    """Run the whole SHIELD pipeline on NIST USB with pose + F/T; print the results table and paths."""
    from shield_data.converters import convert_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.policies import make_scripted_policy
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.evaluate import evaluate_policy, results_table, write_results
    from shield_data.training.population import train_population
    from shield_data.viz import record_episode

    out = cfg.out or pathlib.Path("demo_out") / datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    out = pathlib.Path(out)
    if out.exists() and any(out.iterdir()):
        raise ConfigError("--out", str(out), "exists already and is not empty, not overwriting")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    task = preset_task(cfg)
    env = InsertionEnv(task, "pose-ft", robot=cfg.robot, sensor_noise=cfg.sensor_noise)
    print(f"shield-data demo: task {task.name}, modality pose-ft, reset perturbation epsilon="
          f"{list(task.epsilon)} (x, y, z m; rz rad), {cfg.demos} scripted demos, {cfg.eval_episodes} "
          f"evaluation episodes per policy; output in {out.resolve()}", file=sys.stderr)

    _stage(f"collect {cfg.demos} scripted demonstrations -> MCAP", t0)
    logs = out / "demo_logs"
    demo = make_scripted_policy("scripted", task)
    with ProgressRenderer() as show:
        res = collect(env, demo, episodes=cfg.demos, seed=cfg.seed, out_dir=logs, policy_id="scripted",
                      progress=show)
    print(f"  {sum(r.success for r in res)}/{len(res)} demonstrations successful", file=sys.stderr)

    _stage("convert MCAP -> LeRobot dataset", t0)
    ds_root = out / "dataset"
    repo_id = "local/nist-usb-demos"
    rep = convert_logs(logs, repo_id=repo_id, root=ds_root)
    print(f"  {rep.episodes} episodes, {rep.frames} frames", file=sys.stderr)

    seeds = [cfg.seed + i for i in range(cfg.train_seeds)]
    _stage(f"train DDPGfD ({'1 seed' if len(seeds) == 1 else f'{len(seeds)} seeds in parallel'}): "
           f"{cfg.offline_steps} offline updates, then online for up to {cfg.online_minutes} min", t0)
    run_root = out / "run"
    base = preset_train_config(cfg, dataset=ds_root, repo_id=repo_id, out=run_root)
    with ProgressRenderer() as show:  # per seed: episodes, level and final-level success, elapsed, budget left
        run, summaries = train_population(base, seeds, progress=show)
    summary = json.loads((run / "config.json").read_text())["summary"]  # the selected run's own
    for s, summ in summaries.items():
        if summ:
            print(f"  seed {s}: {summ['online_episodes']} online episodes ({summ['online_successes']} successful), "
                  f"{summ['learner_steps']} updates, last-window success {summ['final_window_success']:.2f}, "
                  f"stopped: {summ['stop_reason']}", file=sys.stderr)
        else:
            print(f"  seed {s}: stopped early (another seed reached the target)", file=sys.stderr)
    print(f"  selected seed {summary['seed']}: {run}", file=sys.stderr)
    validated = summary.get("stop") == StopReason.TARGET.value
    shipped = summary.get("selected_actor", "last")
    if not validated:  # never silently: the table below is then the shipped actor's only held-out figure
        print(f"  the budget ended before an actor passed validation; shipped: {shipped}", file=sys.stderr)

    results = []
    eval_seed = cfg.seed + 100_000
    for spec in (str(run), "scripted", "spiral"):
        _stage(f"evaluate {spec if spec != str(run) else 'trained policy'}: {cfg.eval_episodes} episodes", t0)
        untuned = spec == "spiral" and not cfg.spiral_tuned
        policy, pid = resolve_policy(spec, task.replace(spiral=()) if untuned else task)
        with ProgressRenderer() as show:
            r = evaluate_policy(env, policy, episodes=cfg.eval_episodes, seed=eval_seed,
                                policy_id=pid if spec != str(run) else "ddpgfd (trained)", progress=show)
        name = "ddpgfd" if spec == str(run) else spec
        write_results(r, out / f"results_{name}.json")
        results.append(r)

    from shield_data.training.model_card import write_model_card

    card = write_model_card(run, results[:1])  # with its own evaluation; the baselines' stay in results_*.json
    _stage("rerun recordings", t0)
    from shield_data.logs import list_episode_logs, read_episode

    rrd_demo = record_episode(read_episode(list_episode_logs(logs)[0]), out / "demo_episode.rrd")
    online = sorted((run / "online_logs").glob("*.mcap"))
    rrd_online = (record_episode(read_episode(online[-1], allow_incomplete=True), out / "last_online_episode.rrd")
                  if online else "(no online episode: the budget ended first)")
    total = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps({"train": summary, "results": [
        {k: v for k, v in r.items() if k != "per_episode"} for r in results], "wall_s": total}, indent=1))

    print()
    print(f"SHIELD DDPGfD on {task.name} (pose + F/T), reset perturbation +-{task.epsilon[0] * 1e3:.1f} mm x/y, "
          f"+-{task.epsilon[2] * 1e3:.1f} mm z; {cfg.eval_episodes} evaluation episodes each, same seeds")
    print(results_table(results))
    if not validated:
        r = results[0]
        print(f"NOTE: the trained policy did not pass validation before its budget ended (shipped: {shipped}); "
              f"held out here: {r['successes']}/{r['episodes']}")
    print()
    print(f"wrote ({total / 60:.1f} min):")
    for label, p in [("demonstration logs (MCAP)", logs), ("LeRobot dataset", ds_root), ("training run", run),
                     ("model card", card),
                     ("online episode logs (MCAP)", run / "online_logs"),
                     ("results JSON", out / "results_ddpgfd.json"), ("", out / "results_scripted.json"),
                     ("", out / "results_spiral.json"), ("rerun recordings", rrd_demo), ("", rrd_online),
                     ("summary", out / "summary.json")]:
        print(f"  {label:<28} {pathlib.Path(p).resolve()}")
    return 0
