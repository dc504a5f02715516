"""Alignment onto the control clock: ticks at ``fps``, each stream sampled at them (hold / nearest /
average) with its staleness checked, and the bound that keeps a huge ``fps`` from allocating the world."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np

from shield_data.converters.bags.errors import BagError, NoMessagesError, StaleStreamError
from shield_data.converters.bags.streams import NS, STATE_ROLES, Stream
from shield_data.converters.topic_map import AlignSpec, TopicMap, TopicMapError
from shield_data.errors import ConfigError

__all__ = [
    "FPS_OVER_FASTEST",
    "MAX_TICKS",
    "Drop",
    "Options",
    "Sampler",
    "Segment",
    "align",
    "check_rate",
    "continuous",
    "sample_index",
    "ticks",
]

FPS_OVER_FASTEST = 4.0
"""The control clock may run at most this many times faster than the fastest mapped state or action
stream: beyond it every tick holds a repeated sample, and the tick count (memory) grows without bound."""
MAX_TICKS = 20_000_000
"""Ticks one episode may have (about 11 h at 500 Hz): checked before the tick array is allocated."""


@dataclasses.dataclass(frozen=True)
class Options:
    """Resolved alignment options: keyword arguments over the map's ``[align]`` over built-in defaults."""

    fps: float
    method: str
    staleness_s: float
    on_stale: str

    @classmethod
    def of(
        cls,
        align: AlignSpec,
        fps: float | None,
        method: str | None,
        staleness_s: float | None,
        on_stale: str | None,
    ) -> Options:
        try:
            spec = AlignSpec(
                fps=align.fps if fps is None else fps,
                method=align.method if method is None else method,
                staleness_s=align.staleness_s if staleness_s is None else staleness_s,
                on_stale=align.on_stale if on_stale is None else on_stale,
            )
        except TopicMapError as exc:  # the map's own [align] was checked on load: a keyword argument is bad
            raise ConfigError(exc.field.removeprefix("align."), exc.value, exc.why) from None
        return cls(spec.fps, spec.method, spec.staleness_s, spec.on_stale)


class Segment(NamedTuple):
    """One episode's time range in the bag (ns) and what ended it."""

    index: int
    start: int
    stop: int
    ended_by: str


class Drop(Exception):
    """An episode is dropped (``on_stale = "drop_episode"``); carries the reason."""


# ------------------------------------------------------------------------------------------ sampling
def sample_index(t: np.ndarray, ticks: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """Index of the sample chosen at each tick (hold / nearest) and its age in ns (inf when none).

    Hold at a tick before the first sample returns index 0 (the first sample after it) with age inf.
    """
    n = t.size
    if method == "nearest":
        r = np.searchsorted(t, ticks, side="left")
        left = r - 1
        lc, rc = np.maximum(left, 0), np.minimum(r, n - 1)
        dl = np.where(left >= 0, (ticks - t[lc]).astype(np.float64), np.inf)
        dr = np.where(r < n, (t[rc] - ticks).astype(np.float64), np.inf)
        return np.where(dr < dl, rc, lc), np.minimum(dl, dr)
    i = np.searchsorted(t, ticks, side="right") - 1
    ic = np.maximum(i, 0)
    return ic, np.where(i >= 0, (ticks - t[ic]).astype(np.float64), np.inf)


def align(
    t: np.ndarray, v: np.ndarray, ticks: np.ndarray, method: str, period_ns: float
) -> tuple[np.ndarray, np.ndarray]:
    """Values (n_ticks, d) of a stream at ticks, and the age (ns) of the newest sample each one used.

    ``average`` is the mean of the samples in (tick - period, tick] through a cumulative sum (offset by the
    first sample, for precision), and falls back to hold for a period without samples.
    """
    if method in ("hold", "nearest"):
        idx, age = sample_index(t, ticks, method)
        return v[idx], age
    idx, age = sample_index(t, ticks, "hold")
    hi = np.searchsorted(t, ticks, side="right")
    lo = np.searchsorted(t, ticks - round(period_ns), side="right")
    cnt = hi - lo
    offset = v[0]
    cs = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v - offset, axis=0)])
    mean = (cs[hi] - cs[lo]) / np.maximum(cnt, 1)[:, None] + offset
    has = cnt > 0
    out = np.where(has[:, None], mean, v[idx])
    return out, age  # the newest sample in the period is the held one


def ticks(t0: int, t_end: int, fps: float, *, limit: int = MAX_TICKS) -> np.ndarray:
    """Control ticks from t0 every 1/fps up to t_end (integer ns; exact for integer fps).

    Raises:
        ValueError: there would be more than ``limit`` ticks (counted before anything is allocated).
    """
    if float(fps).is_integer():
        f = int(fps)
        n = (t_end - t0) * f // NS
    else:
        n = math.floor((t_end - t0) * fps / NS + 1e-9)
    if n + 1 > limit:
        raise ValueError(f"{n + 1} ticks at {fps:g} Hz over {(t_end - t0) / NS:.3f} s exceed {limit}")
    if float(fps).is_integer():
        return t0 + (np.arange(n + 1, dtype=np.int64) * NS) // f
    return t0 + np.round(np.arange(n + 1) * (NS / fps)).astype(np.int64)


def continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive samples lie in one hemisphere (needed to average them)."""
    if len(q) < 2:
        return q
    flips = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


def check_rate(bag: str, fps: float, streams: Mapping[str, Stream]) -> None:
    """Refuse a control rate far beyond the bag's own streams (``FPS_OVER_FASTEST`` x the fastest mapped
    state or action stream): it only repeats samples, and its tick count is what a typo like
    ``fps = 1e6`` turns into gigabytes."""
    rates = {role: st.rate_hz for role, st in streams.items() if role in STATE_ROLES and st.rate_hz > 0}
    if not rates:
        return
    role = max(rates, key=rates.__getitem__)
    if fps > FPS_OVER_FASTEST * rates[role]:
        raise BagError(
            bag,
            f"fps={fps:g} is more than {FPS_OVER_FASTEST:g} times the rate of the fastest mapped stream "
            f"({role} topic {streams[role].topic!r} at {rates[role]:.1f} Hz); pick a control rate at most "
            f"{FPS_OVER_FASTEST * rates[role]:.0f} Hz (align.fps or --fps)",
        )


# ------------------------------------------------------------------------------------------ sampler
class Sampler:
    """Samples the mapped streams of one bag at an episode's ticks, with each role's method and limit."""

    def __init__(
        self, bag: str, topic_map: TopicMap, opts: Options, streams: Mapping[str, Stream], t_bag: int
    ):
        self.bag, self.map, self.opts, self.streams, self.t_bag = bag, topic_map, opts, streams, t_bag

    def spec(self, role: str) -> Any:
        if role.startswith("image:"):
            name = role.split(":", 1)[1]
            return next(im for im in self.map.images if im.name == name)
        if role == "boundary":
            return self.map.boundary
        return getattr(self.map, role)

    def method(self, role: str) -> str:
        if role in ("success", "boundary"):
            return "-"
        return getattr(self.spec(role), "method", None) or self.opts.method

    def limit(self, role: str) -> float | None:
        if role in ("correction", "reward", "success", "boundary"):
            return None
        spec = self.spec(role)
        return spec.staleness_s if spec.staleness_s is not None else self.opts.staleness_s

    def on_stale(self, role: str) -> str:
        return getattr(self.spec(role), "on_stale", None) or self.opts.on_stale

    def window(self, seg: Segment) -> str:
        """``episode i (a s to b s)``, times from the bag's start."""
        a, b = (seg.start - self.t_bag) / NS, (seg.stop - self.t_bag) / NS
        return f"episode {seg.index} ({a:.3f} s to {b:.3f} s)"

    def at(
        self,
        role: str,
        at_ticks: np.ndarray,
        seg: Segment,
        stats: dict[str, dict[str, float]],
        *,
        required: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Values of ``role`` at the ticks (sample indices for cameras) and the age (ns) of each sample.

        Raises:
            NoMessagesError, StaleStreamError: per the role's ``on_stale`` (``Drop`` for ``drop_episode``).
        """
        st = self.streams[role]
        on_stale = self.on_stale(role) if role not in ("correction", "reward") else "hold"
        if required and st.count_in(seg.start, seg.stop) == 0:
            msg = f"{role} topic {st.topic!r} has no messages in {self.window(seg)}; {st.span(self.t_bag)}"
            if on_stale == "drop_episode":
                raise Drop(msg)
            raise NoMessagesError(self.bag, msg)
        method = self.method(role)
        if st.kind == "image":
            values, age = sample_index(st.t, at_ticks, method)
        else:
            values, age = align(st.t, st.v, at_ticks, method, NS / self.opts.fps)
        limit = self.limit(role)
        stale = age > limit * NS if limit is not None else np.zeros(age.shape, bool)
        if stale.any() and on_stale != "hold":
            k = int(np.flatnonzero(stale)[0])
            old = (
                "no sample at or before it"
                if math.isinf(age[k])
                else f"the chosen sample is {age[k] / 1e6:.1f} ms old"
            )
            msg = (
                f"{role} topic {st.topic!r} is stale at tick {k} of episode {seg.index} "
                f"({(at_ticks[k] - self.t_bag) / NS:.3f} s): {old}, staleness_s is {limit:g} s "
                f"({int(stale.sum())} of {at_ticks.size} ticks stale; the topic runs at {st.rate_hz:.1f} Hz, "
                f"method {method}); raise {role}.staleness_s or set on_stale"
            )
            if on_stale == "drop_episode":
                raise Drop(msg)
            raise StaleStreamError(self.bag, msg)
        finite = age[np.isfinite(age)]
        stats[role] = {
            "ticks": at_ticks.size,
            "max_age": float(finite.max()) / NS if finite.size else math.inf,
            "stale": int(stale.sum()),
        }
        return values, age
