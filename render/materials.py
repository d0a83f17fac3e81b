"""From trimesh meshes with their visuals to pyrender primitives (used by :mod:`render.rgb`).

What is taken from a mesh part, in order of precedence:

1. a texture: ``trimesh.visual.TextureVisuals`` with UVs and an image
   (``SimpleMaterial.image`` or ``PBRMaterial.baseColorTexture``);
2. colours: per-vertex or per-face ``ColorVisuals``, else the material's own colour
   (``SimpleMaterial.diffuse``, ``PBRMaterial.baseColorFactor``), used too when a
   material's texture is missing;
3. the source colour (e.g. ``Solid.color``), else the palette colour of the scene options.

trimesh's placeholder grey ``[102, 102, 102, 255]`` counts as "no colour".

Colours are sRGB; pyrender's shader applies ``pow(c, 1 / 2.2)`` to its linear output, so
colours are handed over as ``c ** 2.2`` and a surface under unit white ambient light shows
exactly its colour; textures are decoded with ``t ** 2.2`` by the patched shader of
:mod:`render.rgb`, so they show their texel values too.  Alpha is dropped
everywhere (materials are opaque) so that the alpha channel of a render is pure coverage.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import List, Optional, Sequence, Tuple

import numpy as np
import trimesh

log = logging.getLogger(__name__)

__all__ = ["as_parts", "PartLook", "part_look", "build_pyrender_meshes", "srgb_to_shader_linear",
           "shrink_texture", "MAX_TEXTURE_SIZE", "is_closed_outward", "share_vertices",
           "CLOSED_OUTWARD_KEY"]

#: trimesh's placeholder colour for meshes without colour information.
TRIMESH_DEFAULT_COLOR = (102, 102, 102, 255)

#: Largest texture side uploaded (bigger textures are downscaled, keeping memory bounded):
#: the one texture limit; ``thickgen`` shrinks with :func:`shrink_texture` at load.
MAX_TEXTURE_SIZE = 2048

SHADINGS = ("auto", "smooth", "flat")

#: Crease angle for ``shading='auto'``: corners whose smooth normal deviates more than this
#: from the face normal are shaded flat (box edges stay sharp, spheres are smooth).
AUTO_CREASE_DEG = 35.0


def srgb_to_shader_linear(color) -> np.ndarray:
    """sRGB colour(s) in [0, 1] -> values pyrender's ``pow(1/2.2)`` output maps back to them."""
    c = np.clip(np.asarray(color, dtype=np.float64), 0.0, 1.0)
    return c ** 2.2


def _as_unit_rgb(color, what: str) -> np.ndarray:
    c = np.asarray(color, dtype=np.float64).ravel()
    if c.size not in (3, 4) or not np.all(np.isfinite(c)):
        raise ValueError(f"{what} must be an RGB(A) colour, got {color!r}")
    if np.issubdtype(np.asarray(color).dtype, np.integer) or c.max() > 1.0:
        c = c / 255.0
    return np.clip(c[:3], 0.0, 1.0)


def as_parts(obj) -> Tuple[List[trimesh.Trimesh], Optional[np.ndarray]]:
    """Normalise the accepted mesh inputs to a list of Trimesh parts.

    Accepted: a ``trimesh.Trimesh``; a list/tuple of them (e.g. one per material); a
    ``trimesh.Scene`` (its geometry with the scene graph's transforms applied); any object
    with a ``.mesh`` attribute holding one of those (``Solid``, ``LoadedMesh``), whose
    ``.color`` (if present) becomes the source colour.

    Returns
    -------
    parts : list of trimesh.Trimesh
        Non-empty parts (parts without faces are dropped).
    source_color : (3,) float64 in [0, 1] or None
    """
    source_color = None
    if not isinstance(obj, (trimesh.Trimesh, trimesh.Scene, list, tuple)) and hasattr(obj, "mesh"):
        color = getattr(obj, "color", None)
        if color is not None:
            source_color = _as_unit_rgb(color, f"{type(obj).__name__}.color")
        obj = obj.mesh
    if isinstance(obj, trimesh.Scene):
        items = obj.dump(concatenate=False)
    elif isinstance(obj, trimesh.Trimesh):
        items = [obj]
    elif isinstance(obj, (list, tuple)):
        items = list(obj)
    else:
        raise TypeError("render_rgb expects a trimesh.Trimesh, a list of them, a trimesh.Scene "
                        f"or an object with a .mesh attribute, got {type(obj).__name__}")
    parts = []
    for i, m in enumerate(items):
        if not isinstance(m, trimesh.Trimesh):
            # a Scene may hold paths or point clouds: they have no surface to render
            log.debug("skipping non-triangle geometry %d (%s)", i, type(m).__name__)
            continue
        if len(m.faces) == 0:
            continue
        if not np.all(np.isfinite(m.vertices)):
            raise ValueError(f"mesh part {i} has NaN or infinite vertices")
        parts.append(m)
    if not parts:
        raise ValueError("nothing to render: the mesh has no triangles")
    return parts, source_color


@dataclass(frozen=True, eq=False)
class PartLook:
    """What a part looks like: exactly one of the fields describes its colour.

    Attributes
    ----------
    image : PIL.Image.Image or None
        RGB texture (with ``uv``).
    uv : (n_vertices, 2) float or None
    factor : (3,) float or None
        sRGB multiplier of the texture (PBR ``baseColorFactor``), or the uniform colour.
    vertex_colors : (n_vertices, 3) float or None
        sRGB in [0, 1].
    face_colors : (n_faces, 3) float or None
    origin : str
        Where the colour came from: 'texture', 'vertex', 'face', 'material', 'source',
        'palette'.
    """

    origin: str
    image: object = None
    uv: Optional[np.ndarray] = None
    factor: Optional[np.ndarray] = None
    vertex_colors: Optional[np.ndarray] = None
    face_colors: Optional[np.ndarray] = None


def _is_placeholder(rgba) -> bool:
    if rgba is None:
        return True
    a = np.asarray(rgba).ravel()
    if a.size < 3:
        return True
    if np.issubdtype(a.dtype, np.floating) and a.max() <= 1.0:
        a = np.round(a * 255)
    return bool(np.all(a[:3].astype(int) == TRIMESH_DEFAULT_COLOR[:3]))


def _material_color(mat) -> Optional[np.ndarray]:
    """The uniform colour of a trimesh material, or None when it has none of its own."""
    color = None
    if isinstance(mat, trimesh.visual.material.PBRMaterial):
        color = mat.baseColorFactor
    elif isinstance(mat, trimesh.visual.material.SimpleMaterial):
        color = mat.diffuse
    if color is None or _is_placeholder(color):
        return None
    return _as_unit_rgb(color, "material colour")


def _material_image(mat):
    image = None
    if isinstance(mat, trimesh.visual.material.PBRMaterial):
        image = mat.baseColorTexture
    elif isinstance(mat, trimesh.visual.material.SimpleMaterial):
        image = mat.image
    return image


def _prepare_image(image):
    from PIL import Image

    if isinstance(image, np.ndarray):
        arr = image
        if np.issubdtype(arr.dtype, np.floating):
            arr = np.clip(arr * 255.0, 0, 255).astype(np.uint8)
        image = Image.fromarray(arr.astype(np.uint8))
    if not isinstance(image, Image.Image):
        return None
    if image.width == 0 or image.height == 0:
        return None
    return shrink_texture(image.convert("RGB"))


def shrink_texture(image, max_side: Optional[int] = None):
    """A texture no larger than ``max_side`` (default and upper limit:
    :data:`MAX_TEXTURE_SIZE`) on either side: the one place textures are shrunk.

    Parameters
    ----------
    image : PIL.Image.Image

    Returns
    -------
    PIL.Image.Image
        ``image`` itself when it fits; else an RGB copy (alpha is dropped: materials are
        opaque) resized bilinearly, keeping the aspect ratio.
    """
    from PIL import Image

    limit = MAX_TEXTURE_SIZE if max_side is None else min(int(max_side), MAX_TEXTURE_SIZE)
    if limit < 1:
        raise ValueError(f"max_side must be >= 1, got {max_side}")
    side = max(image.width, image.height)
    if side <= limit:
        return image
    s = limit / side
    return image.convert("RGB").resize(
        (max(1, round(image.width * s)), max(1, round(image.height * s))), Image.BILINEAR)


def part_look(part: trimesh.Trimesh, source_color, palette_color) -> PartLook:
    """Decide how a part is coloured (see the module docstring for the precedence)."""
    visual = part.visual
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        mat = getattr(visual, "material", None)
        uv = getattr(visual, "uv", None)
        image = _prepare_image(_material_image(mat)) if mat is not None else None
        if image is not None and uv is not None and len(uv) == len(part.vertices):
            factor = np.ones(3)
            if isinstance(mat, trimesh.visual.material.PBRMaterial):
                f = _material_color(mat)
                if f is not None:  # glTF: the factor multiplies the texture
                    factor = f
            # OBJ/MTL (SimpleMaterial): the texture replaces Kd, as common viewers do
            return PartLook("texture", image=image, uv=np.asarray(uv, dtype=np.float64),
                            factor=factor)
        color = _material_color(mat) if mat is not None else None
        if color is not None:
            return PartLook("material", factor=color)
    elif kind == "vertex":
        vc = np.asarray(visual.vertex_colors)
        if len(vc) == len(part.vertices):
            return PartLook("vertex", vertex_colors=vc[:, :3].astype(np.float64) / 255.0)
    elif kind == "face":
        fc = np.asarray(visual.face_colors)
        if len(fc) == len(part.faces):
            return PartLook("face", face_colors=fc[:, :3].astype(np.float64) / 255.0)
    if source_color is not None:
        return PartLook("source", factor=np.asarray(source_color, dtype=np.float64))
    return PartLook("palette", factor=np.asarray(palette_color, dtype=np.float64))


def _corner_normals(part: trimesh.Trimesh, shading: str, return_shared: bool = False):
    """Normals per triangle corner.

    Returns
    -------
    normals : (n_faces * 3, 3) float32
    shared : (n_faces * 3,) bool, only with ``return_shared``
        Corners that use their vertex's smooth normal (and may share one GPU vertex).
    """
    shared = _shared_corners(part, shading)
    fn = np.asarray(part.face_normals, dtype=np.float64)
    flat = np.repeat(fn, 3, axis=0)
    if shading != "flat":
        vn = np.asarray(part.vertex_normals, dtype=np.float64)[part.faces].reshape(-1, 3)
        flat = np.where(shared[:, None], vn, flat)
    out = flat.astype(np.float32)
    return (out, shared) if return_shared else out


def _shared_corners(part: trimesh.Trimesh, shading: str) -> np.ndarray:
    """(n_faces * 3,) bool: the corners shaded with their vertex's smooth normal -- none
    when flat, all when smooth, with ``'auto'`` those whose smooth normal is within
    :data:`AUTO_CREASE_DEG` of the face normal."""
    n = 3 * len(part.faces)
    if shading == "flat":
        return np.zeros(n, bool)
    if shading == "smooth":
        return np.ones(n, bool)
    vn = np.asarray(part.vertex_normals, dtype=np.float64)[part.faces].reshape(-1, 3)
    flat = np.repeat(np.asarray(part.face_normals, dtype=np.float64), 3, axis=0)
    return np.einsum("ij,ij->i", vn, flat) >= np.cos(np.radians(AUTO_CREASE_DEG))


def share_vertices(corner_vertex: np.ndarray, shared: np.ndarray, n_vertices: int):
    """GPU vertices of a part: one per mesh vertex used by a shared corner, one per other
    corner -- ``np.unique`` of the keys ``vertex if shared else n_vertices + corner``
    without its sort (the same arrays: vertices ascending, then the other corners in order).

    Parameters
    ----------
    corner_vertex : (n_corners,) int
        The vertex of each triangle corner (``faces.ravel()``).
    shared : (n_corners,) bool
    n_vertices : int

    Returns
    -------
    first : (n_gpu,) int64
        The first corner of each GPU vertex.
    inverse : (n_corners,) int64
        The GPU vertex of each corner.
    """
    corner_vertex = np.asarray(corner_vertex, dtype=np.int64)
    shared = np.asarray(shared, dtype=bool)
    n = len(corner_vertex)
    corners = np.arange(n, dtype=np.int64)
    first_of = np.full(int(n_vertices), n, dtype=np.int64)
    np.minimum.at(first_of, corner_vertex[shared], corners[shared])
    used = first_of < n
    rank = np.cumsum(used) - 1
    crease = corners[~shared]
    inverse = np.empty(n, dtype=np.int64)
    inverse[shared] = rank[corner_vertex[shared]]
    inverse[crease] = int(used.sum()) + np.arange(len(crease), dtype=np.int64)
    return np.concatenate([first_of[used], crease]), inverse


#: Key of the cull test's answer in a part's trimesh cache, which trimesh clears whenever
#: the vertices or faces change (``thickgen``'s mesh cache stores it with the part).
CLOSED_OUTWARD_KEY = "thickgen_closed_outward"


def _signed_volume(part: trimesh.Trimesh) -> float:
    """Enclosed volume of a closed mesh, positive for outward normals: the sum of the signed
    tetrahedra (origin, v0, v1, v2), ``v0 . (v1 - v0) x (v2 - v1) / 6``. trimesh's ``volume``
    gives the same number through the whole inertia integral (``mass_properties``), ~10x
    slower: 0.4 s at 262k faces. The corners and cross products are trimesh's cached
    ``triangles`` / ``triangles_cross``, which the face normals reuse."""
    tri = np.asarray(part.triangles, dtype=np.float64)
    return float(np.einsum("ij,ij->", tri[:, 0], np.asarray(part.triangles_cross))) / 6.0


def _closed_and_consistent(faces: np.ndarray) -> bool:
    """trimesh's ``is_watertight and is_winding_consistent`` of a mesh with ``faces`` (m, 3):
    every edge in exactly two faces, which walk it in opposite directions. One plain sort of
    int64 keys ``2 * edge + (walked from the larger vertex)``: a pair of one edge must be
    ``2e, 2e + 1``, or ``2e, 2e`` for an edge from a vertex to itself (trimesh groups hashed
    rows: 243 against ~15 ms at 262k faces)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    a = f.ravel()  # the edges (f0, f1), (f1, f2), (f2, f0), as trimesh lists them
    b = f[:, [1, 2, 0]].ravel()
    n = int(f.max()) + 1
    edge = np.minimum(a, b) * n + np.maximum(a, b)
    s = np.sort(2 * edge + (a > b))
    if len(s) % 2:
        return False
    lo, hi = s[0::2], s[1::2]
    if not np.array_equal(lo >> 1, hi >> 1):
        return False  # an edge in an odd number of faces
    if np.any((s[2::2] >> 1) == (s[1:-1:2] >> 1)):
        return False  # an edge in four or more faces
    # opposite directions: (2e, 2e + 1); an edge (v, v) is the same both ways
    return not bool(np.any((hi == lo) & ((lo >> 1) % (n + 1) != 0)))


def _is_closed_outward(part: trimesh.Trimesh) -> bool:
    """Watertight, consistently wound, positive volume (outward normals)."""
    try:
        return bool(_closed_and_consistent(part.faces) and _signed_volume(part) > 0)
    except Exception:  # degenerate geometry: render it two-sided
        return False


def is_closed_outward(part: trimesh.Trimesh) -> bool:
    """Watertight, consistently wound, positive volume: its back faces are never seen from
    outside. Kept in the part's trimesh cache under :data:`CLOSED_OUTWARD_KEY` (like
    trimesh's own properties: dropped when the geometry changes)."""
    cache = getattr(part, "_cache", None)
    known = cache[CLOSED_OUTWARD_KEY] if cache is not None else None
    if known is not None:
        return bool(known)
    answer = _is_closed_outward(part)
    if cache is not None:
        cache[CLOSED_OUTWARD_KEY] = answer
    return answer


def _gpu_geometry(part: trimesh.Trimesh, look: PartLook, shading: str):
    """Indexed GPU arrays of a part: ``(src, first, positions (k, 3) float32, normals (k, 3)
    float32, indices (m, 3) uint32)``; ``src`` is the mesh vertex and ``first`` the first
    corner of each GPU vertex. Vertices are shared where the normal is smooth and split at
    creases (and per face for face colours)."""
    corner_vertex = np.asarray(part.faces).ravel()
    smooth = _shared_corners(part, shading)
    # face colours: one GPU vertex per corner (each face has its own colour), still smooth
    shared = np.zeros_like(smooth) if look.origin == "face" else smooth
    first, inverse = share_vertices(corner_vertex, shared, len(part.vertices))
    src = corner_vertex[first]
    positions = np.asarray(part.vertices, dtype=np.float64)[src].astype(np.float32)
    normals = np.empty((len(first), 3), dtype=np.float32)
    sm = smooth[first]
    if sm.any():
        normals[sm] = np.asarray(part.vertex_normals, dtype=np.float64)[src[sm]]
    normals[~sm] = np.asarray(part.face_normals, dtype=np.float64)[first[~sm] // 3]
    return src, first, positions, normals, inverse.reshape(-1, 3).astype(np.uint32)


def _with_alpha(srgb: np.ndarray) -> np.ndarray:
    """(k, 4) float32 shader colours of (k, 3) sRGB ones, alpha 1."""
    return np.hstack([srgb_to_shader_linear(srgb), np.ones((len(srgb), 1))]).astype(np.float32)


def _color_primitive(part, look: PartLook, shading: str, cull: bool, roughness: float,
                     metallic: float):
    """The pyrender primitive of one part: its GPU geometry, colours and material."""
    import pyrender

    src, first, positions, normals, indices = _gpu_geometry(part, look, shading)
    texcoords = color_0 = texture = None
    factor = np.ones(3)
    if look.origin == "texture":
        texcoords = look.uv[src].astype(np.float32)
        texture = look.image
        factor = look.factor
    elif look.origin == "vertex":
        color_0 = _with_alpha(look.vertex_colors[src])
    elif look.origin == "face":
        color_0 = _with_alpha(look.face_colors[first // 3])
    else:
        factor = look.factor
    material = pyrender.MetallicRoughnessMaterial(
        baseColorFactor=np.append(srgb_to_shader_linear(factor), 1.0),
        baseColorTexture=texture,
        metallicFactor=float(metallic),
        roughnessFactor=float(roughness),
        alphaMode="OPAQUE",
        doubleSided=not cull,
    )
    return pyrender.Primitive(positions=positions, normals=normals, texcoord_0=texcoords,
                              color_0=color_0, indices=indices, material=material)


def _depth_mesh(parts: Sequence[trimesh.Trimesh], culled: Sequence[bool]):
    """Positions only, all parts in one primitive; parts that are not culled get both
    windings (the depth pass culls back faces)."""
    import pyrender

    all_v, all_f, offset = [], [], 0
    for part, cull in zip(parts, culled):
        faces = np.asarray(part.faces)
        all_v.append(np.asarray(part.vertices, dtype=np.float64))
        all_f.append(faces + offset)
        if not cull:
            all_f.append(faces[:, ::-1] + offset)
        offset += len(part.vertices)
    v = np.concatenate(all_v).astype(np.float32)
    f = np.concatenate(all_f)
    return pyrender.Mesh([pyrender.Primitive(positions=v, indices=f.astype(np.uint32))])


def build_pyrender_meshes(parts: Sequence[trimesh.Trimesh], source_color, palette_color,
                          two_sided: bool = True, shading: str = "auto",
                          roughness: float = 0.7, metallic: float = 0.0):
    """Build the pyrender meshes of a render.

    Parameters
    ----------
    parts : list of trimesh.Trimesh
    source_color, palette_color : (3,) float in [0, 1] or None
    two_sided : bool
        Render back faces too (``doubleSided``; the depth mesh then holds both windings),
        except for closed outward-oriented parts, whose back faces are never visible.
    shading : {'auto', 'smooth', 'flat'}
    roughness, metallic : float
        PBR parameters of every material.

    Returns
    -------
    color_mesh : pyrender.Mesh
        One indexed primitive per part; vertices are shared where the normal is smooth
        and split at creases (and per face for face colours).
    depth_mesh : pyrender.Mesh
        Positions only (for the single-sample depth pass).
    looks : list of PartLook
    """
    from .gl import setup_headless_gl

    setup_headless_gl()
    import pyrender

    if shading not in SHADINGS:
        raise ValueError(f"shading must be one of {SHADINGS}, got {shading!r}")
    looks = [part_look(part, source_color, palette_color) for part in parts]
    # back faces of a closed, outward-oriented part are never seen from outside: cull
    # them (halves the shading work) even when rendering two-sided
    culled = [(not two_sided) or is_closed_outward(part) for part in parts]
    primitives = [_color_primitive(part, look, shading, cull, roughness, metallic)
                  for part, look, cull in zip(parts, looks, culled)]
    return pyrender.Mesh(primitives), _depth_mesh(parts, culled), looks
