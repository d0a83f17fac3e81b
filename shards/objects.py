"""What a sample records about its object: volume, hollowness and extents (the schema side).

The rules used when a sample is generated (``thickgen.object_info`` writes them under
``json["object"]``) and when it is read back (``train_geometry.metrics``), so shards written
before the fields existed are read with the same rules from what they do record
(``json["mesh"]``: the mesh statistics, with ``solid`` for the built-in solids).

Units: everything is in **world units**, the normalised frame of the prepared mesh
(``json["units"]["world_per_normalized_unit"] == 1``), the frame of
``json["object"]["extents_world"]`` (the axis-aligned box of the object in its own frame:
``L x W x H``).

Volume (:func:`object_volume`), most exact first:

``"exact"``  a built-in solid: its closed-form volume (:attr:`thickgen.solids.Solid.volume`)
             in world units (``stats["solid"]["volume_reference"]``);
``"mesh"``   a mesh that is watertight, consistently wound and one body: the enclosed
             volume of its triangles (``stats["volume"]``, what ``trimesh.Trimesh.volume``
             gives for such a mesh);
``"traced"`` (at generation only) a mesh the tracer treats as solid throughout (after its
             repairs: small holes filled, faces re-oriented; no shell faces): the volume of
             the material it traces, :func:`thickgen.object_info.traced_volume` (overlapping bodies counted once);
``None``     anything else (open sheets, shells, several bodies without a tracer): no
             volume is recorded.

Hollow (:func:`is_hollow`): ``True`` for the hollow solid kinds (:data:`HOLLOW_KINDS`) and
for categories named like containers (:data:`HOLLOW_WORDS`, matched as whole words of the
category name, plural ``s`` ignored: ``coffee_mug``, ``Bowls``); ``False`` for the other
solid kinds; ``None`` (unknown) otherwise.
"""

from __future__ import annotations

import re
from typing import Any, Mapping, Optional, Tuple

__all__ = ["HOLLOW_KINDS", "HOLLOW_WORDS", "object_volume", "is_hollow", "read_object"]

#: Built-in solid kinds with a hollow (a cavity or an open inside).
HOLLOW_KINDS = frozenset({"tube", "cup", "bowl", "shell"})

#: Category words of objects that are hollow in the sense of the thickness (the inside
#: does not count): containers and vessels.
HOLLOW_WORDS = frozenset({"mug", "cup", "bowl", "container", "vase", "pot", "jar", "bucket",
                          "basket", "pitcher", "pan", "glass", "teapot", "kettle", "bin"})

_WORD = re.compile(r"[A-Za-z]+")


def object_volume(stats: Optional[Mapping[str, Any]]) -> Tuple[Optional[float], Optional[str]]:
    """The object's volume in world units and how it is known (see the module docstring).

    Parameters
    ----------
    stats : mapping or None
        Mesh statistics (``LoadedMesh.stats``, stored as ``json["mesh"]``).

    Returns
    -------
    (volume, method) : (float, str) or (None, None)
    """
    stats = stats or {}
    solid = stats.get("solid")
    if isinstance(solid, Mapping) and solid.get("closed", True):
        v = solid.get("volume_reference")
        if isinstance(v, (int, float)) and v > 0:
            return float(v), "exact"
    v = stats.get("volume")
    if (isinstance(v, (int, float)) and v > 0 and stats.get("watertight")
            and stats.get("winding_consistent") and stats.get("bodies") == 1):
        return float(v), "mesh"
    return None, None


def is_hollow(category: Optional[str], stats: Optional[Mapping[str, Any]] = None
              ) -> Optional[bool]:
    """Whether the object is hollow: True, False, or None when not known."""
    solid = (stats or {}).get("solid")
    if isinstance(solid, Mapping) and solid.get("kind"):
        return str(solid["kind"]) in HOLLOW_KINDS
    if category:
        words = {w.lower() for w in _WORD.findall(str(category))}
        words |= {w[:-1] for w in words if w.endswith("s") and len(w) > 3}
        if words & HOLLOW_WORDS:
            return True
    return None


def read_object(meta: Optional[Mapping[str, Any]]) -> dict:
    """Category, extents, volume and hollowness of a sample's object from its JSON metadata.

    Reads ``json["object"]`` (``extents_world``, ``volume_world``, ``hollow``) and, for shards
    written before ``volume_world``/``hollow`` existed, applies :func:`object_volume` and
    :func:`is_hollow` to ``json["mesh"]``.

    Returns
    -------
    dict with ``category`` (str or None), ``extents`` ((3,) tuple of float or None),
    ``volume`` (float or None), ``hollow`` (bool or None).
    """
    meta = meta or {}
    obj = meta.get("object") if isinstance(meta.get("object"), Mapping) else {}
    category = meta.get("category")
    category = None if category is None else str(category)
    ext = obj.get("extents_world")
    extents = None
    if isinstance(ext, (list, tuple)) and len(ext) == 3 and all(
            isinstance(e, (int, float)) and e > 0 for e in ext):
        extents = tuple(float(e) for e in ext)
    if "volume_world" in obj:
        volume = obj["volume_world"]
        volume = float(volume) if isinstance(volume, (int, float)) and volume > 0 else None
    else:
        volume = object_volume(meta.get("mesh"))[0]
    hollow = obj["hollow"] if "hollow" in obj else is_hollow(category, meta.get("mesh"))
    return {"category": category, "extents": extents, "volume": volume,
            "hollow": None if hollow is None else bool(hollow)}
