"""The gymnasium id of each insertion task: plain data, imported by the tasks and by the registration."""

from __future__ import annotations

ENV_IDS: dict[str, str] = {
    "nist-usb": "shield_data/NistUsb-v0",
    "nist-dsub": "shield_data/NistDsub-v0",
    "nist-waterproof": "shield_data/NistWaterproof-v0",
    "hdmi-moving": "shield_data/HdmiMoving-v0",
    "key-lock": "shield_data/KeyLock-v0",
}
"""Gymnasium id of each task, by the task's CLI name (``tasks.TASKS`` takes its ``gym_id`` from here)."""
