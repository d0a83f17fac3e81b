"""What a generated sample records about its object (``json["object"]``): the rules are
:mod:`shards.objects` (shared with the readers); this module adds the traced volume of meshes
whose enclosed volume the statistics do not give (:func:`traced_volume`, once per tracer).
"""

from __future__ import annotations

import weakref
from typing import Any, Mapping, Optional

import numpy as np

from shards.objects import is_hollow, object_volume

__all__ = ["traced_volume", "object_fields"]


#: traced volumes, once per tracer (one tracer serves all the views of a model)
_TRACED: "weakref.WeakKeyDictionary[Any, Optional[float]]" = weakref.WeakKeyDictionary()


def traced_volume(tracer, size: int = 256) -> Optional[float]:
    """Volume of the material ``tracer`` (a :class:`render.raycast.Tracer`) traces, in its
    mesh's units, or None when some of it is a shell (thin sheets have no volume).

    Three orthographic views along the axes, ``size`` x ``size`` rays each, covering the mesh's
    bounding sphere: the volume identity ``V = sum(thickness) * pixel area`` of each, averaged.
    None too when more than 0.1 % of the hit rays are unresolved.
    """
    info = tracer.info
    if info.get("shell_faces", 1) != 0 or not info.get("faces"):
        return None
    from render.camera import Camera, look_at

    v = np.asarray(tracer.mesh.vertices, dtype=np.float64)
    centre = (v.min(axis=0) + v.max(axis=0)) / 2.0
    radius = float(np.sqrt(((v - centre) ** 2).sum(axis=1).max()))
    if not radius > 0:
        return None
    mag = 1.02 * radius
    area = (2.0 * mag / size) ** 2
    vols = []
    for axis in np.eye(3):
        pose = look_at(centre + 3.0 * radius * axis, centre, np.roll(axis, 1))
        layers = tracer.trace(Camera.orthographic(size, size, mag, mag, pose))
        hit = int(np.count_nonzero(layers.hits))
        if int(np.count_nonzero(layers.unresolved)) > 1e-3 * max(hit, 1):
            return None
        vols.append(float(np.sum(layers.thickness, dtype=np.float64)) * area)
    return float(np.mean(vols)) if min(vols) > 0 else None


def object_fields(category: Optional[str], stats: Optional[Mapping[str, Any]],
                  tracer=None) -> dict:
    """The fields a generated sample adds to ``json["object"]``: ``volume_world``,
    ``volume_method`` and ``hollow`` (each may be None). ``tracer`` (built on the prepared
    mesh, world units) gives :func:`traced_volume` when the statistics give none; it is
    computed once per tracer."""
    volume, method = object_volume(stats)
    if volume is None and tracer is not None:
        if tracer not in _TRACED:
            _TRACED[tracer] = traced_volume(tracer)
        volume = _TRACED[tracer]
        method = None if volume is None else "traced"
    return {"volume_world": volume, "volume_method": method,
            "hollow": is_hollow(category, stats)}
