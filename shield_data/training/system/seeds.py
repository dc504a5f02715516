"""The episode seed streams of a run: its online episodes and its validation blocks, disjoint from each other
and from evaluation's (``shield-data eval --seed``, chosen by the caller)."""

from __future__ import annotations

from shield_data.sim_collect.collector import episode_seed

TRAIN_SEED_OFFSET = 1_000_003
"""Online episode i of a run seeded s is seeded ``episode_seed(s + TRAIN_SEED_OFFSET, i)``."""
VALIDATION_SEED_OFFSET = 2_000_003
"""Episode j of validation block b (``validation_episodes`` n each): ``episode_seed(s + VALIDATION_SEED_OFFSET,
b * n + j)``. Each validation takes the next block."""
CALIBRATION_SEED_OFFSET = 3_000_003
"""The one episode that prices a validation episode for the CPU budget: ``episode_seed(s + CALIBRATION_SEED_OFFSET,
0)``, a stream of its own (it selects nothing)."""


def online_seed(seed: int, index: int) -> int:
    """The seed of online episode ``index`` of a run seeded ``seed``."""
    return episode_seed(seed + TRAIN_SEED_OFFSET, index)


def validation_seed(seed: int, block: int, episodes: int, j: int) -> int:
    """The seed of episode ``j`` of validation block ``block`` (``episodes`` a block) of a run seeded ``seed``."""
    return episode_seed(seed + VALIDATION_SEED_OFFSET, block * episodes + j)



def calibration_seed(seed: int) -> int:
    """The seed of the episode that prices a run's validation episodes (``Selection.reserve_s``)."""
    return episode_seed(seed + CALIBRATION_SEED_OFFSET, 0)
