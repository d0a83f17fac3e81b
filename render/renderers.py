"""Choosing an RGB backend: the factory above both renderers.

Backends are chosen from a table (:data:`BACKENDS`, like trimesh's exchange loader dicts);
both implement the contract of :mod:`render.rgb_base`. ``'auto'`` picks pyrender when a
headless OpenGL platform works and ray-cast shading otherwise (with a warning).

Examples
--------
>>> from render.renderers import make_renderer, render_rgb      # doctest: +SKIP
>>> with make_renderer("raycast") as r:                         # doctest: +SKIP
...     res = r.render(mesh, camera)
>>> res = render_rgb(mesh, camera)  # this process's shared renderer  # doctest: +SKIP
"""

from __future__ import annotations

import atexit
import logging
import os
import threading
from typing import Dict, Optional

from .camera import Camera
from .gl import setup_headless_gl
from .raycast_shading import RaycastRGBRenderer
from .rgb import RGBRenderer
from .rgb_base import RGBResult
from .scene_options import SceneOptions

log = logging.getLogger(__name__)

__all__ = ["BACKENDS", "BACKEND_ENV", "env_backend", "make_renderer", "default_renderer",
           "render_rgb"]

#: Backend name -> renderer class (each has ``backend`` = its name).
BACKENDS: Dict[str, type] = {"pyrender": RGBRenderer, "raycast": RaycastRGBRenderer}

#: Environment variable naming the backend of :func:`default_renderer` and of ``generate``.
BACKEND_ENV = "THICKGEN_RGB_BACKEND"


def env_backend(default: str = "auto") -> str:
    """The backend named by ``$THICKGEN_RGB_BACKEND`` (``default`` when unset or empty)."""
    return os.environ.get(BACKEND_ENV, "").strip().lower() or default


def make_renderer(backend: str = "auto", **kwargs):
    """A new renderer of one of :data:`BACKENDS`, or ``'auto'``.

    Parameters
    ----------
    backend : str
        ``'pyrender'`` (:class:`render.rgb.RGBRenderer`), ``'raycast'``
        (:class:`render.raycast_shading.RaycastRGBRenderer`, no OpenGL needed) or ``'auto'``
        (pyrender when a headless OpenGL platform works, else ray casting, with a warning).
    **kwargs
        Passed to the renderer class.

    Raises
    ------
    ValueError
        Unknown backend name.
    """
    if backend != "auto" and backend not in BACKENDS:
        raise ValueError(f"backend must be 'auto' or one of {sorted(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        try:
            setup_headless_gl()
            backend = "pyrender"
        except RuntimeError as exc:
            log.warning("RGB views fall back to ray-cast shading: %s", exc)
            backend = "raycast"
    return BACKENDS[backend](**kwargs)


_default_lock = threading.Lock()
_default: Dict[int, object] = {}


def default_renderer():
    """This process's shared renderer (created lazily, closed at exit; fork-aware).

    The backend is ``$THICKGEN_RGB_BACKEND`` (``auto`` when unset, see :func:`make_renderer`).
    """
    pid = os.getpid()
    with _default_lock:
        r = _default.get(pid)
        if r is None:
            _default.clear()  # entries of a parent process after fork
            r = _default[pid] = make_renderer(env_backend())
        return r


def _close_default() -> None:
    r = _default.pop(os.getpid(), None)
    if r is not None:
        r.close()


atexit.register(_close_default)


def render_rgb(mesh_or_meshes, camera: Camera, options: Optional[SceneOptions] = None,
               renderer=None, depth: bool = True) -> RGBResult:
    """Render the RGB view of a mesh that matches :func:`render.trace` pixel for pixel.

    Parameters
    ----------
    mesh_or_meshes : trimesh.Trimesh, list of trimesh.Trimesh, trimesh.Scene, or an
        object with ``.mesh`` (``Solid``, ``LoadedMesh``; ``.color`` is used for parts
        without colours of their own).
    camera : Camera
    options : SceneOptions, optional
    renderer : RGBRenderer or RaycastRGBRenderer, optional
        Defaults to this process's shared renderer (:func:`default_renderer`).
    depth : bool
        Compute ``depth`` (a second, single-sample pass); ``False`` skips it (depth is None).

    Returns
    -------
    RGBResult
        ``rgb`` (H, W, 3) uint8, ``mask`` (H, W) uint8 coverage, ``depth`` (H, W) float32
        or None; ``backend`` and ``platform`` name what rendered it.
    """
    if renderer is None:
        renderer = default_renderer()
    return renderer.render(mesh_or_meshes, camera, options, depth=depth)
