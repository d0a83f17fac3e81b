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
           "shrink_texture", "MAX_TEXTURE_SIZE"]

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
    fn = np.asarray(part.face_normals, dtype=np.float64)
    flat = np.repeat(fn, 3, axis=0)
    if shading == "flat":
        shared = np.zeros(len(flat), bool)
        out = flat
    else:
        vn = np.asarray(part.vertex_normals, dtype=np.float64)[part.faces].reshape(-1, 3)
        if shading == "smooth":
            shared = np.ones(len(flat), bool)
        else:
            shared = np.einsum("ij,ij->i", vn, flat) >= np.cos(np.radians(AUTO_CREASE_DEG))
        out = np.where(shared[:, None], vn, flat)
    out = out.astype(np.float32)
    return (out, shared) if return_shared else out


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
    every edge in exactly two faces, which walk it in opposite directions. One sort of int64
    edge keys (trimesh groups hashed rows: 243 against 36 ms at 262k faces)."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    a = f.ravel()  # the edges (f0, f1), (f1, f2), (f2, f0), as trimesh lists them
    b = f[:, [1, 2, 0]].ravel()
    n = int(f.max()) + 1
    key = np.minimum(a, b) * n + np.maximum(a, b)
    order = np.argsort(key)
    s = key[order]
    if len(s) % 2 or not np.array_equal(s[0::2], s[1::2]):
        return False  # an edge in an odd number of faces
    if np.any(s[2::2] == s[1:-1:2]):
        return False  # an edge in four or more faces
    # opposite directions: the second face starts the edge where the first one ends
    return bool(np.array_equal(b[order[0::2]], a[order[1::2]]))


def _is_closed_outward(part: trimesh.Trimesh) -> bool:
    """Watertight, consistently wound, positive volume (outward normals)."""
    try:
        return bool(_closed_and_consistent(part.faces) and _signed_volume(part) > 0)
    except Exception:  # degenerate geometry: render it two-sided
        return False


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
    primitives, looks = [], []
    all_v, all_f, offset = [], [], 0
    for part in parts:
        # back faces of a closed, outward-oriented part are never seen from outside: cull
        # them (halves the shading work) even when rendering two-sided
        cull = (not two_sided) or _is_closed_outward(part)
        look = part_look(part, source_color, palette_color)
        looks.append(look)
        faces = np.asarray(part.faces)
        verts = np.asarray(part.vertices, dtype=np.float64)
        corner_vertex = faces.ravel()
        normals, shared = _corner_normals(part, shading, return_shared=True)
        if look.origin == "face":
            shared = np.zeros_like(shared)  # each face has its own colour
        # one GPU vertex per (vertex, smooth normal); crease corners get their own
        key = np.where(shared, corner_vertex, len(verts) + np.arange(len(corner_vertex)))
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        src = corner_vertex[first]
        positions = verts[src].astype(np.float32)
        normals = normals[first]
        indices = inverse.reshape(-1, 3).astype(np.uint32)
        texcoords = color_0 = None
        texture = None
        factor = np.ones(3)
        if look.origin == "texture":
            texcoords = look.uv[src].astype(np.float32)
            texture = look.image
            factor = look.factor
        elif look.origin == "vertex":
            c = look.vertex_colors[src]
            color_0 = np.hstack([srgb_to_shader_linear(c), np.ones((len(c), 1))]).astype(np.float32)
        elif look.origin == "face":
            c = look.face_colors[first // 3]
            color_0 = np.hstack([srgb_to_shader_linear(c), np.ones((len(c), 1))]).astype(np.float32)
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
        primitives.append(pyrender.Primitive(positions=positions, normals=normals,
                                             texcoord_0=texcoords, color_0=color_0,
                                             indices=indices, material=material))
        all_v.append(verts)
        all_f.append(faces + offset)
        if not cull:  # the depth pass culls back faces: give it both windings
            all_f.append(faces[:, ::-1] + offset)
        offset += len(verts)
    v = np.concatenate(all_v).astype(np.float32)
    f = np.concatenate(all_f)
    depth_mesh = pyrender.Mesh([pyrender.Primitive(positions=v, indices=f.astype(np.uint32))])
    return pyrender.Mesh(primitives), depth_mesh, looks
