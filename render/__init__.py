"""Renderers: cameras, Embree thickness and pyrender RGB.

Pure functions of a mesh and a :class:`~render.camera.Camera`; this package knows
nothing of shards or datasets.
"""

from importlib import import_module

from .camera import Camera, look_at

_LAZY = {
    # thickness (Embree)
    "trace": "render.raycast",
    "Tracer": "render.raycast",
    "cached_tracer": "render.raycast",
    "TraceOptions": "render.raycast",
    "Layers": "render.raycast",
    "to_image_width_units": "render.raycast",
    # RGB (pyrender)
    "render_rgb": "render.renderers",
    "make_renderer": "render.renderers",
    "default_renderer": "render.renderers",
    "RGBRenderer": "render.rgb",
    "RGBResult": "render.rgb_base",
    "RaycastRGBRenderer": "render.raycast_shading",
    "SceneOptions": "render.scene_options",
    "sample_scene_options": "render.scene_options",
    "setup_headless_gl": "render.gl",
}

__all__ = ["Camera", "look_at", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'render' has no attribute {name!r}")
