"""Scripted on-policy corrector (paper Alg. 1, the correction in red): a Policy wrapper that takes over when
the wrapped policy is stuck, guides the plug back above the hole, and hands control back.

The wrapped policy proposes an action every step (so its own state advances as if it acted); while the
corrector is engaged its action overrides the proposal and is labelled ``ActionSource.CORRECTION``. Like
the scripted demonstrator it stands in for a person who can see the socket, so it reads the privileged
``info["hole_rel"]`` (every step: it follows a moving socket).

Usage::

    policy = Corrector(agent, CorrectorConfig.for_task(task))
    obs, info = env.reset(seed=0); policy.reset(rng, info)
    action, source = policy.act(obs, info)      # source is CORRECTION while it has control
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from typing import Any

import numpy as np

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource
from shield_data.sim_collect.policies import GRAVITY_FZ, HoleVelocity, Policy, servo


@dataclasses.dataclass
class CorrectorConfig:
    """When to take over and how to guide the plug back.

    Attributes:
        jam_force: press along the plug axis (N, tared) that, held for ``jam_steps`` steps without the tip
            getting deeper by ``progress``, means jammed.
        jam_steps: k, the steps of high force and no progress that make a jam.
        stall_steps: steps without getting ``progress`` closer to the hole (in 3D) that mean no progress.
        progress: the gain in depth, or in distance to the hole, that counts as progress (m).
        beside_depth: the tip this far below the mouth (m) but outside the hole's outline means the plug
            is behind the socket's side wall.
        hover: height above the mouth the plug is guided back to (m).
        align_tol: x/y error to the hole (m) at which control is handed back.
        hole_noise: std of the person's estimate of the hole position (m).
        gain: servo gain (1/s); max_lin_speed: the env's speed of action 1.0 (m/s).
        cooldown_steps: steps after a hand-back before the detectors may fire again.
        max_takeovers: stop correcting after this many takeovers in an episode (None: no limit).
        track: feed the hole's velocity forward (a moving socket: the person follows it).
        control_hz: the env's control rate, for that velocity estimate.
    """

    jam_force: float = 6.0
    jam_steps: int = 10
    stall_steps: int = 60
    progress: float = 0.0002
    beside_depth: float = 0.001
    hover: float = 0.002
    align_tol: float = 0.0003
    hole_noise: float = 0.0001
    gain: float = 5.0
    max_lin_speed: float = 0.02
    hole_half: tuple[float, float] = (0.006, 0.00225)
    cooldown_steps: int = 10
    max_takeovers: int | None = None
    track: bool = False
    control_hz: float = 20.0

    def __post_init__(self) -> None:
        for name in ("jam_steps", "stall_steps"):
            if getattr(self, name) < 1:
                raise ConfigError(f"corrector.{name}", getattr(self, name), "must be >= 1")
        if self.max_lin_speed <= 0:
            raise ConfigError("corrector.max_lin_speed", self.max_lin_speed, "must be positive")

    @classmethod
    def for_task(cls, task: Any, **changes: Any) -> CorrectorConfig:
        """Tuned to a TaskSpec: its speed, hole size, the socket's lead-in (alignment tolerance and the
        person's accuracy), and for fast tasks a proportionate hover height."""
        hole = task.socket.hole
        fast = task.max_lin_speed > 0.05
        tol = min(0.0003, 0.5 * task.socket.capture)
        base = {"max_lin_speed": task.max_lin_speed, "hole_half": (hole[0] / 2, hole[1] / 2),
                "align_tol": tol, "hole_noise": tol / 3, "track": task.motion is not None,
                "control_hz": task.control_hz}
        if fast:
            base.update(hover=0.004, gain=6.0, stall_steps=40)
        base.update(changes)
        return cls(**base)


class Corrector:
    """Wraps a policy; takes over on a jam, no progress, or a plug behind the side wall (see module doc)."""

    def __init__(self, policy: Policy, config: CorrectorConfig | None = None) -> None:
        self.inner = policy
        self.cfg = config or CorrectorConfig()
        self.name = f"{policy.name}+corrector"

    # -------------------------------------------------------------------------------------------- API
    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None:
        self.inner.reset(rng, info)
        self.rng = np.random.default_rng(rng.integers(2**63))  # its own stream: the inner's draws stay put
        self.bias = np.array([*self.rng.normal(0.0, self.cfg.hole_noise, 2), 0.0])
        self.active = False
        self.phase = ""
        self.reason = ""
        self.takeovers = 0
        self.corrected_steps = 0
        self.cooldown = 0
        self.hole_vel = HoleVelocity(info["hole_rel"], self.cfg.control_hz)
        self._clear_history()

    def act(self, obs: Any, info: dict[str, Any]) -> tuple[np.ndarray, ActionSource]:
        proposal, source = self.inner.act(obs, info)
        c = self.cfg
        s = info["state"]
        p = np.asarray(s[:3], dtype=float)
        hole = np.asarray(info["hole_rel"], dtype=float)
        if c.track:
            self.hole_vel.update(hole)
        press = -(float(s[14]) - GRAVITY_FZ)
        depth = hole[2] - p[2]
        if not self.active:
            why = self._stuck(p, hole, press, depth)
            if why and (c.max_takeovers is None or self.takeovers < c.max_takeovers):
                self.active, self.phase, self.reason = True, "lift", why
                self.takeovers += 1
        if not self.active:
            return proposal, source
        action = self._guide(p, hole + self.bias)
        if not self.active:  # handed back this step: the wrapped policy's proposal stands
            return proposal, source
        self.corrected_steps += 1
        return action, ActionSource.CORRECTION

    # -------------------------------------------------------------------------------------- detection
    def _clear_history(self) -> None:
        c = self.cfg
        self._depths: deque[float] = deque(maxlen=c.jam_steps + 1)
        self._forces: deque[float] = deque(maxlen=c.jam_steps)
        self._dists: deque[float] = deque(maxlen=c.stall_steps + 1)

    def _stuck(self, p: np.ndarray, hole: np.ndarray, press: float, depth: float) -> str:
        """'' or why the plug is stuck: ``beside_wall``, ``jammed`` or ``no_progress``."""
        c = self.cfg
        if self.cooldown > 0:
            self.cooldown -= 1
            return ""
        off = p[:2] - hole[:2]
        outside = abs(off[0]) > c.hole_half[0] or abs(off[1]) > c.hole_half[1]
        if depth > c.beside_depth and outside:
            return "beside_wall"
        self._depths.append(depth)
        self._forces.append(press)
        self._dists.append(math.hypot(off[0], off[1]) + abs(min(depth, 0.0)))
        if (len(self._forces) == c.jam_steps and min(self._forces) > c.jam_force
                and max(self._depths) - self._depths[0] < c.progress):
            return "jammed"
        if len(self._dists) == self._dists.maxlen and self._dists[0] - min(self._dists) < c.progress:
            return "no_progress"
        return ""

    # ---------------------------------------------------------------------------------------- guiding
    def _guide(self, p: np.ndarray, target: np.ndarray) -> np.ndarray:
        """Lift clear of the socket, move above the hole, and release when aligned."""
        c = self.cfg
        a = np.zeros(4)
        z_hover = target[2] + c.hover
        err = target[:2] - p[:2]
        if self.phase == "lift":
            a[2] = servo(np.array([z_hover]), p[2:3], c.gain, c.max_lin_speed)[0]
            if p[2] > z_hover - 0.3 * c.hover:
                self.phase = "move"
        if self.phase == "move":
            a[:2] = servo(target[:2], p[:2], c.gain, c.max_lin_speed)
            if c.track:
                a[:2] += self.hole_vel.value[:2] / c.max_lin_speed
            a[2] = servo(np.array([z_hover]), p[2:3], c.gain, c.max_lin_speed)[0]
            if max(abs(err[0]), abs(err[1])) < c.align_tol and abs(p[2] - z_hover) < c.hover:
                self.active, self.phase = False, ""
                self.cooldown = c.cooldown_steps
                self._clear_history()
        a[:3] += self.rng.normal(0.0, 0.02, 3)  # a steady hand, not a perfect one
        return np.clip(a, -1.0, 1.0).astype(np.float32)


def make_corrector(policy: Policy, task: Any, **changes: Any) -> Corrector:
    """The scripted corrector tuned to ``task`` (a TaskSpec) around ``policy``."""
    return Corrector(policy, CorrectorConfig.for_task(task, **changes))
