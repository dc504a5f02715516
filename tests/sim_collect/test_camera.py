"""The wrist camera: observation specs by modality, offscreen rendering settings, and frames in the logs."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium
import numpy as np
import pytest

from shield_data import schema
from shield_data.logs import EpisodeReader, read_episode
from shield_data.schema import TOPIC_WRIST_IMAGE
from shield_data.sim_collect.collector import run_episode
from shield_data.sim_collect.env import InsertionEnv
from shield_data.sim_collect.observation import MODALITIES, tcp_frame_twist
from shield_data.sim_collect.policies import make_scripted_policy

MOVE = np.array([0.4, -0.3, -0.6, 0.5], np.float32)


def test_modalities() -> None:
    assert list(MODALITIES) == ["pose", "pose-ft", "pose-ft-vision", "vision-ft"]
    assert MODALITIES["pose"].state_names() == schema.POSE_NAMES + schema.VEL_NAMES
    assert MODALITIES["pose-ft"].indices() == list(range(len(schema.STATE_NAMES)))
    assert not MODALITIES["pose"].image and not MODALITIES["pose-ft"].image
    assert MODALITIES["pose-ft-vision"].image and MODALITIES["vision-ft"].image
    assert not any(n.startswith("rel_") for n in MODALITIES["vision-ft"].state_names())


def test_image_modality_observes_a_dict() -> None:
    env = InsertionEnv("nist-usb", "pose-ft-vision")
    flat = InsertionEnv("nist-usb", "pose-ft")
    assert isinstance(env.observation_space, gymnasium.spaces.Dict)
    assert env.observation_space["image"] == gymnasium.spaces.Box(0, 255, (64, 64, 3), np.uint8)
    obs, info = env.reset(seed=3)
    fobs, _ = flat.reset(seed=3)
    frames = [obs["image"]]
    for _ in range(6):
        obs, *_, info = env.step(MOVE)
        fobs, *_ = flat.step(MOVE)
        frames.append(obs["image"])
    assert env.observation_space.contains(obs)
    np.testing.assert_array_equal(obs["state"], fobs)  # the camera changes nothing else
    assert info["image"] is obs["image"] and obs["image"].dtype == np.uint8
    assert np.abs(frames[-1].astype(int) - frames[0].astype(int)).mean() > 1.0  # the view moves with the plug
    assert frames[0].std() > 5.0  # not a blank frame
    env.close()


def test_vision_ft_state_is_the_tcp_frame_twist_and_wrench() -> None:
    env = InsertionEnv("nist-usb", "vision-ft")
    env.reset(seed=0)
    for _ in range(8):
        obs, *_, info = env.step(MOVE)
    s = info["state"]
    np.testing.assert_allclose(obs["state"][:6], tcp_frame_twist(s[:6], s[6:12]), rtol=1e-5, atol=1e-7)
    np.testing.assert_array_equal(obs["state"][6:], s[12:18].astype(np.float32))
    assert abs(s[5]) > 1e-3  # the plug has turned, so the TCP and reset frames differ


def test_camera_is_configurable_and_optional() -> None:
    env = InsertionEnv("nist-dsub", "pose-ft-vision", image_size=(32, 48))
    obs, _ = env.reset(seed=0)
    assert obs["image"].shape == (32, 48, 3)
    logged = InsertionEnv("nist-usb", "pose-ft", camera=True)
    obs, info = logged.reset(seed=0)
    assert obs.shape == (18,) and info["image"].shape == (64, 64, 3)
    _, info = InsertionEnv("nist-usb").reset(seed=0)
    assert "image" not in info
    with pytest.raises(ValueError, match="camera"):
        InsertionEnv("nist-usb", "vision-ft", camera=False)


def test_render_settings_are_the_fast_ones() -> None:
    env = InsertionEnv("nist-waterproof", "pose-ft-vision", render_mode="rgb_array")
    env.reset(seed=0)
    m = env.physics.model
    assert m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0
    assert not m.light_castshadow.any()
    assert env.render() is not None and env.render().shape == (64, 64, 3)
    assert os.environ["MUJOCO_GL"] in ("egl", "osmesa")


def test_egl_is_the_default_backend() -> None:
    code = ("import os; import shield_data.sim_collect as s; from shield_data.sim_collect.env import InsertionEnv;"
            "e = InsertionEnv('nist-usb', 'pose-ft-vision'); o, _ = e.reset(seed=0); e.close();"
            "print(os.environ['MUJOCO_GL'], o['image'].shape)")
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[0] == "egl"


def test_collector_logs_camera_frames(tmp_path) -> None:
    env = InsertionEnv("nist-usb", "pose-ft-vision")
    res = run_episode(env, make_scripted_policy("scripted", env.spec_task), seed=1, out_path=tmp_path / "e.mcap",
                      keep=True)
    kept = res.episode.images["wrist"]
    assert kept.shape == (res.steps + 1, 64, 64, 3)
    reader = EpisodeReader(tmp_path / "e.mcap")
    assert reader.topics[TOPIC_WRIST_IMAGE] == "sensor_msgs/msg/CompressedImage"
    ep = read_episode(tmp_path / "e.mcap")
    np.testing.assert_array_equal(ep.images["wrist"], kept)  # lossless
    assert ep.meta["camera"] == {"name": "wrist", "height": 64, "width": 64, "fovy_deg": 60.0}
    assert ep.meta["modality"] == "pose-ft-vision"
