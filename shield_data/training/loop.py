"""DDPGfD, the SHIELD way: offline on a LeRobot dataset, then online in sim, one uniform never-evicting replay.

Composition: ``DDPGLearner`` (learning) + ``UniformReplay`` seeded with the dataset's demonstrations as
the agent's own data + an online actor with no exploration noise whose every episode is logged to MCAP
and appended to the replay. Both kinds of episode take one road (``training.episodes``).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import json
import math
import pathlib
import shutil
import time
import warnings
from typing import Any, TextIO

import numpy as np
import torch

from shield_data import progress as progress_events
from shield_data import schema
from shield_data.datasets import load_dataset, load_replay
from shield_data.errors import ConfigError, DatasetError
from shield_data.progress import Event, Note, ProgressSink, StopReason, TrainFinished, TrainProgress, emit
from shield_data.sim_collect.arm import ROBOTS
from shield_data.sim_collect.collector import episode_log_name, episode_seed, run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.observation import CAMERA_NAME, get_modality
from shield_data.sim_collect.tasks import CircleMotion, apply_condition, get_task
from shield_data.training.actor_policy import ActorPolicy
from shield_data.training.curriculum import CurriculumConfig, PerturbationCurriculum
from shield_data.training.ddpg import DDPGConfig, DDPGLearner
from shield_data.training.episodes import add_episodes, check_replay_tensors, dataset_episodes, from_episode
from shield_data.training.features import Featurizer
from shield_data.training.model_card import write_model_card
from shield_data.training.replay import UniformReplay
from shield_data.training.vae import dataset_frames, load_vae

TRAIN_LOG = "train_log.jsonl"
"""Metrics of a run: one JSON line per offline chunk of updates and per online episode."""
PROGRESS_LOG = "progress.jsonl"
"""Progress events of a run, one ``progress.to_dict`` JSON line each (what ``train_population`` forwards)."""


@dataclasses.dataclass
class TrainConfig:
    """``shield-data train``: DDPGfD offline on a dataset, then online in sim.

    Attributes:
        dataset: root directory of the LeRobot dataset with the demonstrations.
        out: run directory (checkpoints, config, online MCAP logs, training log, progress events); must not
            exist (or be an empty directory).
        repo_id: the dataset's repo id (default ``local/<dataset dir name>``).
        task: sim task for the online phase.
        modality: observation spec the networks see (``observation.MODALITIES``); None: the task's.
        condition: test condition of the online phase (``tasks.CONDITIONS``).
        robot: the plug's robot online (``arm.ROBOTS``: iiwa | floating).
        vae: pretrained beta-VAE directory (``shield-data pretrain-vae``) whose frozen features the image
            modalities observe; copied into the run so the actor is self-contained.
        camera: the dataset camera those features are computed from.
        epsilon: reset perturbation bound (x, y, z m; rz rad) of the online phase; None keeps the task's.
        seed: seeds networks, minibatch sampling and online episodes.
        offline_steps: gradient updates on the dataset before acting.
        online_episodes: maximum online episodes.
        online_minutes: wall-clock budget of the online phase.
        updates_per_step: gradient updates per online env step.
        target_success: stop early when the last ``window`` online episodes reach this success rate.
        window: episodes in the rolling success window.
        log_online: write every online episode to ``out/online_logs`` as MCAP.
        sensor_noise: apply the env's default sensor noise online (``sim_collect.noise.SensorNoise``).
        checkpoint_every: online episodes between checkpoints.
        torch_threads: torch intra-op threads of the learner.
        ddpg: learner hyper-parameters.
        curriculum: task (perturbation) and action-space curriculum of the online phase; the stopping
            window counts only episodes at the final level.
    """

    dataset: pathlib.Path
    out: pathlib.Path
    repo_id: str | None = None
    task: str = "nist-usb"
    modality: str | None = None
    condition: str = "perturbation"
    robot: str = "iiwa"
    vae: pathlib.Path | None = None
    camera: str = "wrist"
    epsilon: tuple[float, float, float, float] | None = None
    seed: int = 0
    offline_steps: int = 2000
    online_episodes: int = 600
    online_minutes: float = 8.0
    updates_per_step: float = 1.0
    target_success: float = 0.99
    window: int = 100
    log_online: bool = True
    sensor_noise: bool = True
    checkpoint_every: int = 10
    torch_threads: int = 1
    ddpg: DDPGConfig = dataclasses.field(default_factory=DDPGConfig)
    curriculum: CurriculumConfig = dataclasses.field(default_factory=CurriculumConfig)

    def __post_init__(self) -> None:
        self.dataset, self.out = pathlib.Path(self.dataset), pathlib.Path(self.out)
        spec = apply_condition(get_task(self.task), self.condition)
        if self.robot not in ROBOTS:
            raise ConfigError("robot", self.robot, f"unknown robot; known: {', '.join(ROBOTS)}")
        if self.modality is None:
            self.modality = spec.modality
        image = get_modality(self.modality).image
        if self.vae is not None:
            self.vae = pathlib.Path(self.vae)
        if image and self.vae is None:
            raise ConfigError("vae", None, f"modality {self.modality} observes the wrist camera: pass --vae "
                                           "VAE_DIR from shield-data pretrain-vae")
        if not image and self.vae is not None:
            raise ConfigError("vae", str(self.vae), f"modality {self.modality} observes no image")
        for f in ("offline_steps", "online_episodes"):
            if getattr(self, f) < 0:
                raise ConfigError(f, getattr(self, f), "must be >= 0")
        for f in ("online_minutes", "updates_per_step"):
            if not getattr(self, f) >= 0:
                raise ConfigError(f, getattr(self, f), "must be >= 0")
        if not 0 <= self.target_success <= 1:
            raise ConfigError("target_success", self.target_success, "must be in [0, 1]")
        for f in ("window", "checkpoint_every", "torch_threads"):
            if getattr(self, f) < 1:
                raise ConfigError(f, getattr(self, f), "must be >= 1")
        if self.epsilon is not None:
            eps = tuple(float(e) for e in self.epsilon)
            if len(eps) != 4 or not all(math.isfinite(e) and e >= 0 for e in eps):
                raise ConfigError("epsilon", self.epsilon, "needs 4 finite bounds >= 0 (x, y, z m; rz rad)")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["ddpg"]["hidden"] = list(self.ddpg.hidden)
        d["dataset"], d["out"] = str(self.dataset), str(self.out)
        d["vae"] = None if self.vae is None else str(self.vae)
        return d


class _RunLog:
    """The run's two logs, closed and flushed however the run ends: ``train_log.jsonl`` (metrics, one line
    per offline chunk and online episode) and ``progress.jsonl`` (every progress event, ``progress.to_dict``,
    flushed per event so a parent process can follow it: ``population.py``)."""

    def __init__(self, out: pathlib.Path, sink: ProgressSink | None) -> None:
        self.out, self.sink = out, sink
        self._metrics: TextIO | None = None
        self._events: TextIO | None = None
        self._pending: list[Event] = []

    def __enter__(self) -> _RunLog:
        with contextlib.ExitStack() as stack:
            self._metrics = stack.enter_context(open(self.out / TRAIN_LOG, "x"))
            self._events = stack.enter_context(open(self.out / PROGRESS_LOG, "x"))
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


def train(cfg: TrainConfig, *, progress: ProgressSink | None = None) -> dict[str, Any]:
    """Run DDPGfD; returns a summary and leaves ``cfg.out`` with actor/critic safetensors + config.json.

    ``progress`` gets typed events (``shield_data.progress``): ``TrainProgress`` after each offline chunk
    and each online episode, ``Note`` for remarks such as curriculum promotions, ``TrainFinished`` at the
    end; the same events go to ``cfg.out/progress.jsonl``. The summary records the seed and the typed stop
    reason (``summary["stop"]``, a ``StopReason`` value) beside the readable ``summary["stop_reason"]``.
    """
    _check_out(cfg.out)
    runlog = _RunLog(cfg.out, progress)
    torch.set_num_threads(cfg.torch_threads)
    torch.set_flush_denormal(True)  # tiny weights under L2 decay otherwise turn into slow denormals
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    repo_id = cfg.repo_id or f"local/{cfg.dataset.name}"
    ds = load_dataset(repo_id, cfg.dataset)  # opened once: the replay columns, and the frames if any
    rt = load_replay(repo_id, cfg.dataset, dataset=ds)
    check_replay_tensors(rt, cfg.dataset)
    if rt.state_names and rt.state_names != schema.STATE_NAMES:
        raise DatasetError(cfg.dataset, f"observation.state names {rt.state_names} differ from {schema.STATE_NAMES}")
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(float(e) for e in cfg.epsilon))
    featurizer = Featurizer(cfg.modality, load_vae(cfg.vae) if cfg.vae is not None else None)
    frames = None
    if featurizer.image:
        runlog.event(Note(f"vision: frozen beta-VAE features ({featurizer.latent}) of camera {cfg.camera!r}"))
        frames = dataset_frames(cfg.dataset, cfg.camera, repo_id=repo_id, dataset=ds)
        if len(frames) != len(rt):
            raise DatasetError(cfg.dataset, f"camera {cfg.camera!r} has {len(frames)} frames for {len(rt)} steps")
    indices, scale = featurizer.indices, featurizer.scale
    action_dim = rt.action.shape[1]
    learner = DDPGLearner(cfg.ddpg, action_dim, indices, scale, seed=cfg.seed)
    replay = UniformReplay(featurizer.dim, action_dim, gamma=cfg.ddpg.gamma, n_step=cfg.ddpg.n_step)
    add_episodes(replay, featurizer, dataset_episodes(rt, frames))
    rng = np.random.default_rng([cfg.seed, 7])
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.vae is not None:  # the run carries its frozen encoder, so eval needs nothing else
        shutil.copytree(cfg.vae, cfg.out / "vae", ignore=shutil.ignore_patterns(".*"))
    extra = {"task": cfg.task, "condition": cfg.condition, "modality": cfg.modality, "obs_indices": indices,
             "obs_scale": scale, "obs_names": featurizer.names, "vae": "vae" if cfg.vae is not None else None,
             "action_names": rt.action_names or schema.ACTION_NAMES_XYZRZ, "state_names": schema.STATE_NAMES,
             "train": cfg.to_json()}
    with runlog:
        return _train_run(cfg, task, featurizer, learner, replay, rng, extra, runlog)


def _train_run(cfg: TrainConfig, task, featurizer: Featurizer, learner: DDPGLearner, replay: UniformReplay,
               rng: np.random.Generator, extra: dict[str, Any], runlog: _RunLog) -> dict[str, Any]:
    """The offline and online phases with the logs open."""
    t0 = time.perf_counter()
    budget_s = cfg.online_minutes * 60

    def tick(phase: str, episode: int, rate: float = 0.0, level: int = 0,
             budget_left: float | None = None) -> None:
        runlog.event(TrainProgress(seed=cfg.seed, phase=phase, episode=episode, learner_steps=learner.steps,
                                   recent_success=rate, curriculum_level=level,
                                   elapsed_s=time.perf_counter() - t0, budget_left_s=budget_left,
                                   replay=len(replay)))

    runlog.event(Note(f"offline: {len(replay)} transitions from {replay.episodes} dataset episodes; "
                      f"{cfg.offline_steps} updates"))
    chunk = 500
    done_steps = 0
    while done_steps < cfg.offline_steps:
        n = min(chunk, cfg.offline_steps - done_steps)
        m = learner.run(replay, rng, n)
        done_steps += n
        runlog.metrics({"phase": "offline", "learner_steps": learner.steps, **m,
                        "wall_s": time.perf_counter() - t0})
        tick("offline", 0)
    learner.save(cfg.out, extra)

    env = InsertionEnv(task, cfg.modality, robot=cfg.robot, condition=cfg.condition, sensor_noise=cfg.sensor_noise)
    policy = ActorPolicy(learner.actor, featurizer, name="ddpgfd", noise=cfg.ddpg.exploration_noise)
    recent: collections.deque[bool] = collections.deque(maxlen=cfg.window)
    circle = task.motion if isinstance(task.motion, CircleMotion) else None
    curriculum = PerturbationCurriculum(task.epsilon, cfg.curriculum,
                                        socket=None if circle is None else (circle.socket_range, circle.socket_speed))
    online_dir = cfg.out / "online_logs"
    camera = CAMERA_NAME if featurizer.image else None
    t_online = time.perf_counter()
    episodes = successes = 0
    stop_reason = "online_episodes reached"
    stop = StopReason.EPISODES if cfg.online_episodes > 0 else StopReason.OFFLINE_ONLY
    # The actor has no exploration noise, so online episodes are on-policy evaluations: keep the weights
    # of the best full rolling window and ship those if the last window is worse (DDPG can oscillate).
    best_rate, best_state, best_at = -1.0, None, None
    for i in range(cfg.online_episodes):
        if time.perf_counter() - t_online > budget_s:
            stop_reason, stop = "online_minutes reached", StopReason.TIME
            break
        path = online_dir / episode_log_name(i) if cfg.log_online else None
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
        learner.actor.eval()
        level = curriculum.level
        r = run_episode(env, policy, seed=episode_seed(cfg.seed + 1_000_003, i), index=i, out_path=path,
                        policy_id=f"ddpgfd:{cfg.out.name}", keep=True, options=curriculum.options(),
                        extra_meta={"learner_steps": learner.steps, "phase": "online", "curriculum_level": level})
        learner.actor.train()
        assert r.episode is not None
        if not r.sim_fault:  # a faulted episode is never used as data (it stays in its log, flagged)
            add_episodes(replay, featurizer, [from_episode(r.episode, camera)])
        m = learner.run(replay, rng, int(round(r.steps * cfg.updates_per_step)))
        episodes += 1
        successes += int(r.success)
        at_final = curriculum.final
        promoted = curriculum.update(r.success)
        if at_final:
            recent.append(r.success)
        rate = sum(recent) / len(recent) if recent else 0.0
        runlog.metrics({"phase": "online", "episode": i, "success": r.success, "steps": r.steps,
                        "curriculum_level": level, "epsilon": list(curriculum.options()["epsilon"]),
                        "learner_steps": learner.steps, "recent_success": rate, "replay": len(replay),
                        **m, "wall_s": time.perf_counter() - t0}, flush=True)
        tick("online", i + 1, rate, level, max(0.0, budget_s - (time.perf_counter() - t_online)))
        if promoted:
            runlog.event(Note(f"curriculum: level {curriculum.level} (epsilon "
                              f"{[round(e, 5) for e in curriculum.options()['epsilon']]})"))
        if len(recent) == cfg.window and rate > best_rate:
            best_rate, best_at = rate, i
            best_state = {k: v.detach().clone() for k, v in learner.actor.state_dict().items()}
        if (i + 1) % cfg.checkpoint_every == 0:
            learner.save(cfg.out, extra)
        if len(recent) == cfg.window and rate >= cfg.target_success:
            stop_reason, stop = f"recent success {rate:.2f} >= {cfg.target_success}", StopReason.TARGET
            break
    final_rate = sum(recent) / len(recent) if recent else 0.0
    selected, selected_success = "last", final_rate
    if best_state is not None and best_rate > final_rate:
        selected_success = best_rate
        learner.actor.load_state_dict(best_state)
        selected = f"best window (episodes {best_at - cfg.window + 1}..{best_at}, success {best_rate:.2f})"
    summary = {"offline_steps": cfg.offline_steps, "online_episodes": episodes, "online_successes": successes,
               "learner_steps": learner.steps, "replay_size": len(replay),
               "replay_source_counts": dict(zip([s.label for s in schema.ActionSource],
                                                replay.source_counts.tolist())),
               "stop_reason": stop_reason, "stop": stop.value, "seed": cfg.seed,
               "final_window_success": final_rate, "selected_actor": selected,
               "selected_success": selected_success,
               "wall_s": time.perf_counter() - t0}
    extra["summary"] = summary
    learner.save(cfg.out, extra)
    write_model_card(cfg.out)
    runlog.event(TrainFinished(seed=cfg.seed, stop_reason=stop, online_episodes=episodes,
                               selected_success=selected_success))
    return summary
