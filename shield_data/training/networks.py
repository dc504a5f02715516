"""Actor and critic MLPs with the observation spec (indices + fixed scales) baked in as buffers."""

from __future__ import annotations

import torch
from torch import nn


def mlp(sizes: list[int], out_act: nn.Module | None = None) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    if out_act is not None:
        layers.append(out_act)
    return nn.Sequential(*layers)


class ObsEncoder(nn.Module):
    """Selects a modality's components of ``observation.state`` and scales them to O(1)."""

    def __init__(self, indices: list[int], scale: list[float]) -> None:
        super().__init__()
        self.register_buffer("indices", torch.tensor(indices, dtype=torch.long))
        self.register_buffer("inv_scale", 1.0 / torch.tensor(scale, dtype=torch.float32))

    @property
    def dim(self) -> int:
        return int(self.indices.numel())

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return state.index_select(-1, self.indices) * self.inv_scale


class Actor(nn.Module):
    """Deterministic policy: state -> action in [-1, 1]."""

    def __init__(self, encoder: ObsEncoder, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.encoder = encoder
        self.net = mlp([encoder.dim, *hidden, action_dim], nn.Tanh())

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.net(self.encoder(state))


class Critic(nn.Module):
    """Q(state, action)."""

    def __init__(self, encoder: ObsEncoder, action_dim: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.encoder = encoder
        self.net = mlp([encoder.dim + action_dim, *hidden, 1])

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.encoder(state), action], dim=-1)).squeeze(-1)
