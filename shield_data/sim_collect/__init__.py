"""MuJoCo insertion tasks, their gymnasium env, shipped policies, and the collector that logs to MCAP."""

from __future__ import annotations

import gymnasium as gym

from shield_data.sim_collect.tasks import TASKS, TaskSpec, get_task

for _spec in TASKS.values():
    if _spec.gym_id not in gym.registry:
        gym.register(id=_spec.gym_id, entry_point="shield_data.sim_collect.env:InsertionEnv",
                     kwargs={"task": _spec.name}, disable_env_checker=False)

__all__ = ["TASKS", "TaskSpec", "get_task"]
