"""A uniform replay buffer that never evicts, with 1-step and n-step targets precomputed per episode.

Demonstrations, corrections and the agent's own episodes all enter through ``add_episode`` (fed by
``training.episodes.add_episodes``, the one road from a dataset or a rollout): the SHIELD variant treats
demonstrations as the agent's own data (no separate demo buffer, no priorities). Each transition's next
state (1-step and n-step) is taken from the episode's T+1 state rows here, and nowhere else.
"""

from __future__ import annotations

import numpy as np
import torch

_FIELDS = ("obs", "action", "reward", "next_obs", "discount1", "nobs", "nreturn", "ndiscount", "source")


class UniformReplay:
    """Grows without bound (capacity doubles); samples uniformly with the caller's generator."""

    def __init__(self, obs_dim: int, action_dim: int, *, gamma: float, n_step: int, capacity: int = 4096) -> None:
        self.gamma, self.n_step = gamma, n_step
        self.size = 0
        self._dims = {"obs": obs_dim, "action": action_dim, "next_obs": obs_dim, "nobs": obs_dim}
        self._data = {f: self._alloc(f, capacity) for f in _FIELDS}
        self.episodes = 0
        self.source_counts = np.zeros(3, np.int64)

    def _alloc(self, field: str, capacity: int) -> np.ndarray:
        if field == "source":
            return np.zeros(capacity, np.int64)
        dim = self._dims.get(field)
        return np.zeros((capacity, dim) if dim else capacity, np.float32)

    def _reserve(self, n: int) -> None:
        cap = len(self._data["obs"])
        if self.size + n <= cap:
            return
        new = max(2 * cap, self.size + n)
        for f, arr in self._data.items():
            grown = self._alloc(f, new)
            grown[: self.size] = arr[: self.size]
            self._data[f] = grown

    def add_episode(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: bool,
                    sources: np.ndarray, *, bootstrap_last: bool = True) -> None:
        """Add one episode: ``states`` has T+1 rows (the last is the final state), the rest T rows.

        ``terminated`` says whether the last transition ended in a terminal state (no bootstrap);
        ``bootstrap_last=False`` drops the last transition when its next state is unknown.
        """
        T = len(actions)
        if T == 0:
            return
        g, n = self.gamma, self.n_step
        disc1 = np.full(T, g, np.float32)
        if terminated:
            disc1[-1] = 0.0
        keep = T if bootstrap_last or terminated else T - 1
        if keep <= 0:
            return
        # n-step: R_t = sum_{i<m} g^i r_{t+i}, with m = min(n, keep - t); bootstrap from s_{t+m} unless
        # terminal. The horizon stops at ``keep`` so no target bootstraps from an unknown final state.
        nret = np.zeros(T, np.float32)
        ndisc = np.zeros(T, np.float32)
        nidx = np.zeros(T, np.int64)
        for t in range(keep):
            m = min(n, keep - t)
            nret[t] = float(np.dot(g ** np.arange(m), rewards[t:t + m]))
            nidx[t] = t + m
            ndisc[t] = 0.0 if (terminated and t + m == T) else g ** m
        self._reserve(keep)
        i, d = self.size, self._data
        sl = slice(i, i + keep)
        d["obs"][sl] = states[:keep]
        d["action"][sl] = actions[:keep]
        d["reward"][sl] = rewards[:keep]
        d["next_obs"][sl] = states[1:keep + 1]
        d["discount1"][sl] = disc1[:keep]
        d["nobs"][sl] = states[nidx[:keep]]
        d["nreturn"][sl] = nret[:keep]
        d["ndiscount"][sl] = ndisc[:keep]
        d["source"][sl] = sources[:keep]
        self.size += keep
        self.episodes += 1
        np.add.at(self.source_counts, sources[:keep].astype(np.int64), 1)

    def __len__(self) -> int:
        return self.size

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, self.size, size=batch_size)
        return {f: torch.from_numpy(self._data[f][idx]) for f in _FIELDS if f != "source"}
