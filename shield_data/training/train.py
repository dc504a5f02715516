"""``shield-data train``: DDPGfD, the SHIELD way: offline on a LeRobot dataset, then online in sim.

``train`` opens the demonstrations and the observation rows (``data``), composes the parts from one
``TrainConfig`` (``system.parts``: learner, replay, curricula, the actors' spec), runs the offline phase and
then the asynchronous actor/learner system, or the synchronous loop with ``--sync`` (``system``), and
leaves a run directory (``run_dir.RunDir``) with the shipped actor, its config and a model card.
``--resume RUN_DIR`` continues a killed or interrupted run from its last checkpoint.
"""

from __future__ import annotations

import dataclasses
import pathlib
import shutil
import warnings
from typing import Any

import torch

from shield_data import schema
from shield_data.errors import ConfigError
from shield_data.progress import Note, ProgressSink, StopReason, TrainFinished
from shield_data.sim_collect.tasks import apply_condition, get_task
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.config import TrainConfig
from shield_data.training.data.demos import DemoSource
from shield_data.training.data.features import GOAL_NAMES, Featurizer
from shield_data.training.data.residual import ResidualBase
from shield_data.training.data.vae import load_vae
from shield_data.training.model_card import write_model_card
from shield_data.training.run_dir import RunDir
from shield_data.training.system.async_loop import AsyncLoop
from shield_data.training.system.checkpoints import check_resumable
from shield_data.training.system.parts import build_parts
from shield_data.training.system.run import Run
from shield_data.training.system.runlog import RunLog
from shield_data.training.system.sync_loop import SyncLoop


def _check_out(out: pathlib.Path) -> None:
    """Refuse a run directory that exists with content, is a file, or cannot be made (a file above it)."""
    above = next((p for p in out.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ConfigError("out", str(out), f"cannot be made: {above} is a file, not a directory")
    if out.exists() and not out.is_dir():
        raise ConfigError("out", str(out), "exists already and is a file, not a run directory; not overwriting")
    if out.exists() and any(out.iterdir()):
        raise ConfigError("out", str(out), "exists already and is not empty, not overwriting")


def _resumed(run: RunDir) -> TrainConfig:
    """The config of the run to continue: its own, as it recorded it."""
    check_resumable(run)
    recorded = run.read_config(flag="--resume")
    try:
        return TrainConfig.from_json({**recorded["train"], "out": str(run.root)})
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError("--resume", str(run.root), f"{run.config}: not a training config this version can "
                                                     f"resume ({type(exc).__name__}: {exc})") from None


def obs_origin(cfg: TrainConfig) -> list[float]:
    """The fixed base-frame origin ``(x, y, z, yaw)`` of ``obs_frame="base"``: the nominal pose of the run's
    task at its training condition (a run evaluated at another location keeps it)."""
    spec = apply_condition(get_task(cfg.task), cfg.condition)
    return [*map(float, spec.wrist_pos()), float(spec.socket_yaw)]


def _run_record(cfg: TrainConfig, demos: DemoSource, featurizer: Featurizer) -> dict[str, Any]:
    """What ``config.json`` records beside the learner's own config: the observation, the demos, the options."""
    return {"algo": cfg.algo, "task": None if demos.offline_only else cfg.task, "condition": cfg.condition,
            "modality": cfg.modality, "robot": cfg.robot, "obs_indices": featurizer.indices,
            "obs_scale": featurizer.scale, "obs_names": featurizer.names, "obs_frame": featurizer.frame,
            "obs_origin": featurizer.origin, "obs_wrench": dataclasses.asdict(featurizer.wrench),
            "obs_residual": None if featurizer.residual is None else featurizer.residual.to_json(),
            "critic_privileged": GOAL_NAMES if featurizer.privileged else [], "vae": "vae" if cfg.vae is not None else None,
            "action_names": demos.action_names, "state_names": schema.STATE_NAMES, "demos": demos.describe(),
            "train": cfg.to_json()}


def train(cfg: TrainConfig, *, progress: ProgressSink | None = None) -> dict[str, Any]:
    """Run DDPGfD (or ``cfg.algo``'s learner); returns a summary and leaves ``cfg.out`` with actor/critic safetensors + config.json.

    ``progress`` gets typed events (``shield_data.progress``): ``TrainProgress`` after each offline chunk
    and each online episode, ``Note`` for remarks such as curriculum promotions, ``TrainFinished`` at the
    end; the same events go to ``cfg.out/progress.jsonl``. The summary records the seed and the typed stop
    reason (``summary["stop"]``, a ``StopReason`` value) beside the readable ``summary["stop_reason"]``.
    """
    resuming = cfg.resume is not None
    if cfg.resume is not None:
        cfg = _resumed(RunDir(cfg.resume))
    assert cfg.out is not None and cfg.modality is not None  # TrainConfig.__post_init__ fills them
    if not resuming:
        _check_out(cfg.out)
    run_dir = RunDir(cfg.out)
    torch.set_num_threads(cfg.torch_threads)
    torch.set_flush_denormal(True)  # tiny weights under L2 decay otherwise turn into slow denormals
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    # a resumed run reads its own copy of the encoder
    vae = None if cfg.vae is None else load_vae(run_dir.vae if resuming else cfg.vae)
    featurizer = Featurizer(cfg.modality, vae, frame=cfg.obs_frame,
                            origin=obs_origin(cfg) if cfg.obs_frame == "base" else None, wrench=cfg.wrench,
                            privileged=isinstance(cfg.learner, DDPGConfig) and cfg.learner.asymmetric,
                            residual=ResidualBase(cfg.residual, cfg.task) if cfg.residual.on else None)
    if cfg.demos:
        demos = DemoSource.open(dataset=cfg.dataset, repo_id=cfg.repo_id, feature_map=cfg.feature_map,
                                camera=cfg.camera if featurizer.image else None, modality=cfg.modality)
    else:
        demos = DemoSource.empty()
    if cfg.feature_map is not None:
        if demos.offline_only and cfg.budget.online_episodes > 0:
            raise ConfigError("--online-episodes", cfg.budget.online_episodes,
                              f"the feature map {cfg.feature_map} names no sim task (task = \"none\"): "
                              "offline only, give --online-episodes 0")
        if demos.task is not None and demos.task != cfg.task:
            cfg = dataclasses.replace(cfg, task=demos.task)
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(float(e) for e in cfg.epsilon))
    if featurizer.privileged and not demos.offline_only and apply_condition(task, cfg.condition).motion is not None:
        raise ConfigError("ddpg.asymmetric", True, f"task {task.name} ({cfg.condition}) moves its socket: the "
                                                   "asymmetric critic's goal is one pose per episode")
    if featurizer.residual is not None and list(demos.action_names) != schema.ACTION_NAMES_XYZRZ:
        raise ConfigError("residual.base", cfg.residual.base, f"the spiral commands {schema.ACTION_NAMES_XYZRZ}, "
                                                              f"the dataset's actions are {list(demos.action_names)}")
    parts = build_parts(cfg, demos, featurizer, task)
    run_dir.root.mkdir(parents=True, exist_ok=True)
    if cfg.vae is not None and not resuming:  # the run carries its frozen encoder, so eval needs nothing else
        shutil.copytree(cfg.vae, run_dir.vae, ignore=shutil.ignore_patterns(".*"))
    runlog = RunLog(run_dir, progress, append=resuming)
    with runlog:
        if featurizer.image:
            runlog.event(Note(f"vision: frozen beta-VAE features ({featurizer.latent}) of camera {cfg.camera!r}"))
        run = Run(cfg, parts, runlog, _run_record(cfg, demos, featurizer))
        if resuming:
            run.restore()
        else:
            run.offline()
            run.checkpoint()
        if cfg.budget.online_episodes == 0:
            run.stop, run.stop_reason = StopReason.OFFLINE_ONLY, "offline only (online_episodes 0)"
        run.budget.start_online()
        if not run.selection.shipped and (why := run.budget.cannot_hold(
                run.selection.reserve_s, cfg.validation.selection)) is not None:
            runlog.event(Note(why))
        loop = SyncLoop(run) if cfg.system.sync else AsyncLoop(run)
        try:
            if not run.done():
                loop.go()
        except KeyboardInterrupt:
            run.checkpoint()
            runlog.event(Note(f"interrupted: checkpoint saved; continue with shield-data train --resume {cfg.out}"))
            raise
        summary = run.finish(on_episode=loop.keepalive)
        write_model_card(run_dir.root)
        runlog.event(TrainFinished(seed=cfg.seed, stop_reason=run.stop or StopReason.EPISODES,
                                   online_episodes=summary["online_episodes"],
                                   selected_success=summary["selected_success"]))
    return summary
