"""``shield-data train``: DDPGfD, the SHIELD way: offline on a LeRobot dataset, then online in sim.

``TrainConfig`` is the one config of the entry point; ``train`` composes the parts from it
(``training.system``: learner, replay, demonstrations, curricula, corrector, actor) and runs the
asynchronous actor/learner system, or the synchronous loop with ``--sync``. ``--resume RUN_DIR`` continues
a killed or interrupted run from its last checkpoint.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import pathlib
import shutil
import warnings
from typing import Any, TextIO

import torch

from shield_data import progress as progress_events
from shield_data import schema
from shield_data.errors import ConfigError
from shield_data.progress import Event, Note, ProgressSink, StopReason, TrainFinished, emit
from shield_data.sim_collect.arm import ROBOTS
from shield_data.sim_collect.observation import get_modality
from shield_data.sim_collect.tasks import apply_condition, get_task
from shield_data.training.acting.actor import CORRECTORS
from shield_data.training.acting.curriculum import CurriculumConfig
from shield_data.training.agents.ddpg import DDPGConfig
from shield_data.training.agents.registry import ALGOS
from shield_data.training.agents.sac import RLPDConfig, SACConfig
from shield_data.training.data.demos import DemoSource
from shield_data.training.data.features import FRAMES, Featurizer
from shield_data.training.data.vae import load_vae
from shield_data.training.model_card import write_model_card
from shield_data.training.run_dir import read_run_config
from shield_data.training.system.run import AsyncLoop, Run, SyncLoop, build_parts, check_resumable

TRAIN_LOG = "train_log.jsonl"
"""Metrics of a run: one JSON line per offline chunk of updates and per online episode."""
PROGRESS_LOG = "progress.jsonl"
"""Progress events of a run, one ``progress.to_dict`` JSON line each (what ``train_population`` forwards)."""


@dataclasses.dataclass
class ReplayConfig:
    """The replay part.

    Attributes:
        prioritized: TD-error prioritised replay instead of the uniform never-evicting buffer (the paper
            found it no better; off by default).
        alpha: priority exponent of the prioritised replay.
        beta: importance-weight exponent of the prioritised replay.
    """

    prioritized: bool = False
    alpha: float = 0.6
    beta: float = 0.4


@dataclasses.dataclass
class TrainConfig:
    """``shield-data train``: DDPGfD (or a comparison learner, ``--algo``) offline on a dataset, then online in sim.

    Attributes:
        algo: the learner: ddpgfd (DDPG with demonstrations in the replay, ``--ddpg.*``) | sac (LeRobot's own
            SAC and gaussian actor, ``--sac.*``) | rlpd (that SAC with symmetric demo/online sampling, LayerNorm
            critics and a critic ensemble, ``--rlpd.*``); the actors act with the deterministic action.
        dataset: root directory of the LeRobot dataset with the demonstrations (None: ``repo_id`` in the
            local Hugging Face / LeRobot cache).
        out: run directory (checkpoints, config, online MCAP logs, training log, progress events); must not
            exist (or be an empty directory).
        repo_id: the dataset's repo id (default ``local/<dataset dir name>``).
        resume: continue the run in this directory from its last checkpoint (every other option is the
            run's own).
        feature_map: TOML mapping another tool's dataset features onto the observation spec
            (``docs/feature-map.md``).
        demos: learn from the dataset's demonstrations (``--no-demos``: plain online DDPG from an empty
            replay, the paper's "pure RL without demonstrations" baseline; no dataset, ``--offline-steps 0``;
            the learner's first update waits for a batch of online transitions).
        obs_frame: the frame of the observed pose and twist: ``reset`` (the episode's reset pose, the paper's
            relative coordinates) or ``base`` (one fixed frame of the robot base, at the trained location's
            nominal pose: the relative-coordinates-off ablation; a dataset must log its reset poses).
        task: sim task for the online phase.
        modality: observation spec the networks see (``observation.MODALITIES``); None: the task's.
        condition: test condition of the online phase (``tasks.CONDITIONS``).
        robot: the plug's robot online (``arm.ROBOTS``: iiwa | floating).
        vae: pretrained beta-VAE directory (``shield-data pretrain-vae``) whose frozen features the image
            modalities observe; copied into the run so the actor is self-contained.
        camera: the dataset camera those features are computed from.
        epsilon: reset perturbation bound (x, y, z m; rz rad) of the online phase; None keeps the task's.
        seed: seeds networks, minibatch sampling and online episodes.
        sync: the synchronous loop (actor and learner alternate in one process; bit-reproducible) instead
            of the asynchronous actor and learner processes.
        actors: actor processes of the asynchronous system.
        executor: where the actors run: local (subprocesses of this process) | ray (Ray actors on a Ray
            cluster; the learner stays here; docs/scale.md).
        ray_address: with executor ray, the cluster to join: auto | HOST:PORT (default: start a Ray on this
            machine). On a cluster the run directory must be on a filesystem every node sees.
        publish_every: learner updates between weight publications to the actors.
        heartbeat_deadline_s: an actor whose heartbeat is older than this is restarted; an actor stops when
            the learner's is.
        corrector: on-policy corrections: none | scripted (the task's scripted corrector) | teleop.
        correction_budget: the most corrector takeovers in a run.
        offline_steps: gradient updates on the dataset before acting.
        online_episodes: maximum online episodes (episode indices 0 .. online_episodes - 1, over all actors).
        online_minutes: wall-clock budget of the online phase.
        cpu_minutes: CPU-time budget of the whole run (learner and actor processes, offline phase and
            validation included). The online phase stops early enough to leave the final selection's
            validation inside it, at the rate the run's validations have measured. None: no CPU budget.
        updates_per_step: gradient updates per online env step; the asynchronous loop holds both sides to it
            (actors wait while the learner is behind, the learner while it has trained on every env step).
        target_success: the success rate the actor must reach on the ``validation_episodes`` held-out
            validation episodes to ship and stop the run.
        window: episodes in the rolling success window.
        validation_episodes: held-out episodes (their own seeds) that check an actor before it is shipped;
            0 ships the last weights unchecked.
        validate_at: rolling success (full window, final curriculum level) at which the current weights are
            validated; they ship, and the run stops, when they pass ``target_success`` on the validation
            episodes (with ``validation_episodes`` 0 the rolling window itself must reach the target).
            Every validation runs on a fresh block of validation seeds, so that repeated tries never select
            weights for one fixed set of episodes.
        validation_rounds: fresh blocks of ``validation_episodes`` the weights must pass in a row to ship (the
            later ones confirm the first: a policy just under the target that passes one block by luck
            seldom passes two).
        revalidate_after: online episodes from the start of a failed validation to the start of the next
            (None: ``window // 5``). The validator process's verdict comes some episodes after its start (the
            learner went on); the next validation starts at once when they are more than this.
        log_online: write every online episode to ``out/online_logs`` as MCAP (the asynchronous system's
            transport: always on there).
        sensor_noise: apply the env's default sensor noise online (``sim_collect.noise.SensorNoise``).
        checkpoint_every: online episodes between checkpoints.
        torch_threads: torch intra-op threads of the learner.
        ddpg: learner hyper-parameters of ``--algo ddpgfd``.
        sac: learner hyper-parameters of ``--algo sac``.
        rlpd: learner hyper-parameters of ``--algo rlpd``.
        replay: replay options.
        curriculum: task (perturbation) and action-space curricula of the online phase; the stopping
            window counts only episodes at their final levels.
    """

    dataset: pathlib.Path | None = None
    out: pathlib.Path | None = None
    algo: str = "ddpgfd"
    repo_id: str | None = None
    resume: pathlib.Path | None = None
    feature_map: pathlib.Path | None = None
    demos: bool = True
    obs_frame: str = "reset"
    task: str = "nist-usb"
    modality: str | None = None
    condition: str = "perturbation"
    robot: str = "iiwa"
    vae: pathlib.Path | None = None
    camera: str = "wrist"
    epsilon: tuple[float, float, float, float] | None = None
    seed: int = 0
    sync: bool = False
    actors: int = 1
    executor: str = "local"
    ray_address: str | None = None
    publish_every: int = 100
    heartbeat_deadline_s: float = 30.0
    corrector: str = "none"
    correction_budget: int = 20
    offline_steps: int = 2000
    online_episodes: int = 600
    online_minutes: float = 8.0
    cpu_minutes: float | None = None
    updates_per_step: float = 1.0
    target_success: float = 0.99
    window: int = 100
    validation_episodes: int = 200
    validate_at: float = 0.9
    validation_rounds: int = 1
    revalidate_after: int | None = None
    log_online: bool = True
    sensor_noise: bool = True
    checkpoint_every: int = 10
    torch_threads: int = 1
    ddpg: DDPGConfig = dataclasses.field(default_factory=DDPGConfig)
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    rlpd: RLPDConfig = dataclasses.field(default_factory=RLPDConfig)
    replay: ReplayConfig = dataclasses.field(default_factory=ReplayConfig)
    curriculum: CurriculumConfig = dataclasses.field(default_factory=CurriculumConfig)

    def __post_init__(self) -> None:
        if self.resume is not None:
            self.resume = pathlib.Path(self.resume)
            return  # the run's own config is loaded by train()
        if self.out is None:
            raise ConfigError("--out", None, "give the run directory to create (or --resume RUN_DIR)")
        if not self.demos:
            for f in ("dataset", "repo_id", "feature_map"):
                if getattr(self, f) is not None:
                    raise ConfigError(f"--{f.replace('_', '-')}", str(getattr(self, f)),
                                      "contradicts --no-demos (which trains without a dataset)")
            if self.offline_steps:
                raise ConfigError("--offline-steps", self.offline_steps,
                                  "--no-demos has no dataset to learn from offline: give --offline-steps 0")
        elif self.dataset is None and not self.repo_id:
            raise ConfigError("--dataset", None, "give a dataset directory, or --repo-id of one in the local cache "
                                                 "(or --no-demos to train without demonstrations)")
        self.out = pathlib.Path(self.out)
        self.dataset = None if self.dataset is None else pathlib.Path(self.dataset)
        spec = apply_condition(get_task(self.task), self.condition)
        if self.obs_frame not in FRAMES:
            raise ConfigError("obs_frame", self.obs_frame, f"unknown observation frame; known: {', '.join(FRAMES)}")
        if self.robot not in ROBOTS:
            raise ConfigError("robot", self.robot, f"unknown robot; known: {', '.join(ROBOTS)}")
        if self.algo not in ALGOS:
            raise ConfigError("algo", self.algo, f"unknown learner; known: {', '.join(ALGOS)}")
        if self.algo != "ddpgfd" and self.replay.prioritized:
            raise ConfigError("replay.prioritized", True, f"--algo {self.algo} samples uniformly or symmetrically "
                                                          "(rlpd); prioritised replay is DDPGfD's option")
        if self.corrector not in CORRECTORS:
            raise ConfigError("corrector", self.corrector, f"unknown corrector; known: {', '.join(CORRECTORS)}")
        if self.modality is None:
            self.modality = spec.modality
        image = get_modality(self.modality).image
        if self.vae is not None:
            self.vae = pathlib.Path(self.vae)
        if self.feature_map is not None:
            self.feature_map = pathlib.Path(self.feature_map)
        if image and self.vae is None:
            raise ConfigError("vae", None, f"modality {self.modality} observes the wrist camera: pass --vae "
                                           "VAE_DIR from shield-data pretrain-vae")
        if not image and self.vae is not None:
            raise ConfigError("vae", str(self.vae), f"modality {self.modality} observes no image")
        for f in ("offline_steps", "online_episodes", "validation_episodes", "correction_budget"):
            if getattr(self, f) < 0:
                raise ConfigError(f, getattr(self, f), "must be >= 0")
        if self.revalidate_after is not None and self.revalidate_after < 0:
            raise ConfigError("revalidate_after", self.revalidate_after, "must be >= 0 (or unset)")
        for f in ("online_minutes", "updates_per_step"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f, getattr(self, f), "must be >= 0")
        if not self.heartbeat_deadline_s > 0:
            raise ConfigError("heartbeat_deadline_s", self.heartbeat_deadline_s, "must be > 0")
        for f in ("target_success", "validate_at"):
            if not 0 <= getattr(self, f) <= 1:
                raise ConfigError(f, getattr(self, f), "must be in [0, 1]")
        for f in ("window", "checkpoint_every", "torch_threads", "actors", "publish_every", "validation_rounds"):
            if getattr(self, f) < 1:
                raise ConfigError(f, getattr(self, f), "must be >= 1")
        from shield_data.executors import check_executor_fields, import_ray

        check_executor_fields(self.executor, None, self.ray_address, prefix="")
        if self.executor == "ray":
            if self.sync:
                raise ConfigError("executor", "ray", "--sync runs in one process: train without --sync to put "
                                                     "the actors on Ray")
            if self.corrector == "teleop":
                raise ConfigError("executor", "ray", "--corrector teleop needs the actor's viewer on this machine: "
                                                     "use --executor local")
            import_ray()  # without the extra: the one-line error that names it
        if not self.sync and not self.log_online:
            raise ConfigError("log_online", False, "the asynchronous system moves every online episode through its "
                                                   "MCAP log: keep --log-online, or train with --sync")
        if self.epsilon is not None:
            eps = tuple(float(e) for e in self.epsilon)
            if len(eps) != 4 or not all(math.isfinite(e) and e >= 0 for e in eps):
                raise ConfigError("epsilon", self.epsilon, "needs 4 finite bounds >= 0 (x, y, z m; rz rad)")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        for f in ALGOS.values():
            d[f]["hidden"] = list(getattr(self, f).hidden)
        for k in ("dataset", "out", "vae", "resume", "feature_map"):
            d[k] = None if getattr(self, k) is None else str(getattr(self, k))
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrainConfig:
        """The config a run recorded (``config.json["train"]``)."""
        d = dict(d)
        d["ddpg"] = DDPGConfig(**d["ddpg"])
        d["sac"] = SACConfig(**d.get("sac", {}))  # runs from before --algo have neither
        d["rlpd"] = RLPDConfig(**d.get("rlpd", {}))
        d["replay"] = ReplayConfig(**d.get("replay", {}))
        d["curriculum"] = CurriculumConfig(**d["curriculum"])
        if d.get("epsilon") is not None:
            d["epsilon"] = tuple(d["epsilon"])
        d["resume"] = None
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


class _RunLog:
    """The run's two logs, closed and flushed however the run ends: ``train_log.jsonl`` (metrics, one line
    per offline chunk and online episode) and ``progress.jsonl`` (every progress event, ``progress.to_dict``,
    flushed per event so a parent process can follow it: ``population.py``)."""

    def __init__(self, out: pathlib.Path, sink: ProgressSink | None, *, append: bool = False) -> None:
        self.out, self.sink, self.mode = out, sink, "a" if append else "x"
        self._metrics: TextIO | None = None
        self._events: TextIO | None = None
        self._pending: list[Event] = []

    def __enter__(self) -> _RunLog:
        with contextlib.ExitStack() as stack:
            self._metrics = stack.enter_context(open(self.out / TRAIN_LOG, self.mode))
            self._events = stack.enter_context(open(self.out / PROGRESS_LOG, self.mode))
            stack.pop_all()
        for event in self._pending:
            self._write_event(event)
        self._pending.clear()
        return self

    def __exit__(self, *exc: object) -> None:
        for fh in (self._metrics, self._events):
            if fh is not None:
                fh.close()

    def metrics(self, row: dict[str, Any], *, flush: bool = False) -> None:
        assert self._metrics is not None
        self._metrics.write(json.dumps(row) + "\n")
        if flush:
            self._metrics.flush()

    def event(self, event: Event) -> None:
        """Emit ``event`` to the sink and log it (events before the logs open are logged when they do)."""
        if self._events is None:
            self._pending.append(event)
        else:
            self._write_event(event)
        emit(self.sink, event)

    def _write_event(self, event: Event) -> None:
        assert self._events is not None
        self._events.write(json.dumps(progress_events.to_dict(event)) + "\n")
        self._events.flush()


def _check_out(out: pathlib.Path) -> None:
    """Refuse a run directory that exists with content, is a file, or cannot be made (a file above it)."""
    above = next((p for p in out.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ConfigError("out", str(out), f"cannot be made: {above} is a file, not a directory")
    if out.exists() and not out.is_dir():
        raise ConfigError("out", str(out), "exists already and is a file, not a run directory; not overwriting")
    if out.exists() and any(out.iterdir()):
        raise ConfigError("out", str(out), "exists already and is not empty, not overwriting")


def obs_origin(cfg: TrainConfig) -> list[float]:
    """The fixed base-frame origin ``(x, y, z, yaw)`` of ``obs_frame="base"``: the nominal pose of the run's
    task at its training condition (a run evaluated at another location keeps it)."""
    spec = apply_condition(get_task(cfg.task), cfg.condition)
    return [*map(float, spec.wrist_pos()), float(spec.socket_yaw)]


def train(cfg: TrainConfig, *, progress: ProgressSink | None = None) -> dict[str, Any]:
    """Run DDPGfD (or ``cfg.algo``'s learner); returns a summary and leaves ``cfg.out`` with actor/critic safetensors + config.json.

    ``progress`` gets typed events (``shield_data.progress``): ``TrainProgress`` after each offline chunk
    and each online episode, ``Note`` for remarks such as curriculum promotions, ``TrainFinished`` at the
    end; the same events go to ``cfg.out/progress.jsonl``. The summary records the seed and the typed stop
    reason (``summary["stop"]``, a ``StopReason`` value) beside the readable ``summary["stop_reason"]``.
    """
    resuming = cfg.resume is not None
    if resuming:
        check_resumable(cfg.resume)
        recorded = read_run_config(cfg.resume, flag="--resume")
        try:
            cfg = TrainConfig.from_json({**recorded["train"], "out": str(cfg.resume)})
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError("--resume", str(cfg.resume), f"{cfg.resume / 'config.json'}: not a training config "
                                                           f"this version can resume ({type(exc).__name__}: {exc})") from None
    else:
        _check_out(cfg.out)
    torch.set_num_threads(cfg.torch_threads)
    torch.set_flush_denormal(True)  # tiny weights under L2 decay otherwise turn into slow denormals
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    vae_dir = cfg.out / "vae" if resuming else cfg.vae  # a run carries its own copy of the encoder
    featurizer = Featurizer(cfg.modality, load_vae(vae_dir) if cfg.vae is not None else None,
                            frame=cfg.obs_frame, origin=obs_origin(cfg) if cfg.obs_frame == "base" else None)
    if cfg.demos:
        demos = DemoSource.open(dataset=cfg.dataset, repo_id=cfg.repo_id, feature_map=cfg.feature_map,
                                camera=cfg.camera if featurizer.image else None, modality=cfg.modality)
    else:
        demos = DemoSource.empty()
    if cfg.feature_map is not None:
        if demos.offline_only and cfg.online_episodes > 0:
            raise ConfigError("--online-episodes", cfg.online_episodes,
                              f"the feature map {cfg.feature_map} names no sim task (task = \"none\"): "
                              "offline only, give --online-episodes 0")
        if demos.task is not None and demos.task != cfg.task:
            cfg = dataclasses.replace(cfg, task=demos.task)
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(float(e) for e in cfg.epsilon))
    parts = build_parts(cfg, demos, featurizer, task)
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.vae is not None and not resuming:  # the run carries its frozen encoder, so eval needs nothing else
        shutil.copytree(cfg.vae, cfg.out / "vae", ignore=shutil.ignore_patterns(".*"))
    extra = {"algo": cfg.algo, "task": None if demos.offline_only else cfg.task, "condition": cfg.condition, "modality": cfg.modality, "robot": cfg.robot,
             "obs_indices": featurizer.indices, "obs_scale": featurizer.scale, "obs_names": featurizer.names,
             "obs_frame": featurizer.frame, "obs_origin": featurizer.origin,
             "vae": "vae" if cfg.vae is not None else None, "action_names": demos.action_names,
             "state_names": schema.STATE_NAMES, "demos": demos.describe(), "train": cfg.to_json()}
    runlog = _RunLog(cfg.out, progress, append=resuming)
    with runlog:
        if featurizer.image:
            runlog.event(Note(f"vision: frozen beta-VAE features ({featurizer.latent}) of camera {cfg.camera!r}"))
        run = Run(cfg, parts, runlog, extra)
        if resuming:
            run.restore()
        else:
            run.offline()
            run.checkpoint()
        if cfg.online_episodes == 0:
            run.stop, run.stop_reason = StopReason.OFFLINE_ONLY, "offline only (online_episodes 0)"
        run.start_online()
        loop = SyncLoop(run) if cfg.sync else AsyncLoop(run)
        try:
            if not run.done():
                loop.go()
        except KeyboardInterrupt:
            run.checkpoint()
            runlog.event(Note(f"interrupted: checkpoint saved; continue with shield-data train --resume {cfg.out}"))
            raise
        summary = run.finish()
        write_model_card(cfg.out)
        runlog.event(TrainFinished(seed=cfg.seed, stop_reason=run.stop or StopReason.EPISODES,
                                   online_episodes=summary["online_episodes"],
                                   selected_success=summary["selected_success"]))
    return summary
