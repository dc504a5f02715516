"""The asymmetric critic (``--ddpg.asymmetric``): the sim's privileged goal reaches the critic and never the
actor; the goal read from an episode's meta is the env's own; a sync run on the realistic cell trains with it;
a dataset or task that cannot give the goal is refused, named."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from shield_data import schema
from shield_data.errors import ConfigError, DatasetError
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.observation import get_modality
from shield_data.training.agents.ddpg import DDPGConfig, DDPGLearner
from shield_data.training.agents.registry import make_learner
from shield_data.training.data.features import GOAL_NAMES, Featurizer, WrenchConditioning, goal_in_reset_frame
from shield_data.training.data.replay import UniformReplay


@pytest.mark.parametrize("robot", ["iiwa", "floating"])
def test_the_goal_from_the_meta_is_the_envs_privileged_hole(robot) -> None:
    """``goal_in_reset_frame`` of a logged meta is the hole the env itself reports (``info["hole_rel"]``, the
    mouth, one nominal height below the nominal TCP) and the socket's yaw in the reset frame."""
    env = InsertionEnv("nist-usb", robot=robot)
    seen = []
    for seed in range(4):
        _, info = env.reset(seed=seed)
        goal = goal_in_reset_frame(env.episode_meta())
        hole = info["hole_rel"] + np.array([0.0, 0.0, env.spec_task.nominal_height])
        np.testing.assert_allclose(goal[:3], hole, atol=1e-6)
        assert goal[3] == pytest.approx(info["hole_yaw_rel"], abs=1e-6)
        seen.append(goal)
    env.close()
    assert np.ptp(np.array(seen)[:, :2], axis=0).min() > 1e-4  # the goal differs from episode to episode
    assert np.ptp(np.array(seen)[:, 3]) > 1e-4


def test_a_meta_without_the_socket_pose_or_with_a_moving_socket_is_refused() -> None:
    with pytest.raises(DatasetError, match="meta.nominal_pose.*real robot"):
        goal_in_reset_frame({"reset_pose": [0.0] * 6}, "ds/meta/shield_episodes.jsonl episode 3")
    with pytest.raises(DatasetError, match="socket moves"):
        goal_in_reset_frame({"nominal_pose": [0.0] * 6, "reset_pose": [0.0] * 6, "socket_motion": "circle"})
    with pytest.raises(DatasetError, match="6 finite numbers"):
        goal_in_reset_frame({"nominal_pose": [0.0] * 5, "reset_pose": [0.0] * 6})


@pytest.mark.parametrize("wrench", [WrenchConditioning(), WrenchConditioning(tare=True, history=3)],
                         ids=["plain", "tared-history"])
def test_the_goal_columns_follow_the_actors_and_only_the_critic_selects_them(wrench) -> None:
    plain = Featurizer("pose-ft", wrench=wrench)
    f = Featurizer("pose-ft", wrench=wrench, privileged=True)
    assert f.indices == plain.indices and f.scale == plain.scale  # the actor's view is unchanged
    assert f.acting_dim == plain.dim and f.dim == plain.dim + len(GOAL_NAMES)
    assert f.critic_indices == plain.indices + list(range(plain.dim, f.dim))
    states = np.random.default_rng(0).normal(size=(5, 18)).astype(np.float32)
    goal = np.array([1e-3, -2e-3, 5e-3, 0.03], np.float32)
    rows = f.rows(states, goal=goal)
    np.testing.assert_array_equal(rows[:, :plain.dim], plain.rows(states))
    np.testing.assert_array_equal(rows[:, plain.dim:], np.tile(goal, (5, 1)))
    stream = f.stream()  # acting rows carry no goal
    assert all(stream.row(s).shape == (f.acting_dim,) for s in states)
    with pytest.raises(ValueError, match="goal"):
        f.rows(states)


@pytest.mark.parametrize("backend", ["torch", "jax"])
def test_the_critic_sees_the_goal_and_the_actor_never_does(backend) -> None:
    """The input split: the critic's Q changes with the goal columns, the actor's action does not; one update
    on a replay of privileged rows trains both; the JAX update is the torch one here too."""
    if backend == "jax":
        pytest.importorskip("shield_data.training.agents.ddpg_jax")
    f = Featurizer("pose-ft", privileged=True)
    cfg = DDPGConfig(hidden=(16, 16), batch_size=32, backend=backend, asymmetric=True, bc_weight=1.0)
    learner = make_learner(cfg, 4, f.indices, f.scale, seed=1, critic_indices=f.critic_indices,
                           critic_scale=f.critic_scale)
    assert learner.actor.encoder.dim == len(get_modality("pose-ft").indices())
    assert learner.critic.encoder.dim == learner.actor.encoder.dim + len(GOAL_NAMES)
    rng = np.random.default_rng(0)
    rows = f.rows(rng.normal(size=(40, 18)).astype(np.float32) * 0.01, goal=np.array([0.003, 0, 0.005, 0.02]))
    moved = rows.copy()
    moved[:, f.acting_dim:] += np.array([0.004, -0.004, 0.0, -0.03], np.float32)
    a = torch.from_numpy(rng.uniform(-1, 1, size=(40, 4)).astype(np.float32))
    with torch.no_grad():
        assert torch.equal(learner.actor(torch.from_numpy(rows)), learner.actor(torch.from_numpy(moved)))
        assert torch.equal(learner.actor(torch.from_numpy(rows)), learner.actor(torch.from_numpy(rows[:, :f.acting_dim])))
        assert not torch.allclose(learner.critic(torch.from_numpy(rows), a), learner.critic(torch.from_numpy(moved), a))
    replay = UniformReplay(f.dim, 4, gamma=0.99, n_step=3)
    replay.add_episode(rows[:21], a[:20].numpy(), np.r_[np.zeros(19), 1.0].astype(np.float32), True,
                       np.zeros(20, np.int64))
    before = {k: v.clone() for k, v in learner.critic.state_dict().items()}
    learner.run(replay, 3)
    assert not torch.equal(before["net.0.weight"], learner.critic.state_dict()["net.0.weight"])
    if backend == "jax":
        ref = DDPGLearner(cfg, 4, f.indices, f.scale, seed=1, critic_indices=f.critic_indices,
                          critic_scale=f.critic_scale)
        ref.run(replay, 3)
        for k, v in ref.critic.state_dict().items():
            np.testing.assert_allclose(learner.critic.state_dict()[k], v, atol=1e-4, err_msg=k)


def test_only_ddpgfd_has_an_asymmetric_critic() -> None:
    from shield_data.training.agents.sac import SACConfig

    f = Featurizer("pose-ft", privileged=True)
    with pytest.raises(ConfigError, match="asymmetric"):
        make_learner(SACConfig(), 4, f.indices, f.scale, seed=0, critic_indices=f.critic_indices,
                     critic_scale=f.critic_scale)


def _cfg(dataset, out, **kw):
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig

    return TrainConfig(dataset=dataset, out=out, seed=0,
                       ddpg=DDPGConfig(hidden=(32, 32), batch_size=32, asymmetric=True),
                       system=SystemConfig(sync=True), validation=ValidationConfig(validation_episodes=0),
                       budget=BudgetConfig(offline_steps=10, online_episodes=2), **kw)


def test_a_sync_run_on_the_realistic_cell_trains_an_asymmetric_critic_and_ships_a_plain_actor(dataset, tmp_path) -> None:
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.acting.policy import resolve_policy
    from shield_data.training.train import train

    cfg = _cfg(dataset.root, tmp_path / "run")
    assert cfg.robot == "iiwa" and cfg.sensor_noise
    s = train(cfg)
    assert s["online_episodes"] == 2
    rec = json.loads((tmp_path / "run" / "config.json").read_text())
    assert rec["ddpg"]["asymmetric"] and rec["critic_privileged"] == GOAL_NAMES
    from safetensors.torch import load_file

    critic = load_file(str(tmp_path / "run" / "critic.safetensors"))
    actor = load_file(str(tmp_path / "run" / "actor.safetensors"))
    assert critic["encoder.indices"].numel() == actor["encoder.indices"].numel() + len(GOAL_NAMES)
    policy, _ = resolve_policy(str(tmp_path / "run"), get_task("nist-usb"))  # the shipped actor acts on robot rows
    act, _ = policy.act(None, {"state": np.zeros(18, np.float32)})
    assert act.shape == (4,)


def test_a_dataset_without_the_sim_socket_pose_is_refused_before_training(dataset, tmp_path) -> None:
    from shield_data.training.train import train

    root = tmp_path / "real"
    shutil.copytree(dataset.root, root)
    side = root / schema.SHIELD_EPISODES_FILE
    rows = [json.loads(line) for line in side.read_text().splitlines() if line.strip()]
    for r in rows:
        r["meta"].pop("nominal_pose", None)
    side.write_text("".join(json.dumps(r) + "\n" for r in rows))
    with pytest.raises(DatasetError, match="nominal_pose"):
        train(_cfg(root, tmp_path / "run"))
    assert not (tmp_path / "run").exists()
    with pytest.raises(ConfigError, match="moves its socket"):
        train(_cfg(dataset.root, tmp_path / "run2", condition="moving"))
