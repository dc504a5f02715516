"""shield-data: SHIELD insertion learning toolkit; importing it registers the tasks' gymnasium ids."""

from __future__ import annotations

# First thing, before any module here imports mujoco (geometry, sim_collect, ...): mujoco reads MUJOCO_GL
# when it is imported, so the default (EGL, OSMesa fallback, a user's choice kept) is set here.
from shield_data.sim_collect.rendering import set_default_gl_backend

set_default_gl_backend()

from shield_data.sim_collect.registration import register_envs  # noqa: E402  (after the GL default)

register_envs()
