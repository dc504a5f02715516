"""beta-VAE pretraining of wrist-camera features (paper Sec. IV-B): a conv encoder whose frozen latent mean
becomes part of the observation of vision modalities.

Objective: E_q[log p(x|z)] - beta * KL(q(z|x) || N(0, I)), with a Gaussian decoder (MSE) on 64x64 RGB.
Images of any size are resized to 64x64. Checkpoints are safetensors + JSON.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import nn
from torch.nn import functional as F

from shield_data.errors import ConfigError, DatasetError
from shield_data.files import atomic_path
from shield_data.progress import ProgressSink, StageAdvanced, StageFinished, StageStarted, emit

SIZE = 64


@dataclasses.dataclass
class VAEConfig:
    """beta-VAE hyper-parameters and budget.

    Attributes:
        latent: latent dimension (the feature size appended to the observation).
        beta: weight of the KL term.
        steps: gradient steps.
        batch_size: minibatch size.
        lr: Adam learning rate.
        seed: seeds initialisation and minibatches.
    """

    latent: int = 32
    beta: float = 4.0
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.latent < 1 or self.steps < 0 or self.batch_size < 1 or self.beta < 0:
            raise ConfigError("vae", dataclasses.asdict(self), "latent, batch_size >= 1; steps, beta >= 0")


class BetaVAE(nn.Module):
    """Conv encoder 64 -> 4x4x64 -> (mu, logvar); mirrored transposed-conv decoder."""

    def __init__(self, latent: int = 32) -> None:
        super().__init__()
        ch = [3, 32, 32, 64, 64]
        enc: list[nn.Module] = []
        for a, b in zip(ch[:-1], ch[1:]):
            enc += [nn.Conv2d(a, b, 4, stride=2, padding=1), nn.ReLU()]
        self.encoder = nn.Sequential(*enc, nn.Flatten())
        self.mu = nn.Linear(64 * 4 * 4, latent)
        self.logvar = nn.Linear(64 * 4 * 4, latent)
        self.expand = nn.Linear(latent, 64 * 4 * 4)
        dec: list[nn.Module] = []
        rch = ch[::-1]
        for i, (a, b) in enumerate(zip(rch[:-1], rch[1:])):
            dec.append(nn.ConvTranspose2d(a, b, 4, stride=2, padding=1))
            if i < len(rch) - 2:
                dec.append(nn.ReLU())
        self.decoder = nn.Sequential(*dec)
        self.latent = latent

    @staticmethod
    def prepare(images: torch.Tensor) -> torch.Tensor:
        """uint8 (N, H, W, 3) -> float (N, 3, 64, 64) in [0, 1]."""
        x = images.permute(0, 3, 1, 2).float() / 255.0
        if x.shape[-2:] != (SIZE, SIZE):
            x = F.interpolate(x, size=(SIZE, SIZE), mode="bilinear", align_corners=False)
        return x

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.encoder(x)
        return self.mu(h), self.logvar(h).clamp(-10, 10)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.decoder(self.expand(z).view(-1, 64, 4, 4)))

    def loss(self, x: torch.Tensor, beta: float, gen: torch.Generator) -> tuple[torch.Tensor, dict[str, float]]:
        mu, logvar = self.encode(x)
        z = mu + torch.randn(mu.shape, generator=gen) * torch.exp(0.5 * logvar)
        recon = self.decode(z)
        rec = F.mse_loss(recon, x, reduction="none").sum(dim=(1, 2, 3)).mean()
        kl = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp()).sum(dim=1)).mean()
        total = rec + beta * kl
        return total, {"loss": float(total.detach()), "recon": float(rec.detach()), "kl": float(kl.detach())}

    @torch.no_grad()
    def features(self, images: np.ndarray) -> np.ndarray:
        """Frozen features: the latent mean of uint8 (N, H, W, 3) images, float32 (N, latent)."""
        x = self.prepare(torch.from_numpy(np.ascontiguousarray(images)))
        return self.encode(x)[0].numpy().astype(np.float32)


def train_vae(images: np.ndarray, cfg: VAEConfig, *,
              progress: ProgressSink | None = None) -> tuple[BetaVAE, list[dict]]:
    """Fit a beta-VAE to uint8 (N, H, W, 3) frames; returns the model and a loss history.

    ``progress`` gets the ``beta-VAE`` stage's events (every 100 steps)."""
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise DatasetError("images", f"expected uint8 (N, H, W, 3) frames, got {images.dtype} {images.shape}")
    torch.manual_seed(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    model = BetaVAE(cfg.latent)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    data = torch.from_numpy(images)
    history = []
    t0 = time.perf_counter()
    emit(progress, StageStarted("beta-VAE", total=cfg.steps, unit="step"))
    for step in range(cfg.steps):
        idx = torch.from_numpy(rng.integers(0, len(images), size=cfg.batch_size))
        loss, m = model.loss(BetaVAE.prepare(data[idx]), cfg.beta, gen)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % 100 == 0 or step == cfg.steps - 1:
            history.append({"step": step, **m, "wall_s": time.perf_counter() - t0})
            emit(progress, StageAdvanced("beta-VAE", done=step + 1, total=cfg.steps))
    emit(progress, StageFinished("beta-VAE"))
    model.eval()
    return model, history


def save_vae(model: BetaVAE, out: pathlib.Path, cfg: VAEConfig, extra: dict | None = None) -> None:
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "vae.safetensors") as tmp:
        save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp), metadata={"format": "pt"})
    (out / "vae.json").write_text(json.dumps({"vae": dataclasses.asdict(cfg), **(extra or {})}, indent=1))


def load_vae(path: pathlib.Path) -> BetaVAE:
    """A pretrained encoder from a VAE directory (vae.safetensors + vae.json)."""
    from shield_data.errors import PolicyError

    path = pathlib.Path(path)
    try:
        cfg = json.loads((path / "vae.json").read_text())["vae"]
        model = BetaVAE(int(cfg["latent"]))
        model.load_state_dict(load_file(str(path / "vae.safetensors")))
    except (OSError, KeyError, ValueError, RuntimeError) as exc:
        raise PolicyError(path, f"not a VAE directory (vae.json + vae.safetensors): {exc}") from exc
    model.eval()
    return model


def dataset_frames(root: pathlib.Path, camera: str, repo_id: str | None = None,
                   max_frames: int | None = None, *, dataset=None) -> np.ndarray:
    """All frames of one camera of a LeRobot dataset, uint8 (N, H, W, 3).

    Lossless image features are decoded from the Arrow column in bulk; video features through the
    dataset (pyav backend). Pass an already open ``LeRobotDataset`` as ``dataset`` to skip opening it."""
    from shield_data.datasets.format import image_key, load_dataset, table_of

    ds = dataset if dataset is not None else load_dataset(repo_id or f"local/{pathlib.Path(root).name}", root)
    key = image_key(camera)
    if key not in ds.meta.features:
        cams = [k for k in ds.meta.features if k.startswith(image_key(""))]
        raise DatasetError(root, f"no camera {camera!r} (feature {key}); the dataset has {cams or 'no cameras'}")
    n = len(ds) if max_frames is None else min(len(ds), max_frames)
    idx = np.linspace(0, len(ds) - 1, n).astype(int) if max_frames else np.arange(n)
    frames = np.empty((n, *ds.meta.features[key]["shape"]), np.uint8)
    if ds.meta.features[key]["dtype"] == "image":
        import io

        from PIL import Image

        col = table_of(ds).column(key).combine_chunks()
        raw = col.field("bytes").to_pylist() if hasattr(col, "field") else None
        if raw is not None:
            for j, i in enumerate(idx):
                frames[j] = np.asarray(Image.open(io.BytesIO(raw[i])).convert("RGB"))
            return frames
    for j, i in enumerate(idx):  # video: decode through lerobot (pyav)
        frames[j] = (ds[int(i)][key].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    return frames
