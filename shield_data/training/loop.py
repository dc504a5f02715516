"""DDPGfD, the SHIELD way: offline on a LeRobot dataset, then online in sim, one uniform never-evicting replay.

Composition: ``DDPGLearner`` (learning) + ``UniformReplay`` seeded with the dataset's demonstrations as
the agent's own data + an online actor with no exploration noise whose every episode is logged to MCAP
and appended to the replay.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import pathlib
import shutil
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from shield_data import schema
from shield_data.datasets import load_dataset, load_replay
from shield_data.errors import ConfigError, DatasetError
from shield_data.sim_collect.collector import episode_log_name, episode_seed, run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.observation import CAMERA_NAME, get_modality
from shield_data.sim_collect.tasks import CircleMotion, apply_condition, get_task
from shield_data.training.actor_policy import ActorPolicy
from shield_data.training.curriculum import CurriculumConfig, PerturbationCurriculum
from shield_data.training.ddpg import DDPGConfig, DDPGLearner
from shield_data.training.features import Featurizer
from shield_data.training.replay import UniformReplay
from shield_data.training.vae import dataset_frames, load_vae


@dataclasses.dataclass
class TrainConfig:
    """``shield-data train``: DDPGfD offline on a dataset, then online in sim.

    Attributes:
        dataset: root directory of the LeRobot dataset with the demonstrations.
        out: run directory (checkpoints, config, online MCAP logs, training log); must not exist.
        repo_id: the dataset's repo id (default ``local/<dataset dir name>``).
        task: sim task for the online phase.
        modality: observation spec the networks see (``observation.MODALITIES``); None: the task's.
        condition: test condition of the online phase (``tasks.CONDITIONS``).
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
    checkpoint_every: int = 10
    torch_threads: int = 1
    ddpg: DDPGConfig = dataclasses.field(default_factory=DDPGConfig)
    curriculum: CurriculumConfig = dataclasses.field(default_factory=CurriculumConfig)

    def __post_init__(self) -> None:
        self.dataset, self.out = pathlib.Path(self.dataset), pathlib.Path(self.out)
        spec = apply_condition(get_task(self.task), self.condition)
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
        if self.updates_per_step < 0:
            raise ConfigError("updates_per_step", self.updates_per_step, "must be >= 0")

    def to_json(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["ddpg"]["hidden"] = list(self.ddpg.hidden)
        d["dataset"], d["out"] = str(self.dataset), str(self.out)
        d["vae"] = None if self.vae is None else str(self.vae)
        return d


def _episodes_from_replay(rt) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, np.ndarray, bool]]:
    """Split bulk replay tensors into per-episode arrays for n-step targets.

    Each item: (T+1 states, T+1 dataset frame indices, actions, rewards, terminated, sources, valid). A
    dataset has no frame of the final state, so its image is the last step's (only bootstrapping from a
    truncated episode's end reads it; a terminal end is never bootstrapped)."""
    ep = rt.episode_index.numpy()
    cuts = np.flatnonzero(np.diff(ep)) + 1
    bounds = np.split(np.arange(len(ep)), cuts)
    out = []
    obs, nxt = rt.obs.numpy(), rt.next_obs.numpy()
    for idx in bounds:
        if len(idx) == 0:
            continue
        states = np.concatenate([obs[idx], nxt[idx[-1:]]], axis=0)
        last = idx[-1]
        frames = np.concatenate([idx, idx[-1:]])
        out.append((states, frames, rt.action.numpy()[idx], rt.reward.numpy()[idx], bool(rt.terminated[last]),
                    rt.source.numpy()[idx], bool(rt.valid[last])))
    return out


def train(cfg: TrainConfig, *, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run DDPGfD; returns a summary and leaves ``cfg.out`` with actor/critic safetensors + config.json."""
    say = progress or (lambda s: None)
    if cfg.out.exists() and any(cfg.out.iterdir()):
        raise ConfigError("out", str(cfg.out), "exists already and is not empty, not overwriting")
    torch.set_num_threads(cfg.torch_threads)
    torch.set_flush_denormal(True)  # tiny weights under L2 decay otherwise turn into slow denormals
    warnings.filterwarnings("ignore", message="The value of the smallest subnormal")
    repo_id = cfg.repo_id or f"local/{cfg.dataset.name}"
    ds = load_dataset(repo_id, cfg.dataset)  # opened once: the replay columns, and the frames if any
    rt = load_replay(repo_id, cfg.dataset, dataset=ds)
    if rt.state_names and rt.state_names != schema.STATE_NAMES:
        raise DatasetError(cfg.dataset, f"observation.state names {rt.state_names} differ from {schema.STATE_NAMES}")
    task = get_task(cfg.task)
    if cfg.epsilon is not None:
        task = task.replace(epsilon=tuple(float(e) for e in cfg.epsilon))
    featurizer = Featurizer(cfg.modality, load_vae(cfg.vae) if cfg.vae is not None else None)
    frames = None
    if featurizer.image:
        say(f"vision: frozen beta-VAE features ({featurizer.latent}) of camera {cfg.camera!r}")
        frames = dataset_frames(cfg.dataset, cfg.camera, repo_id=repo_id, dataset=ds)
        if len(frames) != len(rt):
            raise DatasetError(cfg.dataset, f"camera {cfg.camera!r} has {len(frames)} frames for {len(rt)} steps")
    indices, scale = featurizer.indices, featurizer.scale
    action_dim = rt.action.shape[1]
    learner = DDPGLearner(cfg.ddpg, action_dim, indices, scale, seed=cfg.seed)
    replay = UniformReplay(featurizer.dim, action_dim, gamma=cfg.ddpg.gamma, n_step=cfg.ddpg.n_step)
    for states, fidx, actions, rewards, term, sources, valid in _episodes_from_replay(rt):
        rows = featurizer.rows(states, None if frames is None else frames[fidx])
        replay.add_episode(rows, actions, rewards, term, sources, bootstrap_last=valid)
    rng = np.random.default_rng([cfg.seed, 7])
    cfg.out.mkdir(parents=True, exist_ok=True)
    if cfg.vae is not None:  # the run carries its frozen encoder, so eval needs nothing else
        shutil.copytree(cfg.vae, cfg.out / "vae", ignore=shutil.ignore_patterns(".*"))
    extra = {"task": cfg.task, "condition": cfg.condition, "modality": cfg.modality, "obs_indices": indices,
             "obs_scale": scale, "obs_names": featurizer.names, "vae": "vae" if cfg.vae is not None else None,
             "action_names": rt.action_names or schema.ACTION_NAMES_XYZRZ, "state_names": schema.STATE_NAMES,
             "train": cfg.to_json()}
    log_path = cfg.out / "train_log.jsonl"
    log = open(log_path, "a")
    t0 = time.perf_counter()
    say(f"offline: {len(replay)} transitions from {replay.episodes} dataset episodes; {cfg.offline_steps} updates")
    chunk = 500
    done_steps = 0
    while done_steps < cfg.offline_steps:
        n = min(chunk, cfg.offline_steps - done_steps)
        m = learner.run(replay, rng, n)
        done_steps += n
        log.write(json.dumps({"phase": "offline", "learner_steps": learner.steps, **m,
                              "wall_s": time.perf_counter() - t0}) + "\n")
    learner.save(cfg.out, extra)

    env = InsertionEnv(task, cfg.modality, condition=cfg.condition)
    policy = ActorPolicy(learner.actor, featurizer, name="ddpgfd", noise=cfg.ddpg.exploration_noise)
    recent: collections.deque[bool] = collections.deque(maxlen=cfg.window)
    circle = task.motion if isinstance(task.motion, CircleMotion) else None
    curriculum = PerturbationCurriculum(task.epsilon, cfg.curriculum,
                                        socket=None if circle is None else (circle.socket_range, circle.socket_speed))
    online_dir = cfg.out / "online_logs"
    t_online = time.perf_counter()
    episodes = successes = 0
    stop_reason = "online_episodes reached"
    # The actor has no exploration noise, so online episodes are on-policy evaluations: keep the weights
    # of the best full rolling window and ship those if the last window is worse (DDPG can oscillate).
    best_rate, best_state, best_at = -1.0, None, None
    for i in range(cfg.online_episodes):
        if time.perf_counter() - t_online > cfg.online_minutes * 60:
            stop_reason = "online_minutes reached"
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
        ep = r.episode
        assert ep is not None
        if not r.sim_fault:  # a faulted episode is never used as data (it stays in its log, flagged)
            rows = featurizer.rows(ep.state(), ep.images.get(CAMERA_NAME) if featurizer.image else None)
            replay.add_episode(rows, ep.action, ep.reward, bool(ep.terminated[-1]), ep.source)
        m = learner.run(replay, rng, int(round(r.steps * cfg.updates_per_step)))
        episodes += 1
        successes += int(r.success)
        at_final = curriculum.final
        promoted = curriculum.update(r.success)
        if at_final:
            recent.append(r.success)
        rate = sum(recent) / len(recent) if recent else 0.0
        log.write(json.dumps({"phase": "online", "episode": i, "success": r.success, "steps": r.steps,
                              "curriculum_level": level, "epsilon": list(curriculum.options()["epsilon"]),
                              "learner_steps": learner.steps, "recent_success": rate, "replay": len(replay),
                              **m, "wall_s": time.perf_counter() - t0}) + "\n")
        log.flush()
        say(f"online ep {i}: {'ok ' if r.success else 'miss'} steps={r.steps:3d} level={level} recent={rate:.2f} "
            f"replay={len(replay)} q={m.get('q_mean', 0):.3f}")
        if promoted:
            say(f"curriculum: level {curriculum.level} (epsilon {[round(e, 5) for e in curriculum.options()['epsilon']]})")
        if len(recent) == cfg.window and rate > best_rate:
            best_rate, best_at = rate, i
            best_state = {k: v.detach().clone() for k, v in learner.actor.state_dict().items()}
        if (i + 1) % cfg.checkpoint_every == 0:
            learner.save(cfg.out, extra)
        if len(recent) == cfg.window and rate >= cfg.target_success:
            stop_reason = f"recent success {rate:.2f} >= {cfg.target_success}"
            break
    log.close()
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
               "stop_reason": stop_reason, "final_window_success": final_rate, "selected_actor": selected,
               "selected_success": selected_success,
               "wall_s": time.perf_counter() - t0}
    extra["summary"] = summary
    learner.save(cfg.out, extra)
    from shield_data.training.model_card import write_model_card

    write_model_card(cfg.out)
    return summary
