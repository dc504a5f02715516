"""A uniform replay buffer that never evicts, with 1-step and n-step targets precomputed per episode.

Demonstrations, corrections and the agent's own episodes all enter through ``add_episode`` (fed by
``data.episodes.add_episodes``, the one road from a dataset or a rollout): the SHIELD variant treats
demonstrations as the agent's own data (no separate demo buffer, no priorities). Each transition's next
state (1-step and n-step) is taken from the episode's T+1 state rows here, and nowhere else.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np
import torch

from shield_data.schema import ActionSource


@dataclasses.dataclass
class ReplayConfig:
    """The replay part.

    Attributes:
        prioritized: TD-error prioritised replay instead of the uniform never-evicting buffer (the paper
            found it no better; off by default).
        alpha: priority exponent of the prioritised replay.
        beta: importance-weight exponent of the prioritised replay.
    """

    prioritized: bool = False
    alpha: float = 0.6
    beta: float = 0.4


_FIELDS = ("obs", "action", "reward", "next_obs", "discount1", "nobs", "nreturn", "ndiscount", "source")


class Replay(Protocol):
    """What a learner needs of a replay: episodes in, minibatches out, and the TD errors of each batch back
    (a prioritised replay re-weights by them; the uniform one ignores them)."""

    episodes: int
    source_counts: np.ndarray

    def add_episode(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: bool,
                    sources: np.ndarray, *, bootstrap_last: bool = True) -> None: ...

    def __len__(self) -> int: ...

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]: ...

    def update(self, batch: dict[str, torch.Tensor], td: torch.Tensor) -> None: ...


class UniformReplay:
    """Grows without bound (capacity doubles); samples uniformly with the caller's generator.

    The float fields of a row sit side by side in one float32 matrix (and ``source`` in an int64 vector, and
    again as the matrix's last column for ``sample_rows``), so a minibatch is one gather: 90 against 210 µs
    for nine gathers at 80,000 rows and batch 256. A batch's tensors are column views of that gather."""

    def __init__(self, obs_dim: int, action_dim: int, *, gamma: float, n_step: int, capacity: int = 4096) -> None:
        self.gamma, self.n_step = gamma, n_step
        self.size = 0
        dims = {"obs": obs_dim, "action": action_dim, "next_obs": obs_dim, "nobs": obs_dim}
        self._cols: dict[str, slice | int] = {}
        w = 0
        for f in _FIELDS[:-1]:  # every field but source
            d = dims.get(f)
            self._cols[f] = slice(w, w + d) if d else w
            w += d or 1
        self._source_col = w  # the source again, as a float (exact: 0, 1, 2), for the packed rows
        self._width = w + 1
        self._mat = np.zeros((capacity, self._width), np.float32)
        self._source = np.zeros(capacity, np.int64)
        self.episodes = 0
        self.source_counts = np.zeros(3, np.int64)

    @property
    def _data(self) -> dict[str, np.ndarray]:
        """Each field's rows (views of the storage, capacity long)."""
        return {**{f: self._mat[:, c] for f, c in self._cols.items()}, "source": self._source}

    @property
    def sources(self) -> np.ndarray:
        """Each row's ``ActionSource`` value (a view, ``len(self)`` long)."""
        return self._source[: self.size]

    def _reserve(self, n: int) -> None:
        cap = len(self._mat)
        if self.size + n <= cap:
            return
        new = max(2 * cap, self.size + n)
        mat, src = np.zeros((new, self._width), np.float32), np.zeros(new, np.int64)
        mat[: self.size], src[: self.size] = self._mat[: self.size], self._source[: self.size]
        self._mat, self._source = mat, src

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
        self._mat[sl, self._source_col] = sources[:keep]
        self.size += keep
        self.episodes += 1
        np.add.at(self.source_counts, sources[:keep].astype(np.int64), 1)

    def __len__(self) -> int:
        return self.size

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]:
        """A minibatch drawn uniformly (with replacement); ``source`` is each row's ``ActionSource``."""
        return self._gather(rng.integers(0, self.size, size=batch_size))

    @property
    def columns(self) -> dict[str, slice | int]:
        """Each field's column(s) in the rows ``sample_rows`` gives (``source`` as a float)."""
        return {**self._cols, "source": self._source_col}

    def sample_rows(self, rng: np.random.Generator, batch_size: int) -> np.ndarray:
        """``sample``'s minibatch (the same draw from ``rng``) as one float32 matrix (batch, width; the fields
        at ``columns``): for a learner that cuts the fields itself (the JAX update)."""
        return self._mat[rng.integers(0, self.size, size=batch_size)]

    def _gather(self, idx: np.ndarray) -> dict[str, torch.Tensor]:
        rows = torch.from_numpy(self._mat[idx])
        return {**{f: rows[:, c] for f, c in self._cols.items()}, "source": torch.from_numpy(self._source[idx])}

    def update(self, batch: dict[str, torch.Tensor], td: torch.Tensor) -> None:
        """Uniform replay: the TD errors change nothing."""


class PrioritizedReplay(UniformReplay):
    """TD-error prioritised replay (Schaul et al. 2016), proportional variant: P(i) ~ p_i^alpha, importance
    weights (N P(i))^-beta normalised by their max. Off by default: the paper found it no better than the
    uniform buffer. New rows get the largest priority seen so far."""

    sample_rows = None  # type: ignore[assignment]
    """No packed rows: a prioritised batch carries its importance weights and row indices (``sample``)."""

    def __init__(self, obs_dim: int, action_dim: int, *, gamma: float, n_step: int, alpha: float = 0.6,
                 beta: float = 0.4, eps: float = 1e-3, capacity: int = 4096) -> None:
        super().__init__(obs_dim, action_dim, gamma=gamma, n_step=n_step, capacity=capacity)
        self.alpha, self.beta, self.eps = alpha, beta, eps
        self._prio = np.zeros(capacity, np.float64)
        self._max = 1.0

    def _reserve(self, n: int) -> None:
        super()._reserve(n)
        if len(self._prio) < len(self._mat):
            grown = np.zeros(len(self._mat), np.float64)
            grown[: self.size] = self._prio[: self.size]
            self._prio = grown

    def add_episode(self, *args, **kwargs) -> None:
        before = self.size
        super().add_episode(*args, **kwargs)
        self._prio[before:self.size] = self._max

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]:
        p = self._prio[: self.size]
        cdf = np.cumsum(p)
        idx = np.minimum(np.searchsorted(cdf, rng.random(batch_size) * cdf[-1], side="right"), self.size - 1)
        w = (self.size * p[idx] / cdf[-1]) ** -self.beta
        batch = self._gather(idx)
        batch["weight"] = torch.from_numpy((w / w.max()).astype(np.float32))
        batch["index"] = torch.from_numpy(idx)
        return batch

    def update(self, batch: dict[str, torch.Tensor], td: torch.Tensor) -> None:
        """New priorities |TD|^alpha (+ eps) for the rows of ``batch``."""
        pr = (td.detach().abs().double().numpy() + self.eps) ** self.alpha
        idx = batch["index"].numpy()
        self._prio[idx] = pr
        self._max = max(self._max, float(pr.max()))


class SymmetricReplay:
    """RLPD's symmetric sampling (Ball et al. 2023) over a ``UniformReplay``: ``demo_fraction`` of each
    minibatch from the demonstration rows (those whose source is in ``demo_sources``: HIL-SERL adds the
    corrections), the rest from the other rows, uniform within each; uniform over every row while either
    side is empty. A wrapper, as Acme mixes demonstrations in (``LfdAdder``): the learner samples it like any
    replay, packed rows included."""

    def __init__(self, inner: UniformReplay, demo_fraction: float = 0.5,
                 demo_sources: tuple[ActionSource, ...] = (ActionSource.DEMO,)) -> None:
        self.inner, self.demo_fraction = inner, demo_fraction
        self._demo_sources = np.array([int(s) for s in demo_sources], np.int64)
        self._rows = {True: np.zeros(0, np.int64), False: np.zeros(0, np.int64)}  # demo side?: row indices

    @property
    def episodes(self) -> int:
        return self.inner.episodes

    @property
    def source_counts(self) -> np.ndarray:
        return self.inner.source_counts

    def add_episode(self, states: np.ndarray, actions: np.ndarray, rewards: np.ndarray, terminated: bool,
                    sources: np.ndarray, *, bootstrap_last: bool = True) -> None:
        before = len(self.inner)
        self.inner.add_episode(states, actions, rewards, terminated, sources, bootstrap_last=bootstrap_last)
        rows = np.arange(before, len(self.inner))
        demo = np.isin(self.inner.sources[rows], self._demo_sources)
        for side in (True, False):
            self._rows[side] = np.concatenate([self._rows[side], rows[demo == side]])

    def __len__(self) -> int:
        return len(self.inner)

    def _draw(self, rng: np.random.Generator, batch_size: int) -> np.ndarray | None:
        """A minibatch's row indices: ``round(demo_fraction * batch_size)`` demonstration rows first, then the
        others; None while either side is empty (the inner replay's uniform draw)."""
        demo, online = self._rows[True], self._rows[False]
        if not len(demo) or not len(online):
            return None
        k = int(round(self.demo_fraction * batch_size))
        return np.concatenate([demo[rng.integers(0, len(demo), size=k)],
                               online[rng.integers(0, len(online), size=batch_size - k)]])

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, torch.Tensor]:
        idx = self._draw(rng, batch_size)
        return self.inner.sample(rng, batch_size) if idx is None else self.inner._gather(idx)

    @property
    def columns(self) -> dict[str, slice | int]:
        return self.inner.columns

    def sample_rows(self, rng: np.random.Generator, batch_size: int) -> np.ndarray:
        """``sample``'s minibatch (the same draw) as the inner replay's packed rows."""
        idx = self._draw(rng, batch_size)
        return self.inner.sample_rows(rng, batch_size) if idx is None else self.inner._mat[idx]

    def update(self, batch: dict[str, torch.Tensor], td: torch.Tensor) -> None:
        """Uniform within each side: the TD errors change nothing."""
