"""The ``shield-data`` command line: each verb parses into its dataclass config and calls the library."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
from collections.abc import Iterator, Sequence

from shield_data.errors import ConfigError, ShieldDataError


def _progress(desc: str, total: int):
    from tqdm import tqdm

    def wrap(it: Iterator) -> Iterator:
        return iter(tqdm(it, total=total, desc=desc, unit="ep", dynamic_ncols=True, file=sys.stderr,
                         disable=None))

    return wrap


def _command_line() -> str:
    import shlex

    return shlex.join(["shield-data", *sys.argv[1:]])


# ------------------------------------------------------------------------------------------------ configs
@dataclasses.dataclass
class CollectConfig:
    """``shield-data collect``: run a policy in sim and log each episode to MCAP.

    Attributes:
        task: task name.
        policy: ``scripted`` | ``spiral`` | a training run directory.
        episodes: number of episodes.
        seed: base seed (episode i is seeded from (seed, i)).
        out: log directory (one ``episode_NNNNNN.mcap`` per episode); existing logs are never overwritten.
        epsilon: reset perturbation bound (x, y, z, rz) overriding the task's, or None.
        modality: observation modality the env exposes (default: the task's; policies read the full state).
        condition: test condition: perturbation | rot45 | moving.
        camera: also render and log the wrist camera (always on for image modalities).
    """

    task: str
    policy: str
    episodes: int
    seed: int
    out: pathlib.Path
    epsilon: tuple[float, float, float, float] | None = None
    modality: str | None = None
    condition: str = "perturbation"
    camera: bool = False

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError("--episodes", self.episodes, "must be >= 1")


@dataclasses.dataclass
class ConvertConfig:
    """``shield-data convert``: MCAP episode logs -> a LeRobot v3 dataset.

    Attributes:
        log_dir: directory of ``*.mcap`` episode logs.
        repo_id: dataset repo id, e.g. ``local/name``.
        root: dataset directory to create (must not exist).
        include_incomplete: include the readable part of logs that lack a footer (crashed collection).
        append: add the logs' episodes to an existing dataset (duplicates by source hash are refused).
        images: camera frames as ``video`` (AV1, pyav-decodable) or lossless ``image`` (PNG).
        topic_map: with a ROS 1 ``.bag`` or ROS 2 bag directory as input, the TOML topic map.
        fps: control clock the bag's streams are aligned onto (default: the map's, else 20).
        align: alignment method: ``hold`` | ``nearest`` | ``average`` (default: the map's, else hold).
        staleness_s: oldest sample a control tick may use (default: the map's, else 0.1 s).
        task: task string of bag episodes (default: the map's).
    """

    log_dir: pathlib.Path
    repo_id: str
    root: pathlib.Path
    include_incomplete: bool = False
    append: bool = False
    images: str = "video"
    topic_map: pathlib.Path | None = None
    fps: float | None = None
    align: str | None = None
    staleness_s: float | None = None
    task: str | None = None

    def __post_init__(self) -> None:
        if "/" not in self.repo_id:
            raise ConfigError("--repo-id", self.repo_id, "must look like 'user/name' (e.g. local/usb-demos)")


@dataclasses.dataclass
class ViewConfig:
    """``shield-data view``: write a rerun recording of a log or a dataset episode.

    Attributes:
        input: an ``.mcap`` episode log or a LeRobot dataset directory.
        episode: dataset episode index (datasets only).
        save: ``.rrd`` path to write (must not exist).
        spawn: open the rerun viewer instead of (or as well as) saving.
        topic_map: with a bag as input, the TOML topic map that reads it.
    """

    input: pathlib.Path
    episode: int = 0
    save: pathlib.Path | None = None
    spawn: bool = False
    topic_map: pathlib.Path | None = None

    def __post_init__(self) -> None:
        if self.save is None and not self.spawn:
            raise ConfigError("--save", None, "give --save OUT.rrd or --spawn")


@dataclasses.dataclass
class DemoConfig:
    """``shield-data demo``: the whole pipeline on the embedded default preset.

    Attributes:
        out: output directory (default: a new ``demo_out/<timestamp>``); must be empty or absent.
        demos: scripted demonstrations to collect.
        eval_episodes: evaluation episodes per policy.
        seed: base seed of the whole run.
        online_minutes: wall-clock budget of the online training phase.
        offline_steps: offline gradient updates on the demonstrations.
        train_seeds: training seeds run in parallel processes; the best by on-policy success is evaluated.
        epsilon: the preset's reset perturbation bound (x, y, z m; rz rad) for demos, training and evaluation.
    """

    out: pathlib.Path | None = None
    demos: int = 25
    eval_episodes: int = 200
    seed: int = 0
    online_minutes: float = 11.0
    offline_steps: int = 2000
    train_seeds: int = 2
    epsilon: tuple[float, float, float, float] = (0.0015, 0.0015, 0.001, 0.0)


# -------------------------------------------------------------------------------------------------- verbs
def cmd_collect(cfg: CollectConfig) -> int:
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.actor_policy import policy_modality, resolve_policy

    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(cfg.epsilon))
    policy, pid = resolve_policy(cfg.policy, task)
    need = policy_modality(policy)
    if need is not None and cfg.modality is not None and cfg.modality != need:
        raise ConfigError("--modality", cfg.modality, f"the policy {cfg.policy} observes {need}")
    env = InsertionEnv(task, cfg.modality or need, condition=cfg.condition, camera=cfg.camera or None)
    results = collect(env, policy, episodes=cfg.episodes, seed=cfg.seed, out_dir=cfg.out, policy_id=pid,
                      progress=_progress("collect", cfg.episodes), command=_command_line())
    k = sum(r.success for r in results)
    print(f"collected {len(results)} episodes of {cfg.task} with {pid}: {k}/{len(results)} successful, "
          f"{sum(r.steps for r in results)} control steps")
    print(f"logs: {cfg.out.resolve()}")
    return 0


def _print_alignment(report) -> None:
    print(report, file=sys.stderr)


def cmd_convert(cfg: ConvertConfig) -> int:
    from shield_data.converters import convert_logs
    from shield_data.logs import list_episode_logs

    if cfg.topic_map is not None:
        from shield_data.converters.bags import convert_bag

        rep = convert_bag(cfg.log_dir, cfg.topic_map, repo_id=cfg.repo_id, root=cfg.root, fps=cfg.fps,
                          method=cfg.align, staleness_s=cfg.staleness_s, task=cfg.task, append=cfg.append,
                          image_mode=cfg.images, on_report=_print_alignment, command=_command_line())
        for path, why in rep.skipped:
            print(f"skipped {path}: {why}", file=sys.stderr)
        print(f"wrote {rep.episodes} episodes, {rep.frames} frames ({rep.successes} successful) as {cfg.repo_id}")
        print(f"dataset: {pathlib.Path(cfg.root).resolve()}")
        return 0

    n = len(list_episode_logs(cfg.log_dir))
    rep = convert_logs(cfg.log_dir, repo_id=cfg.repo_id, root=cfg.root, include_incomplete=cfg.include_incomplete,
                       append=cfg.append, progress=_progress("read logs", n), command=_command_line(),
                       image_mode=cfg.images)
    for path, why in rep.skipped:
        print(f"skipped {path}: {why}", file=sys.stderr)
    for path in rep.included_incomplete:
        print(f"included the readable part of incomplete log {path}", file=sys.stderr)
    print(f"wrote {rep.episodes} episodes, {rep.frames} frames ({rep.successes} successful) as {cfg.repo_id}")
    print(f"dataset: {pathlib.Path(cfg.root).resolve()}")
    return 0


def cmd_train(cfg) -> int:
    from tqdm import tqdm

    from shield_data.training.loop import train

    bar = tqdm(total=cfg.online_episodes, desc="online", unit="ep", file=sys.stderr, disable=None)

    def say(msg: str) -> None:
        if msg.startswith("online ep"):
            bar.update(1)
            bar.set_postfix_str(msg.split(": ", 1)[1])
        else:
            tqdm.write(msg, file=sys.stderr)

    summary = train(cfg, progress=say)
    bar.close()
    print(json.dumps(summary, indent=1))
    print(f"run: {cfg.out.resolve()}")
    return 0


def cmd_eval(cfg) -> int:
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.actor_policy import policy_modality, resolve_policy
    from shield_data.training.evaluate import evaluate_policy, results_table, write_results

    if cfg.out is not None and pathlib.Path(cfg.out).exists():
        raise ConfigError("--out", str(cfg.out), "exists already, not overwriting")
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(cfg.epsilon))
    policy, pid = resolve_policy(cfg.policy, task)
    if cfg.sweep:
        return _eval_sweep(cfg, task, policy, pid)
    env = InsertionEnv(task, policy_modality(policy), condition=cfg.condition)
    res = evaluate_policy(env, policy, episodes=cfg.episodes, seed=cfg.seed,
                          policy_id=pid, log_dir=cfg.log_dir, progress=_progress(f"eval {cfg.policy}", cfg.episodes))
    print(results_table([res]))
    if cfg.out is not None:
        write_results(res, cfg.out)
        print(f"results: {pathlib.Path(cfg.out).resolve()}")
    return 0


def _eval_sweep(cfg, task, policy, pid) -> int:
    """The second vendor's perturbation-grid protocol (paper Sec. V-B); JSON + PNG of success vs offset."""
    from tqdm import tqdm

    from shield_data.sim_collect.sweep import plot_sweep, spiral_sweep
    from shield_data.training.evaluate import write_results

    bar = tqdm(desc="sweep", unit="pt", file=sys.stderr, disable=None)

    def show(point: dict) -> None:
        bar.update(1)
        bar.set_postfix_str(f"offset {1e3 * point.get('radius_m', 0):.2f} mm: "
                            f"{point.get('successes', '?')}/{point.get('attempts', '?')}")

    res = spiral_sweep(task, policy=policy, seed=cfg.seed, condition=cfg.condition, progress=show)
    bar.close()
    res["policy"] = pid
    print(f"{task.name} ({cfg.condition}), {pid}: largest perturbation solved "
          f"{1e3 * (res.get('largest_solved_m') or 0):.2f} mm over {len(res['points'])} grid points")
    if cfg.out is not None:
        write_results(res, cfg.out)
        png = plot_sweep(res, pathlib.Path(cfg.out).with_suffix(".png"))
        print(f"results: {pathlib.Path(cfg.out).resolve()}\nplot: {png.resolve()}")
    return 0


def _episode_for_view(cfg: ViewConfig):
    from shield_data.errors import LogError

    p = cfg.input
    if cfg.topic_map is not None:
        return _bag_episode(p, cfg.topic_map, cfg.episode)
    if p.is_dir() and not (p / "meta" / "info.json").is_file() and (
            (p / "metadata.yaml").is_file() or list(p.glob("*.db3"))):
        raise ConfigError("--topic-map", None, f"{p} is a ROS 2 bag: give --topic-map MAP.toml to read it")
    if p.suffix == ".bag":
        raise ConfigError("--topic-map", None, f"{p} is a ROS 1 bag: give --topic-map MAP.toml to read it")
    if p.is_dir():
        from shield_data.converters.lerobot_reader import dataset_episode

        return dataset_episode(p, cfg.episode)
    if not p.exists() and p.suffix == "" and len(p.parts) == 2:
        # a repo id: a dataset in the Hugging Face / LeRobot cache (HF_LEROBOT_HOME)
        from shield_data.converters.lerobot_reader import dataset_episode

        return dataset_episode(None, cfg.episode, repo_id=str(p))
    if not p.exists():
        raise LogError(p, "no such file or directory")
    from shield_data.logs import read_episode

    ep = read_episode(p, allow_incomplete=True)
    if not ep.complete:
        print(f"{p}: incomplete log (no footer); showing its {ep.num_steps} readable steps", file=sys.stderr)
    return ep


def _bag_episode(path: pathlib.Path, topic_map: pathlib.Path, index: int):
    from shield_data.converters.bags import read_bag_episodes

    episodes, report = read_bag_episodes(path, topic_map)
    print(report, file=sys.stderr)
    if not 0 <= index < len(episodes):
        raise ConfigError("--episode", index, f"the bag has episodes 0..{len(episodes) - 1}")
    return episodes[index].episode


def cmd_view(cfg: ViewConfig) -> int:
    from shield_data.viz import record_episode

    ep = _episode_for_view(cfg)
    out = record_episode(ep, cfg.save, spawn=cfg.spawn, recording_name="shield_data")
    if out is not None:
        print(f"recording: {pathlib.Path(out).resolve()} ({ep.num_steps} steps); open it with `rerun {out}`")
    return 0


@dataclasses.dataclass
class CheckConfig:
    """``shield-data check``: schema, stamps, NaN/inf, flags, rates, success rate and action ranges.

    Attributes:
        input: an ``.mcap`` log, a directory of logs, or a LeRobot dataset directory.
        repo_id: the dataset's repo id (default ``local/<dir name>``).
    """

    input: pathlib.Path
    repo_id: str | None = None
    topic_map: pathlib.Path | None = None


def cmd_check(cfg: CheckConfig) -> int:
    from shield_data.check import check_path

    if cfg.topic_map is not None:
        from shield_data.check import CheckReport, check_episode
        from shield_data.converters.bags import read_bag_episodes

        episodes, align = read_bag_episodes(cfg.input, cfg.topic_map)
        print(align, file=sys.stderr)
        report = CheckReport(target=str(cfg.input))
        for be in episodes:
            check_episode(be.episode, f"{cfg.input}#episode{be.episode.meta.get('episode_index')}", report)
        for e in align.dropped:
            report.add("warning", f"{cfg.input}#episode{e.index}", "alignment", str(e.dropped))
    else:
        report = check_path(cfg.input, repo_id=cfg.repo_id)
    print(report.table())
    return 1 if report.errors else 0


@dataclasses.dataclass
class CardConfig:
    """``shield-data card``: fill the dataset card (a dataset) or the model card (a training run directory)
    template from its files and write it as its README.md.

    Attributes:
        dataset: the LeRobot dataset directory, or a training run directory.
        repo_id: the dataset's repo id (default ``local/<dir name>``).
        stdout: print the card instead of writing it.
    """

    dataset: pathlib.Path
    repo_id: str | None = None
    stdout: bool = False


def cmd_card(cfg: CardConfig) -> int:
    from shield_data.converters.card import render_card, write_card
    from shield_data.training.model_card import is_run_dir, render_model_card, write_model_card

    if is_run_dir(cfg.dataset):  # a training run: its model card
        if cfg.stdout:
            print(render_model_card(cfg.dataset))
        else:
            print(f"model card: {write_model_card(cfg.dataset).resolve()}")
        return 0
    if cfg.stdout:
        print(render_card(cfg.dataset, cfg.repo_id))
    else:
        print(f"card: {write_card(cfg.dataset, cfg.repo_id).resolve()}")
    return 0


@dataclasses.dataclass
class BuildConfig:
    """``shield-data build``: rebuild a dataset exactly from a recipe file.

    Attributes:
        recipe: the recipe TOML (task, policy, episodes, seeds, condition, converter options).
    """

    recipe: pathlib.Path


def cmd_build(cfg: BuildConfig) -> int:
    from shield_data.converters.recipe import build, load_recipe

    recipe = load_recipe(cfg.recipe)
    rep = build(recipe, progress=lambda n: _progress("collect", n))
    print(f"built {recipe.repo_id}: {rep.episodes} episodes, {rep.frames} frames ({rep.successes} successful)")
    print(f"dataset: {recipe.root.resolve()}")
    return 0


@dataclasses.dataclass
class PublishConfig:
    """``shield-data publish``: check a dataset, then push it to the Hugging Face Hub.

    Attributes:
        dataset: the LeRobot dataset directory.
        repo_id: the Hub repo id (``user/name``).
        private: create the repo private.
        token: a Hugging Face token (default: HF_TOKEN or the saved login).
        endpoint: the Hub endpoint (default: HF_ENDPOINT or huggingface.co).
    """

    dataset: pathlib.Path
    repo_id: str
    private: bool = False
    token: str | None = None
    endpoint: str | None = None


def cmd_publish(cfg: PublishConfig) -> int:
    from shield_data.converters.publish import publish

    rep = publish(cfg.dataset, cfg.repo_id, private=cfg.private, token=cfg.token, endpoint=cfg.endpoint)
    print(rep.summary())
    return 0


@dataclasses.dataclass
class ImportBagConfig:
    """``shield-data import-bag``: a ROS 1/2 bag -> our MCAP episode logs (then ``convert`` as for sim logs).

    Attributes:
        bag: a ROS 1 ``.bag`` or a ROS 2 bag directory (sqlite3 or MCAP storage).
        topic_map: the TOML topic map.
        out: log directory to write ``<bag>_epNNN.mcap`` into (existing logs are never overwritten).
        fps: control clock; align: hold | nearest | average; staleness_s: tolerance; task: task string.
    """

    bag: pathlib.Path
    topic_map: pathlib.Path
    out: pathlib.Path
    fps: float | None = None
    align: str | None = None
    staleness_s: float | None = None
    task: str | None = None


def cmd_import_bag(cfg: ImportBagConfig) -> int:
    from shield_data.converters.bags import bag_to_logs

    paths = bag_to_logs(cfg.bag, cfg.topic_map, cfg.out, fps=cfg.fps, method=cfg.align,
                        staleness_s=cfg.staleness_s, task=cfg.task, on_report=_print_alignment)
    print(f"wrote {len(paths)} episode logs to {pathlib.Path(cfg.out).resolve()}")
    return 0


@dataclasses.dataclass
class PretrainVAEConfig:
    """``shield-data pretrain-vae``: beta-VAE on a dataset camera; its frozen latent is the vision feature.

    Attributes:
        dataset: LeRobot dataset with a camera feature.
        camera: camera name (feature ``observation.images.<camera>``).
        out: output directory (vae.safetensors + vae.json); must not exist.
        latent: latent size; beta: KL weight; steps: gradient steps; seed: seed.
        max_frames: subsample the dataset to at most this many frames (evenly spaced).
    """

    dataset: pathlib.Path
    camera: str
    out: pathlib.Path
    latent: int = 32
    beta: float = 4.0
    steps: int = 2000
    seed: int = 0
    max_frames: int | None = 20000


def cmd_pretrain_vae(cfg: PretrainVAEConfig) -> int:
    from tqdm import tqdm

    from shield_data.training.vae import VAEConfig, dataset_frames, save_vae, train_vae

    if cfg.out.exists():
        raise ConfigError("--out", str(cfg.out), "exists already, not overwriting")
    frames = dataset_frames(cfg.dataset, cfg.camera, max_frames=cfg.max_frames)
    vcfg = VAEConfig(latent=cfg.latent, beta=cfg.beta, steps=cfg.steps, seed=cfg.seed)
    bar = tqdm(total=cfg.steps, desc="beta-VAE", unit="step", file=sys.stderr, disable=None)

    def show(m: dict) -> None:
        bar.n = m["step"] + 1
        bar.set_postfix_str(f"recon {m['recon']:.1f} kl {m['kl']:.2f}")
        bar.refresh()

    model, hist = train_vae(frames, vcfg, progress=show)
    bar.close()
    save_vae(model, cfg.out, vcfg, {"dataset": str(cfg.dataset), "camera": cfg.camera, "frames": len(frames),
                                   "history": hist})
    print(f"beta-VAE on {len(frames)} frames of {cfg.camera}: final recon {hist[-1]['recon']:.1f}, "
          f"KL {hist[-1]['kl']:.2f}")
    print(f"vae: {cfg.out.resolve()}")
    return 0


def cmd_demo(cfg: DemoConfig) -> int:
    from shield_data.demo import run_demo

    return run_demo(cfg)


# ------------------------------------------------------------------------------------------------- parser
def _floats4(text: str) -> tuple[float, float, float, float]:
    parts = [p for p in text.replace(",", " ").split() if p]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--epsilon {text!r}: expected 4 numbers 'x,y,z,rz' (m, m, m, rad)") from None
    if len(vals) != 4:
        raise argparse.ArgumentTypeError(f"--epsilon {text!r}: expected 4 numbers 'x,y,z,rz' (m, m, m, rad)")
    return vals  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shield-data", description=__doc__)
    sub = p.add_subparsers(dest="verb", required=True, metavar="VERB")

    c = sub.add_parser("collect", help="run a policy in sim and log episodes to MCAP")
    c.add_argument("--task", required=True)
    c.add_argument("--policy", required=True, help="scripted | spiral | RUN_DIR")
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--out", type=pathlib.Path, required=True, help="log directory")
    c.add_argument("--epsilon", type=_floats4, default=None, help="reset perturbation bound 'x,y,z,rz'")
    c.add_argument("--modality", default=None, help="pose | pose-ft | pose-ft-vision | vision-ft (default: the task's)")
    c.add_argument("--condition", default="perturbation", help="perturbation | rot45 | moving")
    c.add_argument("--camera", action="store_true", help="render and log the wrist camera")

    v = sub.add_parser("convert", help="convert MCAP episode logs into a LeRobot dataset")
    v.add_argument("log_dir", type=pathlib.Path)
    v.add_argument("--repo-id", required=True)
    v.add_argument("--root", type=pathlib.Path, required=True)
    v.add_argument("--include-incomplete", action="store_true",
                   help="include the readable part of logs without a footer (default: skip them)")
    v.add_argument("--append", action="store_true", help="add episodes to an existing dataset")
    v.add_argument("--images", choices=("video", "image"), default="video",
                   help="camera frames as video (default) or lossless images")
    v.add_argument("--topic-map", type=pathlib.Path, default=None,
                   help="TOML topic map: the input is then a ROS 1 .bag or a ROS 2 bag directory")
    v.add_argument("--fps", type=float, default=None, help="bags: control clock to align onto")
    v.add_argument("--align", choices=("hold", "nearest", "average"), default=None, help="bags: alignment")
    v.add_argument("--staleness-s", type=float, default=None, help="bags: staleness tolerance")
    v.add_argument("--task", default=None, help="bags: task string")

    t = sub.add_parser("train", help="DDPGfD: offline on a dataset, then online in sim")
    t.add_argument("--dataset", type=pathlib.Path, required=True)
    t.add_argument("--repo-id", default=None)
    t.add_argument("--task", default="nist-usb")
    t.add_argument("--modality", default=None,
                   help="pose | pose-ft | pose-ft-vision | vision-ft (default: the task's)")
    t.add_argument("--condition", default="perturbation", help="online condition: perturbation | rot45 | moving")
    t.add_argument("--vae", type=pathlib.Path, default=None,
                   help="pretrained beta-VAE dir (pretrain-vae) for the image modalities' frozen features")
    t.add_argument("--camera", default="wrist", help="dataset camera the VAE features are computed from")
    t.add_argument("--out", type=pathlib.Path, required=True)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--offline-steps", type=int, default=2000)
    t.add_argument("--online-episodes", type=int, default=600)
    t.add_argument("--online-minutes", type=float, default=8.0)
    t.add_argument("--updates-per-step", type=float, default=1.0)
    t.add_argument("--target-success", type=float, default=0.99)
    t.add_argument("--window", type=int, default=100, help="episodes in the rolling success window")
    t.add_argument("--no-log-online", action="store_true", help="do not log online episodes to MCAP")
    t.add_argument("--epsilon", type=_floats4, default=None, help="online reset perturbation bound 'x,y,z,rz'")

    e = sub.add_parser("eval", help="evaluate a policy over N episodes")
    e.add_argument("--policy", required=True, help="scripted | spiral | RUN_DIR")
    e.add_argument("--task", default="nist-usb")
    e.add_argument("--episodes", type=int, default=200)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", type=pathlib.Path, default=None, help="RESULTS.json")
    e.add_argument("--log-dir", type=pathlib.Path, default=None, help="also log evaluation episodes to MCAP")
    e.add_argument("--epsilon", type=_floats4, default=None, help="reset perturbation bound 'x,y,z,rz'")
    e.add_argument("--condition", default="perturbation", help="perturbation | rot45 | moving")
    e.add_argument("--sweep", action="store_true",
                   help="run the vendor's perturbation-grid protocol instead; saves a PNG next to --out")

    w = sub.add_parser("view", help="write a rerun recording of a log or a dataset episode")
    w.add_argument("input", type=pathlib.Path, help="LOG.mcap, DATASET_DIR, a bag (with --topic-map), or a "
                                                    "cached dataset's repo id (user/name)")
    w.add_argument("--episode", type=int, default=0)
    w.add_argument("--save", type=pathlib.Path, default=None)
    w.add_argument("--spawn", action="store_true")
    w.add_argument("--topic-map", type=pathlib.Path, default=None, help="read a ROS bag through this topic map")

    k = sub.add_parser("check", help="check a log, a log directory or a dataset; non-zero exit on errors")
    k.add_argument("input", type=pathlib.Path)
    k.add_argument("--repo-id", default=None)
    k.add_argument("--topic-map", type=pathlib.Path, default=None, help="check a ROS bag through this topic map")

    cd = sub.add_parser("card", help="fill the dataset card (DATASET_DIR) or model card (RUN_DIR) -> README.md")
    cd.add_argument("dataset", type=pathlib.Path, metavar="DATASET_DIR|RUN_DIR")
    cd.add_argument("--repo-id", default=None)
    cd.add_argument("--stdout", action="store_true")

    pb = sub.add_parser("publish", help="check a dataset and push it to the Hugging Face Hub")
    pb.add_argument("dataset", type=pathlib.Path)
    pb.add_argument("--repo-id", required=True)
    pb.add_argument("--private", action="store_true")
    pb.add_argument("--token", default=None)
    pb.add_argument("--endpoint", default=None)

    ib = sub.add_parser("import-bag", help="a ROS 1/2 bag -> MCAP episode logs through a topic map")
    ib.add_argument("bag", type=pathlib.Path)
    ib.add_argument("--topic-map", type=pathlib.Path, required=True)
    ib.add_argument("--out", type=pathlib.Path, required=True)
    ib.add_argument("--fps", type=float, default=None)
    ib.add_argument("--align", choices=("hold", "nearest", "average"), default=None)
    ib.add_argument("--staleness-s", type=float, default=None)
    ib.add_argument("--task", default=None)

    pv = sub.add_parser("pretrain-vae", help="beta-VAE pretraining on a dataset camera (frozen vision features)")
    pv.add_argument("--dataset", type=pathlib.Path, required=True)
    pv.add_argument("--camera", required=True)
    pv.add_argument("--out", type=pathlib.Path, required=True)
    pv.add_argument("--latent", type=int, default=32)
    pv.add_argument("--beta", type=float, default=4.0)
    pv.add_argument("--steps", type=int, default=2000)
    pv.add_argument("--seed", type=int, default=0)
    pv.add_argument("--max-frames", type=int, default=20000)

    b = sub.add_parser("build", help="rebuild a dataset exactly from a recipe TOML")
    b.add_argument("recipe", type=pathlib.Path)

    d = sub.add_parser("demo", help="the whole pipeline on the embedded default preset")
    d.add_argument("--out", type=pathlib.Path, default=None)
    d.add_argument("--demos", type=int, default=25)
    d.add_argument("--eval-episodes", type=int, default=200)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--online-minutes", type=float, default=11.0)
    d.add_argument("--train-seeds", type=int, default=2,
                   help="seeds trained in parallel processes; the best is kept (worth it with >= 2 free cores)")
    d.add_argument("--epsilon", type=_floats4, default=(0.0015, 0.0015, 0.001, 0.0),
                   help="reset perturbation bound 'x,y,z,rz' (m, rad) of the preset")
    return p


def _config(args: argparse.Namespace):
    if args.verb == "collect":
        return CollectConfig(task=args.task, policy=args.policy, episodes=args.episodes, seed=args.seed,
                             out=args.out, epsilon=args.epsilon, modality=args.modality, condition=args.condition,
                             camera=args.camera), cmd_collect
    if args.verb == "convert":
        return ConvertConfig(log_dir=args.log_dir, repo_id=args.repo_id, root=args.root,
                             include_incomplete=args.include_incomplete, append=args.append,
                             images=args.images, topic_map=args.topic_map, fps=args.fps, align=args.align,
                             staleness_s=args.staleness_s, task=args.task), cmd_convert
    if args.verb == "train":
        from shield_data.training.loop import TrainConfig

        return TrainConfig(dataset=args.dataset, out=args.out, repo_id=args.repo_id, task=args.task,
                           modality=args.modality, seed=args.seed, offline_steps=args.offline_steps,
                           online_episodes=args.online_episodes, online_minutes=args.online_minutes,
                           updates_per_step=args.updates_per_step, target_success=args.target_success, window=args.window,
                           log_online=not args.no_log_online, epsilon=args.epsilon, condition=args.condition,
                           vae=args.vae, camera=args.camera), cmd_train
    if args.verb == "eval":
        from shield_data.training.evaluate import EvalConfig

        return EvalConfig(policy=args.policy, task=args.task, episodes=args.episodes, seed=args.seed,
                          out=args.out, log_dir=args.log_dir, epsilon=args.epsilon, condition=args.condition,
                          sweep=args.sweep), cmd_eval
    if args.verb == "view":
        return ViewConfig(input=args.input, episode=args.episode, save=args.save, spawn=args.spawn,
                          topic_map=args.topic_map), cmd_view
    if args.verb == "pretrain-vae":
        return PretrainVAEConfig(dataset=args.dataset, camera=args.camera, out=args.out, latent=args.latent,
                                 beta=args.beta, steps=args.steps, seed=args.seed,
                                 max_frames=args.max_frames), cmd_pretrain_vae
    if args.verb == "import-bag":
        return ImportBagConfig(bag=args.bag, topic_map=args.topic_map, out=args.out, fps=args.fps, align=args.align,
                               staleness_s=args.staleness_s, task=args.task), cmd_import_bag
    if args.verb == "publish":
        return PublishConfig(dataset=args.dataset, repo_id=args.repo_id, private=args.private, token=args.token,
                             endpoint=args.endpoint), cmd_publish
    if args.verb == "build":
        return BuildConfig(recipe=args.recipe), cmd_build
    if args.verb == "card":
        return CardConfig(dataset=args.dataset, repo_id=args.repo_id, stdout=args.stdout), cmd_card
    if args.verb == "check":
        return CheckConfig(input=args.input, repo_id=args.repo_id, topic_map=args.topic_map), cmd_check
    return DemoConfig(out=args.out, demos=args.demos, eval_episodes=args.eval_episodes, seed=args.seed,
                      online_minutes=args.online_minutes, train_seeds=args.train_seeds,
                      epsilon=args.epsilon), cmd_demo


def main(argv: Sequence[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        cfg, fn = _config(args)
        return fn(cfg)
    except ShieldDataError as exc:
        print(f"shield-data {args.verb}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shield-data {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
