"""beta-VAE pretraining: learns (loss falls), round-trips through safetensors, reads dataset cameras."""

from __future__ import annotations

import numpy as np
import pytest

from shield_data.errors import DatasetError
from shield_data.training.data.vae import VAEConfig, load_vae, save_vae, train_vae


def _frames(n: int = 64) -> np.ndarray:
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:32, 0:32]
    out = np.zeros((n, 32, 32, 3), np.uint8)
    for i in range(n):  # a bright square at a random place: a low-dimensional image family
        cx, cy = rng.integers(4, 28, 2)
        out[i][(abs(xx - cx) < 4) & (abs(yy - cy) < 4)] = (230, 180, 40)
    return out


def test_vae_learns_and_round_trips(tmp_path):
    frames = _frames()
    model, hist = train_vae(frames, VAEConfig(latent=8, steps=30, batch_size=8))
    assert hist[-1]["recon"] < 0.7 * hist[0]["recon"]
    save_vae(model, tmp_path / "vae", VAEConfig(latent=8))
    again = load_vae(tmp_path / "vae")
    np.testing.assert_array_equal(model.features(frames[:4]), again.features(frames[:4]))
    assert again.features(frames[:4]).shape == (4, 8)
    assert sorted(p.name for p in (tmp_path / "vae").iterdir()) == ["vae.json", "vae.safetensors"]


def test_vae_rejects_bad_frames():
    with pytest.raises(DatasetError, match="uint8"):
        train_vae(np.zeros((4, 8, 8), np.float32), VAEConfig(steps=1))
