"""Episode log factories of tests/logs: seeded random episode arrays, written the way a collector does."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from shield_data import schema as S
from shield_data.logs import EpisodeWriter
from shield_data.schema import ActionSource

DT_NS = 50_000_000
NAMES = S.ACTION_NAMES_XYZRZ


def make_data(T: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random episode arrays; rotation vectors span angles up to ~3 rad, quaternions are unit."""
    rng = np.random.default_rng(seed)
    rel = np.c_[rng.normal(scale=0.01, size=(T + 1, 3)), rng.uniform(-1.7, 1.7, size=(T + 1, 3))]
    rel[0, 3:] = 0.0  # the reset pose itself: the identity rotation
    quat = rng.normal(size=(T + 1, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return {
        "t_ns": np.arange(T + 1, dtype=np.int64) * DT_NS + 1_700_000_000_123_456_789,
        "pose_rel": rel,
        "pose_abs": np.c_[rng.normal(size=(T + 1, 3)), quat],
        "velocity": rng.normal(size=(T + 1, 6)),
        "wrench": rng.normal(scale=5.0, size=(T + 1, 6)),
        "action": rng.uniform(-1, 1, size=(T, 4)).astype(np.float32),
        "cmd": rng.normal(size=(T, 6)),
        "source": rng.integers(0, 3, size=T).astype(np.int8),
        "reward": (np.arange(T) == T - 1).astype(np.float32) * 0.75,
        "terminated": np.arange(T) == T - 1,
        "truncated": np.zeros(T, dtype=bool),
    }


def write_episode(path: Path, d: dict[str, np.ndarray], **kwargs) -> Path:
    """Write ``d`` the way a collector does: state, then per step action, labels, next state."""
    T = len(d["action"])
    with EpisodeWriter(path, meta_start={"task": "peg", "seed": 7, "eps": 0.25}, **kwargs) as log:
        log.write_state(d["t_ns"][0], d["pose_rel"][0], d["pose_abs"][0], d["velocity"][0], d["wrench"][0])
        for k in range(T):
            log.write_step(d["t_ns"][k], d["action"][k], NAMES, d["cmd"][k], ActionSource(d["source"][k]))
            log.write_label(d["t_ns"][k + 1], d["reward"][k], d["terminated"][k], d["truncated"][k])
            j = k + 1
            log.write_state(
                d["t_ns"][j], d["pose_rel"][j], d["pose_abs"][j], d["velocity"][j], d["wrench"][j]
            )
        log.finish({"success": True, "steps": T})
    return path


def assert_prefix(ep, d: dict[str, np.ndarray], T: int) -> None:
    """``ep`` holds exactly the first T steps of ``d``."""
    assert ep.num_steps == T
    np.testing.assert_array_equal(ep.t_ns, d["t_ns"][: T + 1])
    np.testing.assert_allclose(ep.pose_rel, d["pose_rel"][: T + 1], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(ep.pose_rel[:, :3], d["pose_rel"][: T + 1, :3])
    np.testing.assert_array_equal(ep.pose_abs, d["pose_abs"][: T + 1])
    np.testing.assert_array_equal(ep.velocity, d["velocity"][: T + 1])
    np.testing.assert_array_equal(ep.wrench, d["wrench"][: T + 1])
    np.testing.assert_array_equal(ep.action, d["action"][:T])
    np.testing.assert_array_equal(ep.source, d["source"][:T])
    np.testing.assert_array_equal(ep.reward, d["reward"][:T])
    np.testing.assert_array_equal(ep.terminated, d["terminated"][:T])
    np.testing.assert_array_equal(ep.truncated, d["truncated"][:T])
