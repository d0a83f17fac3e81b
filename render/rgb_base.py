"""The contract both RGB backends implement, and the parts they share.

A backend (:class:`render.rgb.RGBRenderer`, pyrender; :class:`render.raycast_shading.
RaycastRGBRenderer`, Embree) has a class attribute ``backend`` (its name in
:data:`render.renderers.BACKENDS`), ``render(mesh, camera, options=None, depth=True) ->
RGBResult``, ``close()`` and the context-manager methods. This module holds what they have
in common: the result type, the checks of ``render``'s arguments, the per-mesh cache and the
scene's lights. It imports neither backend.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Tuple

import numpy as np

from .camera import Camera
from .materials import as_parts
from .scene_options import SceneOptions, kelvin_to_rgb

__all__ = ["RGBResult", "check_view_args", "MeshCache", "scene_lights"]


@dataclass(frozen=True, eq=False)
class RGBResult:
    """One rendered view.

    Attributes
    ----------
    rgb : (H, W, 3) uint8
        Anti-aliased colour image over the background.
    mask : (H, W) uint8
        Coverage 0..255 (255 = pixel fully covered).
    depth : (H, W) float32 or None
        Camera-space depth at pixel centres (``-z_cam``), 0 where the centre ray misses;
        None when rendered with ``depth=False``.
    camera : Camera
    options : SceneOptions
    platform : str
        What rendered it: the OpenGL platform (``'egl'``, ``'osmesa'``) or ``'raycast'``.
    backend : str
        The backend's name in :data:`render.renderers.BACKENDS` (``'pyrender'``,
        ``'raycast'``).
    """

    rgb: np.ndarray
    mask: np.ndarray
    depth: Optional[np.ndarray]
    camera: Camera
    options: SceneOptions
    platform: str = ""
    backend: str = ""


def check_view_args(camera, options) -> SceneOptions:
    """Check ``render``'s camera and options; returns the options (``SceneOptions()`` for None).

    Raises
    ------
    TypeError
        ``camera`` is not a :class:`Camera` or ``options`` not a :class:`SceneOptions`.
    """
    if not isinstance(camera, Camera):
        raise TypeError(f"camera must be a render.Camera, got {type(camera).__name__}")
    options = SceneOptions() if options is None else options
    if not isinstance(options, SceneOptions):
        raise TypeError(f"options must be SceneOptions, got {type(options).__name__}")
    return options


class MeshCache:
    """The last ``size`` meshes' backend data (GPU buffers, Embree scenes), least recently
    used first out.

    Keyed by the parts' identities and contents (``id``, ``hash`` of the mesh and of its
    visual), the source colour and the backend's ``extra`` key; a hit also requires the very
    same part objects to be alive (weak references), so a recycled ``id`` never matches.

    Parameters
    ----------
    size : int
        Entries kept (>= 1).
    """

    def __init__(self, size: int):
        if int(size) < 1:
            raise ValueError(f"cache_size must be >= 1, got {size}")
        self.size = int(size)
        self._entries: "OrderedDict[tuple, Tuple[list, Any]]" = OrderedDict()

    def __len__(self) -> int:
        return len(self._entries)

    def clear(self) -> None:
        self._entries.clear()

    def get(self, mesh, extra: tuple, build: Callable[[list, Optional[np.ndarray]], Any]
            ) -> Tuple[Any, bool]:
        """The entry of ``mesh`` (any input of :func:`render.materials.as_parts`).

        ``build(parts, source_color)`` makes a missing entry. Returns ``(entry, hit)``.
        """
        parts, source_color = as_parts(mesh)
        src_key = None if source_color is None else tuple(np.round(source_color, 6))
        key = (tuple((id(p), hash(p), hash(p.visual)) for p in parts), src_key, extra)
        found = self._entries.get(key)
        if found is not None and all(r() is p for r, p in zip(found[0], parts)):
            self._entries.move_to_end(key)
            return found[1], True
        entry = build(parts, source_color)
        self._entries[key] = ([weakref.ref(p) for p in parts], entry)
        self._entries.move_to_end(key)
        while len(self._entries) > self.size:
            self._entries.popitem(last=False)
        return entry, False


def scene_lights(options: SceneOptions, camera: Camera
                 ) -> Iterator[Tuple[np.ndarray, np.ndarray, float]]:
    """The lit directional lights of a view, in the order of ``options``.

    Yields
    ------
    towards : (3,) float64
        World direction towards the light (not normalised; rotated by the camera pose when
        ``options.light_frame == 'camera'``).
    color : (3,) float64
        Linear colour: ``kelvin_to_rgb(temperature) * color_gains * exposure``, max > 0.
    intensity : float
        > 0.
    """
    gains = np.asarray(options.color_gains) * options.exposure
    rot = np.asarray(camera.pose)[:3, :3]
    for d, inten, temp in zip(options.light_directions, options.light_intensities,
                              options.light_temperatures):
        towards = rot @ np.asarray(d) if options.light_frame == "camera" else np.asarray(d)
        color = kelvin_to_rgb(temp) * gains
        if float(color.max()) <= 0 or inten <= 0:
            continue
        yield towards, color, inten
