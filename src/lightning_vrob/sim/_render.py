"""Headless MuJoCo rendering set-up shared by the simulator adapters.

Three things live here because every process that renders needs them, in this order:

1. :func:`ensure_gl_backend` picks the OpenGL platform *before* ``mujoco``/``robosuite`` are imported
   (robosuite reads ``MUJOCO_GL`` at import time and forces ``egl`` when it is unset). EGL is preferred
   (Mesa llvmpipe on a CPU machine, the GPU driver where there is one); OSMesa is the fallback when
   ``libEGL`` is not installed. An explicit ``MUJOCO_GL`` is never overridden.
2. :func:`configure_fast_rendering` turns multi-sample anti-aliasing off (``offsamples=0``) and planar
   reflections off on a robosuite render context; on the LIBERO scenes that rendered 1.6-2.4x faster.
3. Stale frames. A robosuite render context that is garbage-collected frees its MuJoCo GL objects in
   whatever GL context is current -- usually a *newer* env's, whose framebuffer then disappears -- and calls
   ``eglReleaseThread()``; that env's renders then silently return the previous frame in ~0.4 ms.
   :func:`patch_render_context_free` makes a dying context current before it frees anything, and
   :func:`make_current` (about 10 us) runs before every render. Together they make frames correct no matter
   when old envs are collected (tested in ``tests/test_sim_env.py``).

4. :func:`out_of_view_geoms` / :func:`hidden_geoms`: view-frustum culling for ``mjv_updateScene``. MuJoCo's
   renderer has none (it hands every visible geom to OpenGL), and on a CPU machine (Mesa llvmpipe) a frame's
   cost is the mesh triangles' vertex work: ~0.7 us per face, resolution-independent, 200-250 ms per 128 px
   LIBERO frame. Geoms whose bounding sphere lies wholly outside the camera's view pyramid add no pixel, so
   hiding them gives the same frame bit for bit (tested) for less work; it is skipped whenever an off-screen
   geom could still show (shadows, reflections) or the frustum is not the plain pin-hole one.

And the render context's life: :func:`attach_offscreen_renderer` builds it once with MSAA already set, and
:func:`close_at_exit` frees the contexts of envs still open at exit while the EGL display is alive.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes.util
import gc
import os
import sys
import weakref
from collections.abc import Iterator
from typing import Any

import numpy as np

_GL_PLATFORMS = ("egl", "osmesa", "glx")


def ensure_gl_backend() -> str:
    """Choose the headless OpenGL platform if the user did not, and return it.

    Sets ``MUJOCO_GL`` (and the matching ``PYOPENGL_PLATFORM``) when unset: ``egl`` when ``libEGL`` can be
    found, else ``osmesa`` when ``libOSMesa`` can, else ``egl`` (the error then comes from the first render
    and names the missing library). Must run before ``robosuite`` is first imported to take effect.

    Returns:
        The value of ``MUJOCO_GL`` now in effect.

    Raises:
        RuntimeError: ``MUJOCO_GL`` was changed after ``robosuite`` had already been imported with another value.
    """
    current = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not current:
        if ctypes.util.find_library("EGL"):
            current = "egl"
        elif ctypes.util.find_library("OSMesa"):
            current = "osmesa"
        else:
            current = "egl"
        os.environ["MUJOCO_GL"] = current
    if current in ("egl", "osmesa") and not os.environ.get("PYOPENGL_PLATFORM"):
        os.environ["PYOPENGL_PLATFORM"] = current
    binding = sys.modules.get("robosuite.utils.binding_utils")
    if binding is not None:
        used = getattr(binding, "_MUJOCO_GL", current)
        if used and used != current:
            raise RuntimeError(
                f"MUJOCO_GL={current!r} but robosuite was already imported with MUJOCO_GL={used!r}; set MUJOCO_GL "
                "before the first robosuite/libero import"
            )
    return current


def configure_fast_rendering(render_context: Any, *, msaa: bool = False, reflections: bool = False) -> None:
    """Switch MSAA and reflections on a robosuite ``MjRenderContext`` (in place).

    Args:
        render_context: ``sim._render_context_offscreen`` of a robosuite ``MjSim``.
        msaa: keep 4x multi-sample anti-aliasing (robosuite's default). False sets ``offsamples=0`` and rebuilds
            the MuJoCo render context so the new buffer takes effect.
        reflections: keep planar reflections.
    """
    import mujoco

    make_current(render_context)
    model = render_context.model
    want = 4 if msaa else 0
    if int(model.vis.quality.offsamples) != want:
        model.vis.quality.offsamples = want
        render_context.con.free()
        render_context._set_mujoco_context_and_buffers()
    render_context.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 1 if reflections else 0


def make_current(render_context: Any) -> None:
    """Make the OpenGL context of a robosuite render context current in this thread."""
    gl_ctx = getattr(render_context, "gl_ctx", None)
    if gl_ctx is not None:
        gl_ctx.make_current()


def patch_render_context_free() -> None:
    """Make robosuite's ``MjRenderContext.__del__`` free its GL objects in its own context (idempotent)."""
    from robosuite.utils.binding_utils import MjRenderContext

    if getattr(MjRenderContext, "_vrob_safe_del", False):
        return
    original = MjRenderContext.__del__

    def __del__(self: Any) -> None:
        try:
            make_current(self)
        except Exception:  # noqa: BLE001 - the context may be half-built; free what exists
            pass
        original(self)

    MjRenderContext.__del__ = __del__
    MjRenderContext._vrob_safe_del = True


def free_render_context(sim: Any) -> None:
    """Free a robosuite ``MjSim``'s offscreen render context now (not whenever the GC runs).

    The dying context is made current first, so that the GL objects MuJoCo deletes are its own and not those
    of whichever env's context happened to be current. Deterministic freeing plus :func:`make_current` before
    each render is what keeps a later env's frames fresh (see the module docstring).
    """
    rc = getattr(sim, "_render_context_offscreen", None)
    if rc is None:
        return
    try:
        make_current(rc)
    except Exception:  # noqa: BLE001 - best effort: the context may already be gone
        pass
    sim._render_context_offscreen = None
    del rc
    gc.collect()


def attach_offscreen_renderer(raw_env: Any, *, msaa: bool) -> None:
    """Create the offscreen render context of a robosuite env built with ``has_offscreen_renderer=False``.

    Setting ``offsamples`` before the MuJoCo render context exists avoids building it twice (each build uploads
    the scene's meshes and 143 MB of textures: ~1.7 s on LIBERO scenes).
    """
    from robosuite.utils.binding_utils import MjRenderContextOffscreen

    sim = raw_env.sim
    sim.model.vis.quality.offsamples = 4 if msaa else 0
    MjRenderContextOffscreen(sim, device_id=getattr(raw_env, "render_gpu_device_id", -1))
    raw_env.has_offscreen_renderer = True  # robosuite's reset keeps (and configures) the context from now on
    rc = sim._render_context_offscreen
    rc.vopt.geomgroup[0] = 1 if getattr(raw_env, "render_collision_mesh", False) else 0
    rc.vopt.geomgroup[1] = 1 if getattr(raw_env, "render_visual_mesh", True) else 0


_LIVE_ENVS: weakref.WeakSet[Any] = weakref.WeakSet()
_EXIT_HOOK = False


def close_at_exit(env: Any) -> None:
    """Call ``env.close()`` at interpreter exit if the env is still alive then (held weakly).

    robosuite registers ``eglTerminate`` with atexit when the first EGL context is made; a hook registered after
    that runs before it (atexit is LIFO), so render contexts are freed while the display is still alive.
    """
    global _EXIT_HOOK
    _LIVE_ENVS.add(env)
    if not _EXIT_HOOK:
        atexit.register(_close_live_envs)
        _EXIT_HOOK = True


def _close_live_envs() -> None:
    for env in list(_LIVE_ENVS):
        with contextlib.suppress(Exception):
            env.close()


# Widening of the view pyramid's half-angle tangents before culling: a geom near an edge is always kept, so a
# rounding difference from MuJoCo's own frustum cannot drop a geom that touches the frame.
_CULL_MARGIN = 1.05


def out_of_view_geoms(
    model: Any, data: Any, camera_id: int, aspect: float = 1.0, scene: Any | None = None
) -> np.ndarray | None:
    """Which geoms a fixed camera cannot see: bounding sphere wholly outside its view pyramid.

    Conservative by construction: a geom is dropped only when its bounding sphere (``geom_rbound`` about
    ``geom_xpos``) is outside one of the four side planes of the pyramid (widened by 5 %); planes and geoms
    without a bounding radius are always kept. Needs the kinematics of ``data`` to be current (``mj_forward``),
    as ``mjv_updateScene`` does.

    Args:
        model: ``mujoco.MjModel`` or robosuite's wrapper.
        data: ``mujoco.MjData`` or robosuite's wrapper.
        camera_id: the fixed camera.
        aspect: viewport width / height.
        scene: the ``mujoco.MjvScene`` to be drawn; when its reflection flag is on nothing is culled.

    Returns:
        (ngeom,) bool mask of geoms to hide, or None when culling could change the frame: reflections are on or
        a light casts shadows (an off-screen geom can show in a mirror or shadow the view), the camera is orthographic or defined by a sensor size /
        intrinsics (its frustum is not the pin-hole one assumed here).
    """
    import mujoco

    m = getattr(model, "_model", model)
    d = getattr(data, "_data", data)
    if not 0 <= camera_id < m.ncam:
        raise ValueError(f"camera_id: expected 0..{m.ncam - 1}, got {camera_id}")
    if m.nlight and bool(np.any(m.light_castshadow)):
        return None
    if scene is not None and scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION]:
        return None
    if bool(getattr(m, "cam_orthographic", np.zeros(m.ncam))[camera_id]):
        return None
    if np.any(getattr(m, "cam_sensorsize", np.zeros((m.ncam, 2)))[camera_id] > 0):
        return None
    rot = d.cam_xmat[camera_id].reshape(3, 3)  # columns: the camera's x (right), y (up), z (backwards) axes
    rel = d.geom_xpos - d.cam_xpos[camera_id]
    x, y, depth = rel @ rot[:, 0], rel @ rot[:, 1], -(rel @ rot[:, 2])
    tan_v = float(np.tan(np.deg2rad(m.cam_fovy[camera_id]) / 2)) * _CULL_MARGIN
    tan_h = tan_v * float(aspect)
    radius = m.geom_rbound
    out = np.zeros(m.ngeom, dtype=bool)
    for tan, coord in ((tan_v, y), (tan_v, -y), (tan_h, x), (tan_h, -x)):
        # signed distance to the side plane {coord = depth * tan}, positive inside
        out |= (depth * tan - coord) / np.sqrt(1.0 + tan * tan) < -radius
    out &= (radius > 0) & (m.geom_type != mujoco.mjtGeom.mjGEOM_PLANE)
    return out


@contextlib.contextmanager
def hidden_geoms(model: Any, mask: np.ndarray | None, geomgroup: Any) -> Iterator[None]:
    """Hide the masked geoms from ``mjv_updateScene`` for the duration of the block.

    The geoms are moved to a geom group that ``geomgroup`` (the render options' ``vopt.geomgroup``) does not
    show, and their groups are restored on exit, also on error. Geom groups only filter what is drawn (and
    ``mj_ray``), never physics. Does nothing when ``mask`` is None or hides nothing, or no group is switched off.
    """
    m = getattr(model, "_model", model)
    off = [g for g in range(len(geomgroup)) if not geomgroup[g]]
    if mask is None or not off or not mask.any():
        yield
        return
    saved = m.geom_group.copy()
    m.geom_group[mask] = off[0]
    try:
        yield
    finally:
        m.geom_group[:] = saved
