"""Network input rows: the dataset rows and the online actor's rows agree; image modalities carry frozen
beta-VAE features of the wrist frame; vision training runs from a real dataset to an evaluated actor."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from shield_data import schema
from shield_data.errors import ConfigError, PolicyError
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.observation import CAMERA_NAME, get_modality
from shield_data.sim_collect.policies import make_scripted_policy
from shield_data.training.acting.policy import ActorPolicy, policy_modality, resolve_policy
from shield_data.training.agents.networks import Actor, ObsEncoder
from shield_data.training.data.features import Featurizer
from shield_data.training.data.vae import BetaVAE


@pytest.fixture(scope="module")
def vae() -> BetaVAE:
    torch.manual_seed(0)
    return BetaVAE(latent=6).eval()


@pytest.fixture(scope="module")
def vision_episode():
    """A scripted hdmi-moving episode (vision-ft: camera on), kept in memory."""
    env = InsertionEnv("hdmi-moving")
    r = run_episode(env, make_scripted_policy("scripted", env.spec_task), seed=3, index=0, keep=True)
    env.close()
    return r.episode


def test_non_image_rows_are_the_state(vision_episode) -> None:
    f = Featurizer("pose-ft")
    states = vision_episode.state()
    np.testing.assert_array_equal(f.rows(states), states)
    assert f.indices == get_modality("pose-ft").indices() and f.dim == 18 and f.latent == 0
    with pytest.raises(ConfigError, match="observes no image"):
        Featurizer("pose-ft", BetaVAE(4))


def test_image_modality_needs_a_vae() -> None:
    with pytest.raises(ConfigError, match="pretrain-vae"):
        Featurizer("vision-ft")


def test_vision_ft_row_is_tcp_twist_wrench_and_features(vision_episode, vae) -> None:
    ep = vision_episode
    f = Featurizer("vision-ft", vae)
    frames = ep.images[CAMERA_NAME]
    rows = f.rows(ep.state(), frames)
    assert rows.shape == (ep.num_steps + 1, 24 + 6) and f.dim == 30
    np.testing.assert_allclose(rows[:, 24:], vae.features(frames), rtol=1e-5, atol=1e-6)
    # the encoder sees the TCP-frame twist, the wrench and the features, never the pose
    picked = [f.names[i] for i in f.indices]
    assert picked[:6] == [f"tcp_vel_{a}" for a in ("x", "y", "z", "rx", "ry", "rz")]
    assert picked[6:12] == schema.STATE_NAMES[12:18] and picked[12:] == [f"vae_{i}" for i in range(6)]
    assert not any(n.startswith(("pos_", "rot_")) for n in picked)
    # the env's own vision-ft state is what the encoder's first 12 inputs are
    env = InsertionEnv("hdmi-moving")
    obs, info = env.reset(seed=3)
    row = f.stream().row(info["state"], info["image"])
    np.testing.assert_allclose(row[f.indices[:12]], obs["state"], atol=1e-6)
    env.close()
    with pytest.raises(ValueError, match="one wrist frame per state"):
        f.rows(ep.state(), frames[:-1])


class _Recording(Featurizer):
    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)
        self.seen: list[np.ndarray] = []

    def stream(self):
        """The actor's rows, recorded as it builds them."""
        inner, seen = super().stream(), self.seen

        class _Seen:
            def row(self, state, image=None, *, reset_pose=None):
                out = inner.row(state, image, reset_pose=reset_pose)
                seen.append(out)
                return out

        return _Seen()


def test_actor_rows_online_equal_the_rows_rebuilt_from_its_episode(vae) -> None:
    """What the actor saw while acting is what the replay stores for that episode (no train/act skew)."""
    f = _Recording("pose-ft-vision", vae)
    torch.manual_seed(0)
    actor = Actor(ObsEncoder(f.indices, f.scale), 4, (16,))
    pol = ActorPolicy(actor, f)
    assert policy_modality(pol) == "pose-ft-vision"
    env = InsertionEnv("nist-usb", "pose-ft-vision")
    r = run_episode(env, pol, seed=5, index=0, keep=True)
    env.close()
    rebuilt = f.rows(r.episode.state(), r.episode.images[CAMERA_NAME])
    np.testing.assert_allclose(np.stack(f.seen), rebuilt[:-1], rtol=1e-5, atol=1e-5)


def test_actor_without_a_camera_frame_is_refused(vae) -> None:
    f = Featurizer("vision-ft", vae)
    pol = ActorPolicy(Actor(ObsEncoder(f.indices, f.scale), 4, (8,)), f, name="v")
    with pytest.raises(PolicyError, match="wrist camera"):
        pol.act(None, {"state": np.zeros(18)})


@pytest.fixture(scope="module")
def vision_dataset(tmp_path_factory):
    """Three hdmi-moving demonstrations with the wrist camera as a LeRobot dataset, and a tiny VAE on it."""
    from shield_data.converters import convert_logs
    from shield_data.sim_collect.collector import collect
    from shield_data.training.data.vae import VAEConfig, dataset_frames, save_vae, train_vae

    base = tmp_path_factory.mktemp("vision")
    env = InsertionEnv("hdmi-moving")
    collect(env, make_scripted_policy("scripted", env.spec_task), episodes=3, seed=0, out_dir=base / "logs",
            policy_id="scripted")
    root = base / "hdmi"
    convert_logs(base / "logs", repo_id="local/hdmi", root=root)
    frames = dataset_frames(root, CAMERA_NAME)
    cfg = VAEConfig(latent=4, steps=5, batch_size=8)
    model, _ = train_vae(frames, cfg)
    save_vae(model, base / "vae", cfg)
    return root, base / "vae", frames


def test_vision_training_runs_and_its_run_evaluates(tmp_path, vision_dataset) -> None:
    from shield_data.logs import list_episode_logs, read_episode
    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.agents.ddpg import DDPGConfig
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
    from shield_data.training.data.vae import load_vae
    from shield_data.training.evaluate import evaluate_policy
    from shield_data.training.train import train

    root, vae_dir, frames = vision_dataset
    with pytest.raises(ConfigError, match="--vae"):
        TrainConfig(dataset=root, out=tmp_path / "x", task="hdmi-moving", system=SystemConfig(sync=True),
                    validation=ValidationConfig(validation_episodes=0))
    out = tmp_path / "run"
    summary = train(TrainConfig(dataset=root, repo_id="local/hdmi", out=out, task="hdmi-moving", vae=vae_dir,
                                corrector="none", ddpg=DDPGConfig(hidden=(16,), batch_size=8), system=SystemConfig(sync=True),
                                validation=ValidationConfig(validation_episodes=0, window=1),
                                budget=BudgetConfig(offline_steps=5, online_episodes=1)))
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["modality"] == "vision-ft" and cfg["vae"] == "vae" and len(cfg["obs_indices"]) == 12 + 4
    assert summary["replay_size"] == len(frames) + summary["replay_source_counts"]["agent"]
    # the run carries a copy of the frozen encoder, byte for byte
    assert (out / "vae" / "vae.safetensors").read_bytes() == (vae_dir / "vae.safetensors").read_bytes()
    # the online episode was logged with its frames (the replay rows were built from them)
    ep = read_episode(list_episode_logs(out / "online_logs")[0])
    assert ep.images[CAMERA_NAME].shape[0] == ep.num_steps + 1
    policy, pid = resolve_policy(str(out), get_task("hdmi-moving"))
    assert policy_modality(policy) == "vision-ft"
    np.testing.assert_array_equal(policy.featurizer.vae.features(frames[:3]), load_vae(vae_dir).features(frames[:3]))
    res = evaluate_policy(InsertionEnv("hdmi-moving", policy_modality(policy)), policy, episodes=1, seed=0,
                          policy_id=pid)
    assert res["episodes"] == 1


def test_a_run_missing_its_vae_is_a_policy_error(tmp_path, vision_dataset) -> None:
    import shutil

    from shield_data.sim_collect.tasks import get_task
    from shield_data.training.agents.ddpg import DDPGConfig
    from shield_data.training.config import BudgetConfig, SystemConfig, TrainConfig, ValidationConfig
    from shield_data.training.train import train

    root, vae_dir, _ = vision_dataset
    out = tmp_path / "run"
    train(TrainConfig(dataset=root, repo_id="local/hdmi", out=out, task="hdmi-moving", vae=vae_dir,
                      ddpg=DDPGConfig(hidden=(8,), batch_size=4), system=SystemConfig(sync=True),
                      validation=ValidationConfig(validation_episodes=0),
                      budget=BudgetConfig(offline_steps=1, online_episodes=0)))
    shutil.rmtree(out / "vae")
    with pytest.raises(PolicyError, match="VAE"):
        resolve_policy(str(out), get_task("hdmi-moving"))


@pytest.mark.parametrize("condition", ["perturbation", "rot45"])
def test_base_frame_rows_are_the_logged_base_frame_pose(condition) -> None:
    """``frame="base"`` (the relative-coordinates-off ablation) rebuilds, from the relative state row and the
    episode's reset pose, the TCP pose the log records in the base frame (at the 45° location too, where the
    reset frame is turned); the twist keeps its length and the wrench stays as it is."""
    from shield_data import geometry
    from shield_data.sim_collect.tasks import get_task

    env = InsertionEnv("nist-usb", "pose-ft", condition=condition, sensor_noise=False)
    ep = run_episode(env, make_scripted_policy("spiral", get_task("nist-usb")), seed=3, index=0, keep=True).episode
    env.close()
    origin = (0.01, -0.02, 0.005, 0.3)
    f = Featurizer("pose-ft", frame="base", origin=origin)
    rows, states = f.rows(ep.state(), reset_pose=ep.meta["reset_pose"]), ep.state()
    pose_abs = np.asarray(ep.pose_abs, np.float64)
    want = (pose_abs[:, :3] - origin[:3]) @ geometry.rotz(origin[3])
    np.testing.assert_allclose(rows[:, :3], want, atol=2e-6)
    q = geometry.quat_mul(np.array(geometry.yaw_quat(-origin[3])), pose_abs[:, 3:7])
    np.testing.assert_allclose(rows[:, 3:6], geometry.quat_to_rotvec(q), atol=2e-5)
    for part in (slice(6, 9), slice(9, 12)):
        np.testing.assert_allclose(np.linalg.norm(rows[:, part], axis=1), np.linalg.norm(states[:, part], axis=1),
                                   rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(rows[:, 12:], states[:, 12:])
    assert np.abs(rows[:, :3] - states[:, :3]).max() > 1e-3  # not the relative pose


def test_the_actor_observes_the_base_frame_it_was_trained_in() -> None:
    """An actor of a base-frame run gets the reset pose from ``run_episode`` and sees rows equal to those the
    replay builds from its logged episode."""
    f = _Recording("pose-ft", frame="base", origin=(0.0, 0.0, 0.005, 0.0))
    torch.manual_seed(0)
    pol = ActorPolicy(Actor(ObsEncoder(f.indices, f.scale), 4, (16,)), f)
    env = InsertionEnv("nist-usb", "pose-ft", sensor_noise=False)
    r = run_episode(env, pol, seed=5, index=0, keep=True)
    env.close()
    from shield_data.training.data.episodes import from_episode

    e = from_episode(r.episode)
    np.testing.assert_array_equal(np.stack(f.seen), f.rows(e.states, reset_pose=e.reset_pose)[:-1])


def test_base_frame_needs_its_origin_and_the_reset_pose() -> None:
    with pytest.raises(ConfigError, match="^obs_frame="):
        Featurizer("pose-ft", frame="absolute")
    with pytest.raises(ConfigError, match="^obs_origin="):
        Featurizer("pose-ft", frame="base")
    with pytest.raises(ConfigError, match="^obs_origin="):
        Featurizer("pose-ft", origin=(0.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="reset pose"):
        Featurizer("pose-ft", frame="base", origin=(0.0, 0.0, 0.0, 0.0)).rows(np.zeros((2, 18)))


# ------------------------------------------------------------------------------------- wrench conditioning
@pytest.fixture(scope="module")
def noisy_episode():
    """A spiral episode on the realistic cell (iiwa, datasheet sensor noise with its per-episode bias)."""
    env = InsertionEnv("nist-usb", "pose-ft", robot="iiwa", sensor_noise=True)
    r = run_episode(env, make_scripted_policy("spiral", env.spec_task), seed=11, index=0, keep=True)
    env.close()
    return r.episode


def test_the_tare_removes_the_wrench_at_reset(noisy_episode) -> None:
    from shield_data.training.data.features import WrenchConditioning

    states = noisy_episode.state()
    raw = states[:, 12:18]
    assert np.abs(raw[0]).max() > 0.01  # the sensor's bias (and the plug's weight) at reset
    rows = Featurizer("pose-ft", wrench=WrenchConditioning(tare=True)).rows(states)
    np.testing.assert_array_equal(rows[0, 12:18], 0.0)
    np.testing.assert_allclose(rows[:, 12:18], raw - raw[0], atol=1e-6)
    np.testing.assert_array_equal(rows[:, :12], states[:, :12])  # the pose and twist untouched


def test_the_ema_low_passes_the_wrench(noisy_episode) -> None:
    from shield_data.training.data.features import WrenchConditioning

    states = noisy_episode.state()
    raw = states[:, 12:18].astype(np.float64)
    rows = Featurizer("pose-ft", wrench=WrenchConditioning(ema=0.7)).rows(states)
    want = np.empty_like(raw)
    want[0] = raw[0]
    for t in range(1, len(raw)):
        want[t] = 0.7 * want[t - 1] + 0.3 * raw[t]
    np.testing.assert_allclose(rows[:, 12:18], want, atol=1e-4)
    jitter = lambda w: np.abs(np.diff(w, axis=0)).mean()  # noqa: E731 - step-to-step change
    assert jitter(rows[:, 12:18]) < 0.7 * jitter(raw)  # off, the ratio is 1


def test_the_history_appends_the_frames_before(noisy_episode) -> None:
    from shield_data.training.data.features import WrenchConditioning

    states = noisy_episode.state()
    f = Featurizer("pose-ft", wrench=WrenchConditioning(tare=True, history=3))
    rows = f.rows(states)
    assert rows.shape == (len(states), 18 + 12) and f.dim == 30 and len(f.indices) == len(f.scale) == 30
    assert f.indices[-12:] == list(range(18, 30)) and f.names[18:24] == [f"{n}_prev1" for n in schema.STATE_NAMES[12:18]]
    w = rows[:, 12:18]
    np.testing.assert_array_equal(rows[5, 18:24], w[4])  # the newest frame before first
    np.testing.assert_array_equal(rows[5, 24:30], w[3])
    np.testing.assert_array_equal(rows[0, 18:30], np.concatenate([w[0], w[0]]))  # the first frame repeated
    np.testing.assert_array_equal(rows[1, 18:30], np.concatenate([w[0], w[0]]))


def test_the_actor_sees_online_the_conditioned_rows_the_replay_rebuilds() -> None:
    """Tare, EMA and history are causal: the rows the actor saw step by step are those rebuilt from its log."""
    from shield_data.training.data.features import WrenchConditioning

    f = _Recording("pose-ft", wrench=WrenchConditioning(tare=True, ema=0.5, history=3))
    torch.manual_seed(0)
    pol = ActorPolicy(Actor(ObsEncoder(f.indices, f.scale), 4, (16,)), f)
    env = InsertionEnv("nist-usb", "pose-ft", robot="iiwa", sensor_noise=True)
    seen = []
    for seed in (5, 6):  # a second episode starts its own tare, EMA and history
        f.seen.clear()
        r = run_episode(env, pol, seed=seed, index=0, keep=True)
        rebuilt = f.rows(r.episode.state())
        np.testing.assert_array_equal(np.stack(f.seen), rebuilt[:-1])
        seen.append(np.stack(f.seen))
    env.close()
    np.testing.assert_array_equal(seen[1][0, 12:18], 0.0)


def test_a_modality_without_the_wrench_refuses_its_conditioning() -> None:
    from shield_data.training.data.features import WrenchConditioning

    with pytest.raises(ConfigError, match="observes no wrench"):
        Featurizer("pose", wrench=WrenchConditioning(tare=True))
    for bad in ({"ema": 1.0}, {"ema": -0.1}, {"history": 0}, {"history": 9}):
        with pytest.raises(ConfigError, match=f"wrench.{next(iter(bad))}"):
            WrenchConditioning(**bad)
    assert Featurizer("pose-ft").dim == 18 and not WrenchConditioning().on
