"""MuJoCo insertion tasks, their gymnasium env, shipped policies, and the collector that logs to MCAP.

Importing the package is cheap (no MuJoCo): the names below load their module on first use. The gymnasium
ids are registered by ``import shield_data`` (:mod:`shield_data.sim_collect.registration`), which also picks
the GL backend before anything imports mujoco.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CONDITIONS", "MODALITIES", "TASKS", "ObservationSpec", "TaskSpec", "apply_condition", "get_task"]

_FROM_TASKS = ("CONDITIONS", "TASKS", "TaskSpec", "apply_condition", "get_task")
_FROM_OBSERVATION = ("MODALITIES", "ObservationSpec")


def __getattr__(name: str) -> Any:
    if name in _FROM_TASKS:
        from shield_data.sim_collect import tasks

        return getattr(tasks, name)
    if name in _FROM_OBSERVATION:
        from shield_data.sim_collect import observation

        return getattr(observation, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
