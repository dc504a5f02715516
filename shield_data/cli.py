"""The ``shield-data`` command line: each verb's options are derived (tyro) from its dataclass config."""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import enum
import functools
import importlib
import io
import json
import pathlib
import re
import sys
import types
import typing
from collections.abc import Callable, Sequence
from typing import Annotated, Any, Literal

import tyro

from shield_data.demo import DemoConfig
from shield_data.errors import ConfigError, ShieldDataError, one_line
from shield_data.executors import ExecutorKind, check_executor_fields
from shield_data.progress_render import ProgressRenderer

if typing.TYPE_CHECKING:
    from shield_data.experiments.config import ReproduceConfig
    from shield_data.training.config import TrainConfig
    from shield_data.training.evaluate import EvalConfig
    from shield_data.training.report import ReportConfig

Align = Literal["hold", "nearest", "average"]
Epsilon = tuple[float, float, float, float]  # x, y, z (m), rz (rad)


def _command_line() -> str:
    import shlex

    return shlex.join(["shield-data", *sys.argv[1:]])


def _refuse_existing(flag: str, path: pathlib.Path | None, why: str = "exists already, not overwriting") -> None:
    """Writers' outputs are checked before any input is read (a refusal costs nothing)."""
    if path is not None and pathlib.Path(path).exists():
        raise ConfigError(flag, str(path), why)


# ------------------------------------------------------------------------------------------------ configs
# The configs of verbs whose work is this module's own glue (policy resolution, env set-up, dispatch between
# logs and bags) live here; ``TrainConfig`` / ``EvalConfig`` / ``DemoConfig`` live beside the function they
# configure. A field's docstring is its ``--help`` text; its default is the only default.
@dataclasses.dataclass
class CollectConfig:
    """``shield-data collect``: run a policy in sim and log each episode to MCAP."""

    task: str
    """task name, e.g. nist-usb (the registry: sim_collect.tasks)."""
    policy: str
    """scripted | spiral | a training run directory; a shipped policy takes overrides of its config's fields
    after a colon, e.g. spiral:pitch=0.0007,spiral_speed=0.015,max_radius=0.006."""
    episodes: int
    """number of episodes."""
    out: pathlib.Path
    """log directory (one episode_NNNNNN.mcap per episode); existing logs are never overwritten."""
    seed: int = 0
    """base seed (episode i is seeded from (seed, i))."""
    epsilon: Epsilon | None = None
    """reset perturbation bound 'x,y,z,rz' (m, m, m, rad) overriding the task's."""
    modality: str | None = None
    """observation modality the env exposes: pose | pose-ft | pose-ft-vision | vision-ft (default: the
    task's; policies read the full state)."""
    condition: str = "perturbation"
    """test condition: perturbation | rot45 | moving."""
    robot: Literal["iiwa", "floating"] = "iiwa"
    """the plug's robot: iiwa (KUKA iiwa 14 under Cartesian impedance, docs/arm.md) | floating (six Cartesian
    impedance joints: fast)."""
    camera: bool = False
    """also render and log the wrist camera (always on for image modalities)."""
    sensor_noise: bool = True
    """apply the default sensor noise (F/T noise, bias, drift; pose noise) to what the policy sees and logs."""
    executor: ExecutorKind = "local"
    """where the episodes run: local (worker processes on this machine) | ray (Ray tasks; docs/scale.md)."""
    workers: int | None = None
    """parallel workers (default: this machine's cores; with ray, the CPUs of a Ray started here)."""
    ray_address: str | None = None
    """with --executor ray, the cluster to join: auto | HOST:PORT (default: start a Ray on this machine)."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError("--episodes", self.episodes, "must be >= 1")
        check_executor_fields(self.executor, self.workers, self.ray_address)


@dataclasses.dataclass
class ConvertConfig:
    """``shield-data convert``: MCAP episode logs (or a ROS bag with --topic-map) -> a LeRobot v3 dataset."""

    log_dir: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="LOG_DIR|BAG")]
    """directory of *.mcap episode logs, or with --topic-map a ROS 1 .bag / ROS 2 bag directory."""
    repo_id: str
    """dataset repo id, e.g. local/name."""
    root: pathlib.Path
    """dataset directory to create (must not exist unless --append)."""
    include_incomplete: bool = False
    """include the readable part of logs that lack a footer (crashed collection); default: skip them."""
    append: bool = False
    """add the logs' episodes to an existing dataset (duplicates by source hash are refused)."""
    images: Literal["video", "image"] = "video"
    """camera frames as video (AV1, pyav-decodable) or lossless image (PNG)."""
    topic_map: pathlib.Path | None = None
    """TOML topic map: the input is then a ROS 1 .bag or a ROS 2 bag directory."""
    fps: float | None = None
    """bags: control clock the streams are aligned onto (default: the map's, else 20)."""
    align: Align | None = None
    """bags: alignment method (default: the map's, else hold)."""
    staleness_s: float | None = None
    """bags: oldest sample a control tick may use (default: the map's, else 0.1 s)."""
    task: str | None = None
    """bags: task string of the episodes (default: the map's)."""
    executor: ExecutorKind = "local"
    """where logs are read: local (worker processes on this machine) | ray (Ray tasks); one writer writes."""
    workers: int | None = None
    """parallel log readers (default: this machine's cores; with ray, the CPUs of a Ray started here)."""
    ray_address: str | None = None
    """with --executor ray, the cluster to join: auto | HOST:PORT (default: start a Ray on this machine)."""

    def __post_init__(self) -> None:
        if "/" not in self.repo_id:
            raise ConfigError("--repo-id", self.repo_id, "must look like 'user/name' (e.g. local/usb-demos)")
        check_executor_fields(self.executor, self.workers, self.ray_address)


@dataclasses.dataclass
class ViewConfig:
    """``shield-data view``: write a rerun recording of a log, a dataset episode or a bag episode."""

    input: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="LOG.mcap|DATASET_DIR|BAG")]
    """an .mcap episode log, a LeRobot dataset directory, a bag (with --topic-map), or a cached dataset's
    repo id (user/name)."""
    episode: int = 0
    """dataset or bag episode index."""
    save: pathlib.Path | None = None
    """.rrd path to write (must not exist)."""
    spawn: bool = False
    """open the rerun viewer instead of (or as well as) saving."""
    topic_map: pathlib.Path | None = None
    """with a bag as input, the TOML topic map that reads it."""

    def __post_init__(self) -> None:
        if self.save is None and not self.spawn:
            raise ConfigError("--save", None, "give --save OUT.rrd or --spawn")


@dataclasses.dataclass
class CheckConfig:
    """``shield-data check``: schema, stamps, NaN/inf, flags, rates, success rate and action ranges."""

    input: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="LOG|LOG_DIR|DATASET_DIR")]
    """an .mcap log, a directory of logs, or a LeRobot dataset directory (a bag with --topic-map)."""
    repo_id: str | None = None
    """the dataset's repo id (default local/<dir name>)."""
    topic_map: pathlib.Path | None = None
    """check a ROS bag through this TOML topic map."""


@dataclasses.dataclass
class CardConfig:
    """``shield-data card``: fill the dataset card (DATASET_DIR) or model card (RUN_DIR) -> its README.md."""

    dataset: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATASET_DIR|RUN_DIR")]
    """the LeRobot dataset directory, or a training run directory."""
    repo_id: str | None = None
    """the dataset's repo id (default local/<dir name>)."""
    stdout: bool = False
    """print the card instead of writing it."""


@dataclasses.dataclass
class BuildConfig:
    """``shield-data build``: rebuild a dataset exactly from a recipe TOML."""

    recipe: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="RECIPE.toml")]
    """the recipe TOML (task, policy, episodes, seeds, condition, converter options)."""


@dataclasses.dataclass
class PublishConfig:
    """``shield-data publish``: check a dataset, then push it to the Hugging Face Hub."""

    dataset: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="DATASET_DIR")]
    """the LeRobot dataset directory."""
    repo_id: str
    """the Hub repo id (user/name)."""
    private: bool = False
    """create the repo private."""
    token: str | None = None
    """a Hugging Face token (default: HF_TOKEN or the saved login)."""
    endpoint: str | None = None
    """the Hub endpoint (default: HF_ENDPOINT or huggingface.co)."""


@dataclasses.dataclass
class ImportBagConfig:
    """``shield-data import-bag``: a ROS 1/2 bag -> MCAP episode logs through a topic map."""

    bag: Annotated[pathlib.Path, tyro.conf.Positional, tyro.conf.arg(metavar="BAG")]
    """a ROS 1 .bag or a ROS 2 bag directory (sqlite3 or MCAP storage)."""
    topic_map: pathlib.Path
    """the TOML topic map (docs/topic-map.md)."""
    out: pathlib.Path
    """log directory to write <bag>_epNNN.mcap into (existing logs are never overwritten)."""
    fps: float | None = None
    """control clock (default: the map's, else 20)."""
    align: Align | None = None
    """alignment method (default: the map's, else hold)."""
    staleness_s: float | None = None
    """oldest sample a control tick may use (default: the map's, else 0.1 s)."""
    task: str | None = None
    """task string of the episodes (default: the map's)."""


@functools.cache
def pretrain_vae_config() -> type:
    """``PretrainVAEConfig`` with its hyper-parameters flattened from ``training.data.vae.VAEConfig`` (loaded on use,
    so the other verbs do not import torch to parse their options)."""
    from shield_data.training.data.vae import VAEConfig

    @dataclasses.dataclass
    class PretrainVAEConfig:
        """``shield-data pretrain-vae``: beta-VAE on a dataset camera; its frozen latent is the vision feature."""

        dataset: pathlib.Path
        """LeRobot dataset with a camera feature."""
        camera: str
        """camera name (feature observation.images.<camera>)."""
        out: pathlib.Path
        """output directory (vae.safetensors + vae.json); must not exist."""
        max_frames: int | None = 20000
        """subsample the dataset to at most this many frames (evenly spaced)."""
        vae: Annotated[VAEConfig, tyro.conf.arg(name="")] = dataclasses.field(default_factory=VAEConfig)
        """beta-VAE hyper-parameters and budget."""

    # the annotation as an object: the string form names VAEConfig, which is local to this function
    PretrainVAEConfig.__annotations__["vae"] = Annotated[VAEConfig, tyro.conf.arg(name="")]
    return PretrainVAEConfig


@functools.cache
def report_config() -> type:
    """``training.report.ReportConfig`` with RUN_DIR positional (the parser's marker is set here, so the
    library module does not import tyro; loaded on use)."""
    from shield_data.training.report import ReportConfig

    ReportConfig.__annotations__["run_dir"] = Annotated[pathlib.Path, tyro.conf.Positional,
                                                        tyro.conf.arg(metavar="RUN_DIR")]
    return ReportConfig


# -------------------------------------------------------------------------------------------------- verbs
def _episode_setup(cfg: CollectConfig | EvalConfig, *, modality: str | None = None,
                   camera: bool | None = None) -> Any:
    """The ``EpisodeSetup`` worker processes build the env and policy from: the config's own fields."""
    from shield_data.sim_collect.collector import EpisodeSetup
    from shield_data.sim_collect.policies import is_scripted
    from shield_data.training.acting.policy import resolve_policy

    return EpisodeSetup(task=cfg.task, policy=cfg.policy, epsilon=None if cfg.epsilon is None else tuple(cfg.epsilon),
                        modality=modality, robot=cfg.robot, condition=cfg.condition, camera=camera,
                        sensor_noise=cfg.sensor_noise,
                        policy_loader=None if is_scripted(cfg.policy) else resolve_policy)


def cmd_collect(cfg: CollectConfig) -> int:
    from shield_data.executors import make_executor
    from shield_data.sim_collect.collector import collect
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import policy_modality, resolve_policy

    executor = make_executor(cfg.executor, workers=cfg.workers, ray_address=cfg.ray_address)
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(cfg.epsilon))
    policy, pid = resolve_policy(cfg.policy, task)
    need = policy_modality(policy)
    if need is not None and cfg.modality is not None and cfg.modality != need:
        raise ConfigError("--modality", cfg.modality, f"the policy {cfg.policy} observes {need}")
    env = InsertionEnv(task, cfg.modality or need, robot=cfg.robot,
                       condition=cfg.condition, camera=cfg.camera or None,
                       sensor_noise=cfg.sensor_noise)
    setup = _episode_setup(cfg, modality=cfg.modality or need, camera=cfg.camera or None)
    with ProgressRenderer() as show:
        results = collect(env, policy, episodes=cfg.episodes, seed=cfg.seed, out_dir=cfg.out, policy_id=pid,
                          progress=show, command=_command_line(), executor=executor, setup=setup)
    k = sum(r.success for r in results)
    print(f"collected {len(results)} episodes of {cfg.task} with {pid}: {k}/{len(results)} successful, "
          f"{sum(r.steps for r in results)} control steps")
    print(f"logs: {cfg.out.resolve()}")
    return 0


def _print_alignment(report) -> None:
    print(report, file=sys.stderr)


def cmd_convert(cfg: ConvertConfig) -> int:
    if not cfg.append:  # before anything is read: the topic map, the bag, the logs
        _refuse_existing("--root", cfg.root, "exists already, not overwriting (use --append to add episodes)")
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

    from shield_data.converters import convert_logs
    from shield_data.executors import make_executor

    executor = make_executor(cfg.executor, workers=cfg.workers, ray_address=cfg.ray_address)
    with ProgressRenderer() as show:
        rep = convert_logs(cfg.log_dir, repo_id=cfg.repo_id, root=cfg.root,
                           include_incomplete=cfg.include_incomplete, append=cfg.append,
                           progress=show, command=_command_line(),
                           image_mode=cfg.images, executor=executor)
    for path, why in rep.skipped:
        print(f"skipped {path}: {why}", file=sys.stderr)
    for path in rep.included_incomplete:
        print(f"included the readable part of incomplete log {path}", file=sys.stderr)
    print(f"wrote {rep.episodes} episodes, {rep.frames} frames ({rep.successes} successful) as {cfg.repo_id}")
    print(f"dataset: {pathlib.Path(cfg.root).resolve()}")
    return 0


def cmd_train(cfg: TrainConfig) -> int:
    from shield_data.training.train import train

    with ProgressRenderer() as show:  # train refuses an existing --out before it reads the dataset
        summary = train(cfg, progress=show)
    print(json.dumps(summary, indent=1, default=str))
    print(f"run: {(cfg.resume or cfg.out).resolve()}")
    return 0


def cmd_eval(cfg: EvalConfig) -> int:
    from shield_data.executors import make_executor
    from shield_data.sim_collect.env import InsertionEnv
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import policy_modality, resolve_policy
    from shield_data.training.evaluate import evaluate_policy, results_table, write_results

    _refuse_existing("--out", cfg.out)
    executor = make_executor(cfg.executor, workers=cfg.workers, ray_address=cfg.ray_address)
    if cfg.sweep and cfg.out is not None:
        _refuse_existing("--out", pathlib.Path(cfg.out).with_suffix(".png"),
                         "its sweep plot exists already, not overwriting")
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(cfg.epsilon))
    policy, pid = resolve_policy(cfg.policy, task)
    if cfg.sweep:
        return _eval_sweep(cfg, task, policy, pid)
    env = InsertionEnv(task, policy_modality(policy), robot=cfg.robot,
                       condition=cfg.condition, sensor_noise=cfg.sensor_noise)
    setup = _episode_setup(cfg, modality=policy_modality(policy))
    with ProgressRenderer() as show:
        res = evaluate_policy(env, policy, episodes=cfg.episodes, seed=cfg.seed, policy_id=pid,
                              log_dir=cfg.log_dir, progress=show, stage=f"eval {cfg.policy}",
                              executor=executor, setup=setup)
    print(results_table([res]))
    if cfg.out is not None:
        write_results(res, cfg.out)
        print(f"results: {pathlib.Path(cfg.out).resolve()}")
    return 0


def _eval_sweep(cfg: EvalConfig, task: Any, policy: Any, pid: str) -> int:
    """The vendor's perturbation-grid protocol (paper Sec. V-B), the same for every policy; JSON + PNG of success
    vs offset."""
    from shield_data.sim_collect.sweep import plot_sweep, vendor_sweep
    from shield_data.training.evaluate import write_results

    with ProgressRenderer() as show:
        res = vendor_sweep(task, policy=policy, seed=cfg.seed, condition=cfg.condition, attempts=cfg.sweep_attempts,
                           max_offset=cfg.sweep_max_offset, sensor_noise=cfg.sensor_noise,
                           robot=cfg.robot, progress=show)
    res["policy"] = pid
    print(f"{task.name} ({cfg.condition}), {pid}: largest perturbation solved "
          f"{1e3 * (res.get('largest_solved_m') or 0):.2f} mm over {len(res['points'])} grid points (solved throughout "
          f"to ring {1e3 * (res.get('solved_square_m') or 0):.2f} mm)")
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
        from shield_data.datasets.reader import dataset_episode

        return dataset_episode(p, cfg.episode)
    if not p.exists() and p.suffix == "" and len(p.parts) == 2:
        # a repo id: a dataset in the Hugging Face / LeRobot cache (HF_LEROBOT_HOME)
        from shield_data.datasets.reader import dataset_episode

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

    _refuse_existing("--save", cfg.save)
    ep = _episode_for_view(cfg)
    out = record_episode(ep, cfg.save, spawn=cfg.spawn, recording_name="shield_data")
    if out is not None:
        print(f"recording: {pathlib.Path(out).resolve()} ({ep.num_steps} steps); open it with `rerun {out}`")
    return 0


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


def cmd_card(cfg: CardConfig) -> int:
    from shield_data.converters.card import render_card, write_card
    from shield_data.training.model_card import render_model_card, write_model_card
    from shield_data.training.run_dir import is_run_dir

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


def cmd_build(cfg: BuildConfig) -> int:
    from shield_data.converters.recipe import build, load_recipe
    from shield_data.training.acting.policy import resolve_policy

    recipe = load_recipe(cfg.recipe)
    _refuse_existing("--recipe", recipe.root, "the recipe's dataset root exists already, not overwriting")
    with ProgressRenderer() as show:
        rep = build(recipe, resolve_policy=resolve_policy, progress=show)
    print(f"built {recipe.repo_id}: {rep.episodes} episodes, {rep.frames} frames ({rep.successes} successful)")
    print(f"dataset: {recipe.root.resolve()}")
    return 0


def cmd_publish(cfg: PublishConfig) -> int:
    from shield_data.converters.publish import publish

    rep = publish(cfg.dataset, cfg.repo_id, private=cfg.private, token=cfg.token, endpoint=cfg.endpoint)
    print(rep.summary())
    return 0


def cmd_import_bag(cfg: ImportBagConfig) -> int:
    from shield_data.converters.bags import bag_to_logs

    if cfg.out.exists() and not cfg.out.is_dir():
        raise ConfigError("--out", str(cfg.out), "is a file, not a log directory")
    paths = bag_to_logs(cfg.bag, cfg.topic_map, cfg.out, fps=cfg.fps, method=cfg.align,
                        staleness_s=cfg.staleness_s, task=cfg.task, on_report=_print_alignment)
    print(f"wrote {len(paths)} episode logs to {pathlib.Path(cfg.out).resolve()}")
    return 0


def cmd_pretrain_vae(cfg: Any) -> int:
    from shield_data.training.data.vae import dataset_frames, save_vae, train_vae

    _refuse_existing("--out", cfg.out)
    frames = dataset_frames(cfg.dataset, cfg.camera, max_frames=cfg.max_frames)
    vcfg = cfg.vae
    with ProgressRenderer() as show:
        model, hist = train_vae(frames, vcfg, progress=show)
    save_vae(model, cfg.out, vcfg, {"dataset": str(cfg.dataset), "camera": cfg.camera, "frames": len(frames),
                                   "history": hist})
    print(f"beta-VAE on {len(frames)} frames of {cfg.camera}: final recon {hist[-1]['recon']:.1f}, "
          f"KL {hist[-1]['kl']:.2f}")
    print(f"vae: {cfg.out.resolve()}")
    return 0


def cmd_demo(cfg: DemoConfig) -> int:
    from shield_data.demo import run_demo

    return run_demo(cfg)


def cmd_report(cfg: ReportConfig) -> int:
    from shield_data.training.report import report, summary_text

    result = report(cfg)  # refuses a non-empty --out before it reads the run
    print(summary_text(result))
    print("plots: " + " ".join(result["plots"]))
    return 0


# ---------------------------------------------------------------------------------------------- reproduce
def cmd_reproduce(cfg: ReproduceConfig) -> int:
    """``shield-data reproduce``: each cell's steps are this module's own verbs (``main``), run by the library."""
    from shield_data.experiments.runner import reproduce
    from shield_data.progress import Note

    def notes(event: Any) -> None:
        if isinstance(event, Note):
            print(event.text, file=sys.stderr, flush=True)

    rep = reproduce(cfg, cli=main, progress=notes)
    print(f"cells: {len(rep['run'])} run, {len(rep['skipped'])} skipped (finished already)"
          + "".join(f"; {name} resumed {', '.join(steps)}" for name, steps in rep["resumed"].items()))
    for name, path in rep["outputs"].items():
        print(f"{name}: {pathlib.Path(path).resolve()}")
    return 0


# ------------------------------------------------------------------------------------------------- parser
class _UsageError(Exception):
    """A command line the parser refuses, as the one line :func:`parse_args` prints before exiting 2 (not a
    ValueError, so tyro lets it through): ``--epsilon`` raises it, :func:`_refusal` makes tyro's failures one."""


class _Rejected(Exception):
    """A config's ``__post_init__`` refused a value: carries its ShieldDataError past tyro (which renders a
    ValueError raised while it builds a config as a box of its own) to :func:`main`, which prints one line."""

    def __init__(self, error: ShieldDataError) -> None:
        super().__init__(str(error))
        self.error = error


def _epsilon_spec(optional: bool) -> Any:
    """``--epsilon 0.003,0.003,0.001,0`` (the README's form) or ``--epsilon 0.003 0.003 0.001 0``."""

    def parse(args: list[str]) -> Epsilon | None:
        text = " ".join(args)
        if optional and text == "None":
            return None
        parts = text.replace(",", " ").split()
        try:
            vals = tuple(float(p) for p in parts)
        except ValueError:
            vals = ()
        if len(vals) != 4:
            raise _UsageError(f"--epsilon {text!r}: expected 4 numbers 'x,y,z,rz' (m, m, m, rad)")
        return vals  # type: ignore[return-value]

    def is_instance(x: object) -> bool:
        return (optional and x is None) or (isinstance(x, tuple) and len(x) == 4)

    return tyro.constructors.PrimitiveConstructorSpec(
        nargs="*", metavar="X,Y,Z,RZ", instance_from_str=parse, is_instance=is_instance,
        str_from_instance=lambda v: ["None"] if v is None else [",".join(repr(float(x)) for x in v)])


_REGISTRY = tyro.constructors.ConstructorRegistry()


def _is_epsilon(typ: Any) -> bool:
    return typing.get_origin(typ) is tuple and typing.get_args(typ) == (float,) * 4


@_REGISTRY.primitive_rule
def _epsilon_rule(info: tyro.constructors.PrimitiveTypeInfo) -> Any:
    """Every ``epsilon: tuple[float, float, float, float] (| None)`` field of every config takes both forms."""
    typ = info.type
    if _is_epsilon(typ):
        return _epsilon_spec(optional=False)
    args = typing.get_args(typ)
    if (typing.get_origin(typ) in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args
            and any(_is_epsilon(a) for a in args)):
        return _epsilon_spec(optional=True)
    return None


_IN_RULE = contextvars.ContextVar("shield_data_cli_struct_rule", default=False)


@_REGISTRY.struct_rule
def _config_rule(info: tyro.constructors.StructTypeInfo) -> Any:
    """Every config dataclass, nested ones included (``--ddpg.gamma 2``), is built by tyro's own rule with its
    ShieldDataError passed through as :class:`_Rejected`."""
    if _IN_RULE.get() or not dataclasses.is_dataclass(info.type):
        return None
    token = _IN_RULE.set(True)
    try:
        spec = tyro.constructors.ConstructorRegistry.get_struct_spec(info)
    finally:
        _IN_RULE.reset(token)
    if not isinstance(spec, tyro.constructors.StructConstructorSpec):
        return spec
    build = spec.instantiate

    def instantiate(*args: Any, **kwargs: Any) -> Any:
        try:
            return build(*args, **kwargs)
        except ShieldDataError as exc:
            raise _Rejected(exc) from None

    return dataclasses.replace(spec, instantiate=instantiate)


# A parse failure is one line naming the option, the value and what it takes (``--fps: 'abc' is not a
# float``): tyro's parse-error hook hands :func:`_refusal` the failure as data (which argument, which value,
# the choices), and every option's reader says in words what it expected (:func:`_worded_rule`).
_NOUNS: dict[Any, str] = {int: "int", float: "float", str: "string", pathlib.Path: "path"}


def _expected(typ: Any, plural: bool = False) -> str | None:
    """What a value of ``typ`` is, in words (``a float``, ``one of: video, image``, ``a list of ints``);
    None for a type it has no words for."""
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if typ in _NOUNS:
        return _NOUNS[typ] + "s" if plural else ("an " if _NOUNS[typ][0] in "aeiou" else "a ") + _NOUNS[typ]
    if typ is type(None):
        return "None"
    if typ is bool:
        return "True or False"
    if origin is Literal:
        return "one of: " + ", ".join(str(a) for a in args)
    if isinstance(typ, type) and issubclass(typ, enum.Enum):
        return "one of: " + ", ".join(m.name for m in typ)
    if origin in (typing.Union, types.UnionType):
        parts = [_expected(a, plural) for a in args]
        return None if None in parts else " or ".join(parts)  # type: ignore[arg-type]
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis and not plural:
        inner = _expected(args[0], plural=True)
        return inner and f"a list of {inner}"
    if origin is tuple and args and len(set(args)) == 1 and not plural:
        inner = _expected(args[0], plural=True)
        return inner and f"{len(args)} {inner}"
    return None


def _choices(typ: Any) -> list[str]:
    """The values a Literal / enum type (or a union of them, None included) takes, in declaration order."""
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin is Literal:
        return [str(a) for a in args]
    if isinstance(typ, type) and issubclass(typ, enum.Enum):
        return [m.name for m in typ]
    if typ is type(None):
        return ["None"]
    return [c for a in args for c in _choices(a)] if origin in (typing.Union, types.UnionType) else []


_IN_PRIMITIVE_RULE = contextvars.ContextVar("shield_data_cli_primitive_rule", default=False)


@_REGISTRY.primitive_rule
def _worded_rule(info: tyro.constructors.PrimitiveTypeInfo) -> Any:
    """Every option's value is read by tyro's own rule (or :func:`_epsilon_rule`); one it cannot read is
    refused as ``'abc' is not a float`` (the value as typed, what the type takes) instead of Python's words."""
    if _IN_PRIMITIVE_RULE.get():
        return None
    token = _IN_PRIMITIVE_RULE.set(True)
    try:
        spec = tyro.constructors.ConstructorRegistry.get_primitive_spec(info)
    finally:
        _IN_PRIMITIVE_RULE.reset(token)
    if not isinstance(spec, tyro.constructors.PrimitiveConstructorSpec):
        return None  # not a primitive: tyro's other rules decide, as before
    read, expected = spec.instance_from_str, _expected(info.type)

    def instance_from_str(args: list[str]) -> Any:
        try:
            return read(args)
        except (ValueError, TypeError) as exc:
            why = expected or f"{spec.metavar} ({one_line(exc)})"  # no words for the type: its metavar, why
            raise ValueError(f"{' '.join(map(str, args))!r} is not {why}") from None

    return dataclasses.replace(spec, instance_from_str=instance_from_str)


def _arg_name(arg: Any) -> str:
    """An argument as the user writes it: its flag(s), or a positional's metavar (``LOG_DIR|BAG``)."""
    return str(arg.lowered.metavar) if arg.is_positional() else "/".join(arg.lowered.name_or_flags)


def _unreadable_given(event: Any) -> str | None:
    """With required arguments missing, a value that was given but cannot be read either (reported first,
    as a parser that reads each value as it comes would): tyro reads values once every required one is there."""
    seen: set[int] = set()
    parsers = [ctx.local_root_parser for ctx in event.missing_arguments]
    while parsers:
        parser = parsers.pop()
        if id(parser) in seen:
            continue
        seen.add(id(parser))
        parsers.extend(parser.child_from_prefix.values())
        for arg in parser.args:
            raw, read = event.partial_output.get(arg.get_output_key()), arg.lowered.instance_from_str
            if read is None or not isinstance(raw, (list, str)):
                continue
            try:
                read([raw] if isinstance(raw, str) else raw)
            except (ValueError, TypeError) as exc:
                return f"{_arg_name(arg)}: {one_line(exc)}"
    return None


def _plain(element: Any) -> str:
    if hasattr(element, "as_str_no_ansi"):
        return element.as_str_no_ansi()
    text = element if isinstance(element, str) else " ".join(element.render(1 << 12))
    return re.sub(r"\x1b\[[0-9;]*m", "", text)


def _refusal(event: Any) -> str:
    """tyro's parse failure ``event`` (a ``tyro._errors.ParseErrorEvent``) as one line."""
    errors = tyro._errors
    if isinstance(event, errors.InvalidChoice):  # the choices as declared (tyro's order of a union's is a set's)
        declared = _choices(event.argument.field.type_stripped)
        choices = sorted(event.choices, key=lambda c: declared.index(c) if c in declared else len(declared))
        return f"{_arg_name(event.argument)}: {event.value!r} is not one of: {', '.join(choices)}"
    if isinstance(event, errors.InstantiationFailure):
        return (f"{_arg_name(event.argument)}: " if event.argument is not None else "") + one_line(event.message)
    if isinstance(event, errors.BadValue):
        name = _arg_name(event.argument)
        if event.offending_value is not None:
            return f"{name}: takes no value, got {event.offending_value!r}"
        field = event.argument.field
        expected = _expected(field.type_stripped) or str(event.argument.lowered.metavar)
        return f"{name}: no value given (expected {expected})"
    if isinstance(event, errors.MissingArgs):
        bad = _unreadable_given(event)
        if bad is not None:
            return bad
        line = "missing " + ", ".join(_arg_name(ctx.arg) for ctx in event.missing_arguments) + " (required)"
        if event.unrecognized_tokens:
            line += f"; unrecognized arguments: {' '.join(event.unrecognized_tokens)}"
        return line
    if isinstance(event, errors.UnrecognizedArgs):
        if event.prog == "shield-data" and not event.tokens[0].startswith("-"):
            return f"unknown command {event.tokens[0]!r}; expected one of: {', '.join(VERBS)}"
        return f"unrecognized arguments: {' '.join(event.tokens)} (see {event.prog} --help)"
    if isinstance(event, errors.MissingSubcommand):
        return f"missing command; expected one of: {', '.join(VERBS)}"
    try:  # a kind of failure this CLI does not produce (mutually exclusive groups, ...): tyro's own words
        title, contents = errors._render(event)
    except Exception:
        return f"cannot parse the command line ({type(event).__name__}; see {event.prog} --help)"
    return one_line("; ".join([title, *(_plain(c) for c in contents)]))


def _raise_refusal(event: Any) -> None:
    raise _UsageError(_refusal(event))


@contextlib.contextmanager
def _parse_errors_on_one_line() -> Any:
    """tyro's parse failures, inside the block, raise :class:`_UsageError` with their one line. A tyro without
    the hook (it is private) prints a box; that box, caught and flattened, is the line instead."""
    hook = getattr(getattr(tyro, "_errors", None), "on_parse_error", None)
    if hook is not None:
        with hook(_raise_refusal):
            yield
        return
    box, refused = io.StringIO(), False
    try:
        with contextlib.redirect_stderr(box):
            yield
    except SystemExit as exc:
        refused = exc.code not in (0, None)
        if refused:
            raise _UsageError(one_line(re.sub(r"[│╭╮╰╯─]+", " ", box.getvalue()))) from None
        raise
    finally:
        if not refused:  # warnings printed while parsing
            sys.stderr.write(box.getvalue())


@dataclasses.dataclass(frozen=True)
class Verb:
    """A verb: where its config class comes from (loaded on use) and the function that runs it."""

    config: Callable[[], type]
    run: Callable[[Any], int]


def _from(module: str, name: str) -> Callable[[], type]:
    return lambda: getattr(importlib.import_module(module), name)


VERBS: dict[str, Verb] = {
    "collect": Verb(lambda: CollectConfig, cmd_collect),
    "convert": Verb(lambda: ConvertConfig, cmd_convert),
    "train": Verb(_from("shield_data.training.config", "TrainConfig"), cmd_train),
    "eval": Verb(_from("shield_data.training.evaluate", "EvalConfig"), cmd_eval),
    "view": Verb(lambda: ViewConfig, cmd_view),
    "demo": Verb(lambda: DemoConfig, cmd_demo),
    "check": Verb(lambda: CheckConfig, cmd_check),
    "card": Verb(lambda: CardConfig, cmd_card),
    "publish": Verb(lambda: PublishConfig, cmd_publish),
    "build": Verb(lambda: BuildConfig, cmd_build),
    "import-bag": Verb(lambda: ImportBagConfig, cmd_import_bag),
    "pretrain-vae": Verb(pretrain_vae_config, cmd_pretrain_vae),
    "report": Verb(report_config, cmd_report),
    "reproduce": Verb(_from("shield_data.experiments.config", "ReproduceConfig"), cmd_reproduce),
}


def _summary(cls: type) -> str:
    """The first line of a config's docstring, without its ``shield-data VERB`` prefix."""
    first = (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else ""
    return first.split("``: ", 1)[1] if "``: " in first else first


def _entry(cls: type) -> Callable[..., Any]:
    """A function taking the config as its one argument, its fields at the top level (``--task``, not
    ``--cfg.task``), described by the first line of the config's docstring (the verb's line in --help)."""

    def parse(cfg: Any) -> Any:
        return cfg

    parse.__annotations__ = {"cfg": Annotated[cls, tyro.conf.arg(name="")], "return": cls}
    parse.__doc__ = _summary(cls)
    parse.__name__ = parse.__qualname__ = cls.__name__
    return parse


def parse_args(argv: Sequence[str]) -> tuple[str, Any]:
    """``argv`` (without the program name) -> (verb, its config); ``--help`` and usage errors exit (status 0/2).

    Only the named verb's config is loaded, so parsing ``check`` does not import torch. A config field's
    ``__post_init__`` error is raised (a ShieldDataError); a command line the parser refuses (a value it cannot
    read, a bad choice, an unknown or missing option) is one line on stderr, ``shield-data VERB: error:
    --fps: 'abc' is not a float or None``, and SystemExit(2)."""
    args = list(argv)
    verb = args[0] if args and args[0] in VERBS else None
    try:
        with _parse_errors_on_one_line():
            if verb is None:  # --help, no verb, an unknown verb: tyro's top level reports it
                cfg = tyro.extras.subcommand_cli_from_dict(
                    {v: _entry(spec.config()) for v, spec in VERBS.items()}, prog="shield-data",
                    description=__doc__, args=args, registry=_REGISTRY)
                return next(v for v, spec in VERBS.items() if isinstance(cfg, spec.config())), cfg
            cls = VERBS[verb].config()
            about = (cls.__doc__ or "").strip().splitlines()[0].replace("``", "")
            return verb, tyro.cli(_entry(cls), prog=f"shield-data {verb}", description=about, args=args[1:],
                                  registry=_REGISTRY)
    except _UsageError as exc:
        print(f"shield-data{f' {verb}' if verb else ''}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


def _option_names(config: type) -> set[str]:
    """The names of ``config``'s options: its fields, and a flat group's (``arg(name="")``) fields beside it."""
    hints = typing.get_type_hints(config, include_extras=True)
    names = set()
    for f in dataclasses.fields(config):
        names.add(f.name)
        hint = hints.get(f.name)
        if typing.get_origin(hint) is Annotated and any(getattr(m, "name", None) == "" for m in hint.__metadata__):
            inner = typing.get_args(hint)[0]
            names |= {g.name for g in dataclasses.fields(inner)} if dataclasses.is_dataclass(inner) else set()
    return names


def as_flag(error: ShieldDataError, config: type) -> ShieldDataError:
    """``error`` with its field named as the command-line flag (``ddpg.hidden`` -> ``--ddpg.hidden``,
    ``online_episodes`` -> ``--online-episodes``) where the field is one of ``config``'s options; else unchanged."""
    if not isinstance(error, ConfigError) or error.field.startswith("-") or not dataclasses.is_dataclass(config):
        return error
    if error.field.split(".")[0] not in _option_names(config):
        return error
    flag = "--" + error.field.replace("_", "-")
    return ConfigError(flag, error.value, str(error).removeprefix(f"{error.field}={error.value!r}: "))


def main(argv: Sequence[str] | None = None) -> int:
    # MUJOCO_GL's default (EGL, else OSMesa) was applied by ``import shield_data``, before any MuJoCo import.
    args = list(sys.argv[1:] if argv is None else argv)
    verb = args[0] if args and args[0] in VERBS else "?"
    try:
        verb, cfg = parse_args(args)  # a command line it refuses: one line, SystemExit(2)
    except _Rejected as exc:
        print(f"shield-data {verb}: error: {as_flag(exc.error, VERBS[verb].config())}", file=sys.stderr)
        return 2
    try:
        return VERBS[verb].run(cfg)
    except ShieldDataError as exc:
        print(f"shield-data {verb}: error: {as_flag(exc, VERBS[verb].config())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"shield-data {verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
