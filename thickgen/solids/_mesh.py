"""Tessellation and appearance of the built-in solids.

Surfaces of revolution are meshed by revolving profile polylines (see
:func:`._geometry.sample_profile`) about the Y axis with ``segments`` vertices per ring.
Ring radii are multiplied by ``2 / (1 + cos(pi / segments))`` so that the polygon around the
axis straddles the circle (chord midpoints as far inside as the vertices are outside),
which halves the worst deviation from the analytic surface. Every vertex is shared, so the
meshes are watertight and consistently wound with outward normals.

Textures use a planar projection (UV = a linear function of position), so no UV seam
splits a vertex: the textured mesh stays watertight as it is.
"""

from __future__ import annotations

import math
from typing import List, Sequence, Tuple

import numpy as np
import trimesh
from PIL import Image

TEXTURES = ("plain", "checker", "stripes")


def ring_factor(segments: int) -> float:
    """Radius factor that makes a regular ``segments``-gon straddle its circle."""
    return 2.0 / (1.0 + math.cos(math.pi / segments))


def ring_deviation(radius: float, segments: int) -> float:
    """Largest distance between the straddled ``segments``-gon and its circle."""
    c = math.cos(math.pi / segments)
    return radius * (1.0 - c) / (1.0 + c)


def revolve(polylines: Sequence[Tuple[np.ndarray, bool]], segments: int) -> trimesh.Trimesh:
    """Revolve profile polylines about +Y.

    Parameters
    ----------
    polylines : list of ((k, 2) float64 ``(r, y)`` points, closed bool)
        Material to the left of the direction of travel. Points with ``r == 0`` become
        single pole vertices (only at the ends of open chains).
    segments : int
        Vertices per ring.

    Returns
    -------
    trimesh.Trimesh (process=False), outward normals.
    """
    theta = 2.0 * math.pi * np.arange(segments) / segments
    cos_t, sin_t = np.cos(theta), np.sin(theta)
    fac = ring_factor(segments)
    verts: List[np.ndarray] = []
    faces: List[np.ndarray] = []
    count = 0
    j = np.arange(segments)
    jn = (j + 1) % segments
    for pts, closed in polylines:
        index = []  # per profile point: int (pole) or (segments,) array (ring)
        for r, y in pts:
            if r == 0.0:
                verts.append(np.array([[0.0, y, 0.0]]))
                index.append(count)
                count += 1
            else:
                rr = r * fac
                verts.append(np.stack([rr * cos_t, np.full(segments, y), rr * sin_t], 1))
                index.append(count + j)
                count += segments
        n = len(pts)
        pairs = [(i, i + 1) for i in range(n - 1)]
        if closed:
            pairs.append((n - 1, 0))
        for a, b in pairs:
            ia, ib = index[a], index[b]
            pole_a, pole_b = np.isscalar(ia), np.isscalar(ib)
            if pole_a and pole_b:
                continue
            if pole_a:
                faces.append(np.stack([np.full(segments, ia), ib[j], ib[jn]], 1))
            elif pole_b:
                faces.append(np.stack([ia[j], np.full(segments, ib), ia[jn]], 1))
            else:
                faces.append(np.stack([ia[j], ib[j], ib[jn]], 1))
                faces.append(np.stack([ia[j], ib[jn], ia[jn]], 1))
    v = np.concatenate(verts, axis=0)
    f = np.concatenate(faces, axis=0).astype(np.int64)
    return trimesh.Trimesh(vertices=v, faces=f, process=False)


def box_mesh(half_extents) -> trimesh.Trimesh:
    """12-triangle box (exact: its faces are the analytic faces)."""
    a, b, c = half_extents
    m = trimesh.creation.box(extents=(2 * a, 2 * b, 2 * c))
    return trimesh.Trimesh(vertices=np.asarray(m.vertices, dtype=np.float64),
                           faces=np.asarray(m.faces, dtype=np.int64), process=False)


def random_color(rng: np.random.Generator) -> np.ndarray:
    """(4,) uint8 opaque RGBA with moderate saturation and value."""
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(0.25, 0.9)
    v = rng.uniform(0.35, 0.95)
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]
    return np.array([*(np.round(np.array(rgb) * 255)), 255], dtype=np.uint8)


def pale_color(rng: np.random.Generator) -> np.ndarray:
    """(4,) uint8 opaque RGBA of a pale object: white, off-white or a faint tint
    (saturation 0-0.15, value 0.85-1), as white plastic, porcelain and paper are."""
    h = rng.uniform(0.0, 1.0)
    s = rng.uniform(0.0, 0.15)
    v = rng.uniform(0.85, 1.0)
    rgb = v * (1.0 - s * np.clip(np.abs((h * 6.0 + np.array([0.0, 4.0, 2.0])) % 6.0 - 3.0)
                                 - 1.0, 0.0, 1.0))
    return np.array([*np.round(rgb * 255), 255], dtype=np.uint8)


def texture_image(kind: str, color: np.ndarray, rng: np.random.Generator,
                  size: int = 256) -> Image.Image:
    """A procedural RGB texture: ``checker`` (k x k squares) or ``stripes`` (k bands)."""
    other = random_color(rng)[:3].astype(np.float64)
    base = color[:3].astype(np.float64)
    k = int(rng.integers(3, 13))
    u = (np.arange(size) + 0.5) / size
    if kind == "checker":
        cells = (np.floor(u * k)[None, :] + np.floor(u * k)[:, None]) % 2
    elif kind == "stripes":
        cells = np.broadcast_to((np.floor(u * k) % 2)[None, :], (size, size))
    else:
        raise ValueError(f"unknown texture {kind!r}; expected one of {TEXTURES}")
    img = np.where(cells[..., None] > 0, other, base)
    return Image.fromarray(np.clip(np.round(img), 0, 255).astype(np.uint8), mode="RGB")


def apply_visuals(mesh: trimesh.Trimesh, color: np.ndarray, texture: str,
                  rng: np.random.Generator, half_extents) -> None:
    """Give ``mesh`` its colour (``plain``) or a planar-projected procedural texture."""
    if texture == "plain":
        mesh.visual = trimesh.visual.ColorVisuals(
            mesh, vertex_colors=np.tile(color, (len(mesh.vertices), 1)))
        return
    img = texture_image(texture, color, rng)
    # projection axes: a random orthonormal pair; UV in [0, 1] over the bounding sphere
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    radius = float(np.linalg.norm(half_extents)) * 1.01
    uv = 0.5 + (np.asarray(mesh.vertices) @ q[:, :2]) / (2.0 * radius)
    material = trimesh.visual.material.PBRMaterial(
        baseColorTexture=img, baseColorFactor=[255, 255, 255, 255], metallicFactor=0.0,
        roughnessFactor=float(rng.uniform(0.4, 0.9)))
    mesh.visual = trimesh.visual.TextureVisuals(uv=uv, material=material)
