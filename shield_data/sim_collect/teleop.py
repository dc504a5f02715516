"""Teleoperation: a device protocol, the policy that turns a device into actions, a keyboard device for the
MuJoCo passive viewer, and a scripted device for tests.

A device reports a normalised twist (vx, vy, vz, wz in [-1, 1], the env's action layout, reset frame) and
whether the person is engaged. :class:`TeleopPolicy` alone records demonstrations (``ActionSource.DEMO``);
around an agent it is the human-in-the-loop intervention of HIL-SERL / the paper's remote teaching device:
the agent acts until the person engages, and every engaged step is ``ActionSource.CORRECTION``.

Usage (a person at a desktop; the viewer needs a display)::

    env = InsertionEnv("nist-usb")
    with keyboard_teleop(env) as policy:              # opens the passive viewer
        collect(env, policy, episodes=10, seed=0, out_dir="teleop_logs")
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np

from shield_data.errors import ConfigError
from shield_data.schema import ActionSource
from shield_data.sim_collect.policies import Policy

Twist = np.ndarray


@runtime_checkable
class TeleopDevice(Protocol):
    """An input device: ``read()`` returns (normalised twist (4,), engaged) once per control step."""

    def read(self) -> tuple[Twist, bool]: ...


def _twist(v: Any) -> np.ndarray:
    a = np.asarray(v, dtype=np.float32).reshape(-1)
    if a.shape != (4,) or not np.all(np.isfinite(a)):
        raise ConfigError("twist", v, "needs 4 finite values (vx, vy, vz, wz), normalised")
    return np.clip(a, -1.0, 1.0)


class TeleopPolicy:
    """Actions from a device; around ``agent``, the device overrides it while engaged.

    Args:
        device: the input device.
        agent: the policy that acts while the person is not engaged; None for pure teleoperation (then a
            disengaged device holds still, and every step is a demonstration step).
    """

    def __init__(self, device: TeleopDevice, agent: Policy | None = None) -> None:
        self.device, self.agent = device, agent
        self.name = "teleop" if agent is None else f"{agent.name}+teleop"
        self.engaged_steps = 0

    def reset(self, rng: np.random.Generator, info: dict[str, Any]) -> None:
        self.engaged_steps = 0
        if self.agent is not None:
            self.agent.reset(rng, info)
        reset = getattr(self.device, "reset", None)
        if reset is not None:
            reset()

    def act(self, obs: Any, info: dict[str, Any]) -> tuple[np.ndarray, ActionSource]:
        twist, engaged = self.device.read()
        if self.agent is None:
            return (_twist(twist) if engaged else np.zeros(4, np.float32)), ActionSource.DEMO
        proposal, source = self.agent.act(obs, info)  # the agent proposes every step, as under a corrector
        if not engaged:
            return proposal, source
        self.engaged_steps += 1
        return _twist(twist), ActionSource.CORRECTION


class ScriptedDevice:
    """A device that plays back a script: a sequence of (twist, engaged), or a function of the step index.

    After a sequence ends it reads (zeros, False). ``reset()`` (called by TeleopPolicy.reset) rewinds."""

    def __init__(self, script: Sequence[tuple[Any, bool]] | Callable[[int], tuple[Any, bool]]) -> None:
        self.script = script
        self.step = 0

    def reset(self) -> None:
        self.step = 0

    def read(self) -> tuple[Twist, bool]:
        k = self.step
        self.step += 1
        if callable(self.script):
            twist, engaged = self.script(k)
        elif k < len(self.script):
            twist, engaged = self.script[k]
        else:
            return np.zeros(4, np.float32), False
        return _twist(twist), bool(engaged)


# GLFW key codes (what mujoco.viewer's key_callback receives).
KEY_SPACE, KEY_RIGHT, KEY_LEFT, KEY_DOWN, KEY_UP = 32, 262, 263, 264, 265
KEY_PAGE_UP, KEY_PAGE_DOWN = 266, 267
KEY_COMMA, KEY_PERIOD = 44, 46

DEFAULT_KEYMAP: dict[int, tuple[int, float]] = {
    KEY_RIGHT: (0, 1.0), KEY_LEFT: (0, -1.0),
    KEY_UP: (1, 1.0), KEY_DOWN: (1, -1.0),
    KEY_PAGE_UP: (2, 1.0), KEY_PAGE_DOWN: (2, -1.0),
    KEY_COMMA: (3, 1.0), KEY_PERIOD: (3, -1.0),
}
"""Key -> (twist component, direction): arrows move in x/y, Page Up/Down in z, ',' / '.' turn about z."""


class KeyboardDevice:
    """Keyboard teleoperation through the MuJoCo passive viewer's key callback.

    The viewer reports key presses (and auto-repeats while a key is held), not releases, so each press
    drives its axis for ``hold_s`` seconds; holding the key keeps it going. Space toggles engagement.
    ``read()`` also paces the loop to real time (``control_hz``) and syncs the viewer, so the person sees
    the scene move as the env steps.

    Args:
        speed: the normalised speed of a key press (0, 1].
        hold_s: how long one press drives its axis.
        control_hz: the env's control rate (the pace of ``read``); 0 disables pacing.
        viewer: a ``mujoco.viewer`` handle to ``sync()`` on every read (None: no viewer).
        keymap: key code -> (component, direction).
        clock: seconds, monotonic (injectable for tests).
    """

    def __init__(self, *, speed: float = 0.5, hold_s: float = 0.25, control_hz: float = 20.0, viewer: Any = None,
                 keymap: dict[int, tuple[int, float]] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if not 0 < speed <= 1:
            raise ConfigError("speed", speed, "must be in (0, 1]")
        self.speed, self.hold_s, self.control_hz = speed, hold_s, control_hz
        self.viewer, self.keymap, self.clock = viewer, dict(keymap or DEFAULT_KEYMAP), clock
        self.engaged = False
        self._until = np.zeros(4)
        self._dir = np.zeros(4)
        self._next = None

    def on_key(self, keycode: int) -> None:
        """The viewer's key_callback."""
        if keycode == KEY_SPACE:
            self.engaged = not self.engaged
            return
        hit = self.keymap.get(keycode)
        if hit is not None:
            axis, sign = hit
            self._dir[axis] = sign
            self._until[axis] = self.clock() + self.hold_s

    def read(self) -> tuple[Twist, bool]:
        if self.control_hz > 0:  # real time: the person reacts to what they see
            now = self.clock()
            if self._next is not None and now < self._next:
                time.sleep(self._next - now)
            self._next = max(now, self._next or now) + 1.0 / self.control_hz
        if self.viewer is not None:
            self.viewer.sync()
        live = self._until > self.clock()
        twist = np.where(live, self._dir * self.speed, 0.0).astype(np.float32)
        return twist, self.engaged


@contextlib.contextmanager
def keyboard_teleop(env: Any, agent: Policy | None = None, **device_kw: Any) -> Iterator[TeleopPolicy]:
    """Open the MuJoCo passive viewer on ``env`` and yield a TeleopPolicy driven by its keyboard.

    Needs a display (GLFW); raises ImportError or RuntimeError where there is none. Not covered by CI."""
    import mujoco.viewer

    device = KeyboardDevice(control_hz=env.spec_task.control_hz, **device_kw)
    with mujoco.viewer.launch_passive(env.physics.model, env.physics.data, key_callback=device.on_key,
                                      show_left_ui=False, show_right_ui=False) as handle:
        device.viewer = handle
        yield TeleopPolicy(device, agent)
