"""MuJoCo insertion tasks, their gymnasium env, shipped policies, and the collector that logs to MCAP."""

from __future__ import annotations

from shield_data.sim_collect.rendering import set_default_gl_backend

set_default_gl_backend()  # before mujoco is imported: MUJOCO_GL=egl (osmesa fallback) unless the user chose

import gymnasium as gym  # noqa: E402  (after the GL backend is chosen)

from shield_data.sim_collect.observation import MODALITIES, ObservationSpec  # noqa: E402
from shield_data.sim_collect.tasks import CONDITIONS, TASKS, TaskSpec, apply_condition, get_task  # noqa: E402

for _spec in TASKS.values():
    if _spec.gym_id not in gym.registry:
        gym.register(id=_spec.gym_id, entry_point="shield_data.sim_collect.env:InsertionEnv",
                     kwargs={"task": _spec.name, "modality": _spec.modality}, disable_env_checker=False)

__all__ = ["CONDITIONS", "MODALITIES", "TASKS", "ObservationSpec", "TaskSpec", "apply_condition", "get_task"]
