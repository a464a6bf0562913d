"""Offscreen camera frames of a MuJoCo task (``mujoco.Renderer``), as a robot's camera gives them.

A task's cameras are ``SimCamera`` rows of its ``TaskDef``: a fixed viewpoint
(MuJoCo's free camera: look-at point, distance, azimuth, elevation), so the
model XML and its physics stay gymnasium's. The spec's ``image:`` entry of the
same name says the frame size and channels; frames are rendered at that size,
so preprocessing (``oil_nodes.camera``) has nothing to resize.

Speed (the target is 200 frames/s at 84x84 on 2 shared cores, software GL):
  * one ``mujoco.Renderer`` per frame size, made once and reused (making one
    costs a GL context and buffers: tens of milliseconds; a renderer made per
    frame is what gives tens of frames per second);
  * the offscreen buffer is the frame's own size (no downscaling);
  * shadows, reflections, skybox, fog and haze off: a camera policy needs the
    arm and the target. At 84x84 in llvmpipe this measured no faster here
    (within the noise of a shared machine); it saves passes on larger frames.
Measured (Mesa 22.3 llvmpipe, no GPU): a step plus an 84x84 frame ~300/s with
the machine near idle, 110-200/s with it loaded 3-4x; EGL and OSMesa the same
within that noise (both are llvmpipe here). ``benchmarks/sim_bench.py``
measures frames per second at 84x84 and 128x128, in-process and in sim_bridge.

Threads: a GL context is current in one thread at a time (EGL refuses to
make one current in a second thread while the first holds it), and a ROS node
renders from timer, subscription and action threads. Every GL call therefore
runs on one worker thread of this renderer's own; ``render`` hands it the job
and waits.

Headless GL: ``MUJOCO_GL`` picks the backend when mujoco is first imported;
``egl`` (libEGL: the GPU where there is one, through the vendor's EGL, e.g.
NVIDIA's; Mesa's llvmpipe otherwise) is the default here (scripts/env.sh, and
``oil_nodes.sim`` before it imports mujoco), ``osmesa`` (libosmesa6, software
only, never a GPU) the alternative where EGL is missing. A backend that cannot
start raises ``RenderError`` saying which packages it needs.

LLVM twice: Mesa's llvmpipe loads the system libLLVM when the first GL
context starts, and triton (which torch imports on its first
``use_deterministic_algorithms``, i.e. when training starts) carries an LLVM
of its own; loaded in that order in one process, triton's import segfaults
(Mesa 22.3, triton 3.9). Loaded the other way round both work, so triton,
where it is installed, is imported before the first context (~0.2 s). Without
this, a process that renders and then trains (the unit-test session; an
in-process evaluation of a camera policy) dies.

This module does not import rclpy.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np

DEFAULT_GL = "egl"
GL_PACKAGES = {"egl": "libegl1 libegl-mesa0 libgl1-mesa-dri", "osmesa": "libosmesa6"}


class RenderError(RuntimeError):
    """Offscreen rendering cannot run here; says what is missing."""


@dataclass(frozen=True)
class SimCamera:
    """A fixed camera of a task: MuJoCo free-camera pose (metres, degrees)."""

    name: str
    lookat: tuple[float, float, float]
    distance: float
    azimuth: float = 90.0
    elevation: float = -90.0  # -90: straight down

    def mjv_camera(self) -> Any:
        import mujoco

        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = self.lookat
        cam.distance, cam.azimuth, cam.elevation = self.distance, self.azimuth, self.elevation
        return cam


def lean_scene(scene: Any) -> None:
    """Turn off the render passes a camera policy does not need (see the module docstring)."""
    import mujoco

    for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                 mujoco.mjtRndFlag.mjRND_SKYBOX, mujoco.mjtRndFlag.mjRND_FOG, mujoco.mjtRndFlag.mjRND_HAZE):
        scene.flags[flag] = 0


class FrameRenderer:
    """Frames of a task's cameras; ``render(camera, height, width, channels)``.

    ``channels``: rgb -> (H, W, 3) uint8; mono -> (H, W, 1) uint8 (ITU-R 601
    luma, as cv2 computes it); depth -> (H, W, 1) uint16 millimetres along
    the optical axis, 0 where nothing is within the model's far clip."""

    def __init__(self, model: Any, data: Any, cameras: tuple[SimCamera, ...]):
        self.model, self.data = model, data
        self.cameras = {c.name: c for c in cameras}
        self._mjv = {}
        self._renderers: dict[tuple[int, int, bool], Any] = {}
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="oil-render")

    def render(self, camera: str, height: int, width: int, channels: str = "rgb") -> np.ndarray:
        if camera not in self.cameras:
            raise KeyError(f"no camera {camera!r} in this task; it has {', '.join(self.cameras) or 'none'}")
        if channels not in ("rgb", "mono", "depth"):
            raise ValueError(f"camera {camera}: channels {channels!r} is not one of rgb, mono, depth")
        return self._worker.submit(self._render, camera, int(height), int(width), channels).result()

    def _renderer(self, height: int, width: int, depth: bool) -> Any:
        key = (height, width, depth)
        if key not in self._renderers:
            import mujoco

            load_triton_first()
            # The offscreen buffer must hold the frame: grow the model's (the XML's) where it is smaller.
            vis = self.model.vis.global_
            vis.offwidth, vis.offheight = max(vis.offwidth, width), max(vis.offheight, height)
            try:
                renderer = mujoco.Renderer(self.model, height, width)
            except Exception as exc:  # the GL backend's own error types differ
                gl = os.environ.get("MUJOCO_GL", "")
                need = GL_PACKAGES.get(gl, f"MUJOCO_GL=egl ({GL_PACKAGES['egl']}) or osmesa ({GL_PACKAGES['osmesa']})")
                raise RenderError(
                    f"offscreen rendering failed with MUJOCO_GL={gl or '(unset: glfw, needs a display)'}: {exc}. "
                    f"It needs {need} (Debian packages; `make setup` installs them as root), "
                    f"and MUJOCO_GL set before mujoco is imported (scripts/env.sh sets egl)") from exc
            lean_scene(renderer.scene)
            if depth:
                renderer.enable_depth_rendering()
            self._renderers[key] = renderer
        return self._renderers[key]

    def _render(self, camera: str, height: int, width: int, channels: str) -> np.ndarray:
        depth = channels == "depth"
        renderer = self._renderer(height, width, depth)
        if camera not in self._mjv:
            self._mjv[camera] = self.cameras[camera].mjv_camera()
        renderer.update_scene(self.data, self._mjv[camera])
        frame = renderer.render()
        if depth:
            far = self.model.vis.map.zfar * self.model.stat.extent
            mm = np.where(frame < 0.999 * far, np.round(frame * 1000.0), 0.0)
            return np.clip(mm, 0, 65535).astype(np.uint16)[:, :, None]
        if channels == "mono":
            import cv2

            return cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY)[:, :, None]
        return frame

    def close(self) -> None:
        def free():
            for r in self._renderers.values():
                r.close()
            self._renderers.clear()

        try:
            self._worker.submit(free).result()
        finally:
            self._worker.shutdown(wait=True)


def load_triton_first() -> None:
    """Import triton, where it is installed, before a GL context loads Mesa's LLVM (module docstring)."""
    import importlib.util

    if importlib.util.find_spec("triton") is not None:
        import triton  # noqa: F401


def default_gl() -> None:
    """Pick the headless GL backend when none is set (before mujoco is imported)."""
    os.environ.setdefault("MUJOCO_GL", DEFAULT_GL)
