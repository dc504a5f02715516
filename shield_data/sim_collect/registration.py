"""The insertion tasks' gymnasium ids and their registration, which imports gymnasium but not MuJoCo.

``import shield_data`` calls :func:`register_envs`, so ``gymnasium.make("shield_data/NistUsb-v0")`` works after
it, and gymnasium 1.x's module form ``gymnasium.make("shield_data:shield_data/NistUsb-v0")`` works with no
import at all (gymnasium imports ``shield_data`` itself). The env is built only when an id is made.
"""

from __future__ import annotations

from shield_data.sim_collect.gym_ids import ENV_IDS

__all__ = ["ENTRY_POINT", "ENV_IDS", "register_envs"]

ENTRY_POINT = "shield_data.sim_collect.env:InsertionEnv"
"""What gymnasium imports when an id is made: the env class, which takes the task name (and modality)."""


def register_envs() -> None:
    """Register every task id with gymnasium (idempotent); the modality defaults to the task's."""
    import gymnasium as gym

    for task, gym_id in ENV_IDS.items():
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=ENTRY_POINT, kwargs={"task": task}, disable_env_checker=False)
