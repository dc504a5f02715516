"""Actor and critic MLPs with the observation spec (indices + fixed scales) baked in as buffers."""

from __future__ import annotations

import torch
from torch import nn


def mlp(sizes: list[int], out_act: nn.Module | None = None, *, layer_norm: bool = False) -> nn.Sequential:
    """Linear layers with ReLU between them; ``layer_norm`` puts a LayerNorm before each hidden ReLU (RLPD's
    critic: it keeps Q estimates from running away when the data reaches beyond the demonstrations)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            if layer_norm:
                layers.append(nn.LayerNorm(sizes[i + 1]))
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
    """Q(state, action); with ``ensemble`` > 1, that many independent heads on the one encoder (``all`` gives
    each one's Q, ``forward`` their mean). The first head keeps the single critic's parameter names."""

    def __init__(self, encoder: ObsEncoder, action_dim: int, hidden: tuple[int, ...], *,
                 layer_norm: bool = False, ensemble: int = 1) -> None:
        super().__init__()
        self.encoder = encoder
        sizes = [encoder.dim + action_dim, *hidden, 1]
        self.net = mlp(sizes, layer_norm=layer_norm)
        self.more = nn.ModuleList(mlp(sizes, layer_norm=layer_norm) for _ in range(ensemble - 1))

    @property
    def ensemble(self) -> int:
        return 1 + len(self.more)

    def all(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Each head's Q: shape (ensemble, *batch)."""
        x = torch.cat([self.encoder(state), action], dim=-1)
        return torch.stack([head(x).squeeze(-1) for head in (self.net, *self.more)])

    def forward(self, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if not self.more:
            return self.net(torch.cat([self.encoder(state), action], dim=-1)).squeeze(-1)
        return self.all(state, action).mean(0)
