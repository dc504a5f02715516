"""Offscreen wrist-camera rendering: EGL by default, OSMesa as the fallback, shadows and multisampling off.

``MUJOCO_GL`` is read by mujoco when it is first imported, so :func:`set_default_gl_backend` is applied by
``import shield_data`` before anything imports mujoco; a value the user set is always kept.
"""

from __future__ import annotations

import ctypes.util
import os

from shield_data.errors import ShieldDataError


class RenderError(ShieldDataError):
    """No offscreen OpenGL context could be created (neither EGL nor OSMesa)."""


def default_gl_backend() -> str | None:
    """``egl`` if libEGL is present, else ``osmesa`` if libOSMesa is, else None (leave mujoco's default)."""
    if ctypes.util.find_library("EGL"):
        return "egl"
    if ctypes.util.find_library("OSMesa"):
        return "osmesa"
    return None


def set_default_gl_backend() -> None:
    """Set ``MUJOCO_GL`` (and nothing else) when the user has not chosen one."""
    if "MUJOCO_GL" not in os.environ:
        backend = default_gl_backend()
        if backend is not None:
            os.environ["MUJOCO_GL"] = backend


class WristCamera:
    """Renders one MJCF camera of a model into fresh uint8 (H, W, 3) arrays.

    Usage::

        cam = WristCamera(model, "wrist_cam", 64, 64)
        rgb = cam.render(data)    # after mj_step: runs mj_kinematics + mj_camlight first
        cam.close()
    """

    def __init__(self, model, camera: str, height: int, width: int) -> None:
        import mujoco

        if height < 1 or width < 1:
            raise ValueError(f"image size ({height}, {width}) must be positive")
        self._mj = mujoco
        self.model = model
        self.camera_id = model.camera(camera).id
        if model.vis.global_.offwidth < width or model.vis.global_.offheight < height:
            model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
            model.vis.global_.offheight = max(height, model.vis.global_.offheight)
        model.vis.quality.shadowsize = 0  # shadows cost ~40x on a software renderer
        model.vis.quality.offsamples = 0
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:  # the GL backends fail with ImportError, RuntimeError or their own errors
            raise RenderError(
                f"cannot create an offscreen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')!r}): "
                f"{exc}; install libegl1 (EGL) or libosmesa6 and set MUJOCO_GL=osmesa"
            ) from exc
        self.height, self.width = height, width

    def render(self, data) -> object:
        mj = self._mj
        mj.mj_kinematics(self.model, data)
        mj.mj_camlight(self.model, data)
        self._renderer.update_scene(data, camera=self.camera_id)
        return self._renderer.render()

    def close(self) -> None:
        r = getattr(self, "_renderer", None)
        if r is not None:
            r.close()
            self._renderer = None
