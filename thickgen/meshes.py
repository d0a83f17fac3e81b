"""Loading and preparing mesh files for the tracer and the renderer.

One job: turn a file (OBJ with MTL and textures, GLB/GLTF, PLY, STL, OFF) or
an in-memory mesh into a :class:`LoadedMesh`:

* ``render_meshes`` -- one ``trimesh.Trimesh`` **per material**, in the
  normalised frame, each with its visuals (``TextureVisuals`` with a
  ``PBRMaterial`` and UVs, ``ColorVisuals`` with vertex colours, or none).
  pyrender needs one primitive per material: pass the list to
  ``pyrender.Mesh.from_trimesh(render_meshes)``.
* ``mesh`` -- all parts concatenated into one ``Trimesh`` (vertex colours
  from each part's fallback colour; the same object as ``render_meshes[0]``
  when there is one part). ``face_part`` maps its faces to parts.
* ``trace_mesh`` -- positions only, duplicate vertices merged by position,
  index-degenerate faces removed: what Embree needs (cleaned by
  :mod:`render.cleaning`, the tracer's own functions).
* ``scale`` -- original units per normalised unit; ``transform`` -- the 4x4
  matrix from file coordinates to normalised coordinates (axis conversion,
  centring on the bounding-box centre, scaling to a unit bounding sphere).
* ``stats`` -- quality statistics (see :func:`mesh_stats`).

Bad input raises :class:`~thickgen.failures.MeshLoadError` naming the file
and the reason. See docs/sources.md for the conventions.
"""
from __future__ import annotations

import importlib.util
import logging
import os
import time
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import trimesh

from render.cleaning import (components, corner_columns, cross_columns, duplicate_faces,
                             edge_uses, merge_by_position, norm_columns, repeated_vertex_faces,
                             rows_distinct)
from render.materials import is_closed_outward

from .failures import MeshLoadError
from .mesh_io import (MESH_EXTENSIONS, PrepareOptions, TextureResolver, _Timeout, axis_matrix,
                      build_part, canonical_part, read_parts, time_limit)

__all__ = [
    "MESH_EXTENSIONS",
    "PrepareOptions",
    "LoadedMesh",
    "MeshLoadError",
    "TextureResolver",
    "read_parts",
    "prepare_parts",
    "load_mesh_file",
    "mesh_stats",
    "combine_parts",
    "build_part",
    "time_limit",
    "axis_matrix",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True, eq=False)
class LoadedMesh:
    """A prepared mesh (normalised: centred, unit bounding sphere, +Y up).

    Attributes
    ----------
    record : MeshRecord or None
        Where it came from (``None`` for a bare :func:`load_mesh_file`).
    mesh : trimesh.Trimesh
        All parts in one mesh, with vertex-colour (or the single part's) visuals.
    render_meshes : tuple of trimesh.Trimesh
        One mesh per material with its visuals, for pyrender.
    trace_mesh : trimesh.Trimesh
        Vertices (n, 3) float64 merged by position, faces (m, 3) int64.
    scale : float
        Original units per normalised unit (the bounding-sphere radius).
    transform : (4, 4) float64
        File coordinates -> normalised coordinates.
    stats : dict
        Quality statistics, JSON-serialisable.
    """

    record: Any
    mesh: trimesh.Trimesh
    render_meshes: Tuple[trimesh.Trimesh, ...]
    trace_mesh: trimesh.Trimesh
    scale: float
    transform: np.ndarray
    stats: Dict[str, Any] = field(default_factory=dict)

    @property
    def face_part(self) -> np.ndarray:
        """(len(mesh.faces),) int32: index into ``render_meshes`` per face of ``mesh``."""
        counts = [len(m.faces) for m in self.render_meshes]
        return np.repeat(np.arange(len(counts), dtype=np.int32), counts)

    @property
    def id(self) -> str:
        return getattr(self.record, "id", "")


# --------------------------------------------------------------------------- preparation

def _compact(vertices, faces, extra: Dict[str, np.ndarray]):
    """Drop unreferenced vertices (and their rows in per-vertex ``extra``)."""
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    if used.all():
        return vertices, faces, extra
    remap = np.cumsum(used) - 1
    return (vertices[used], remap[faces].astype(np.int64),
            {k: (v[used] if v is not None else None) for k, v in extra.items()})


def _edge_analysis(faces: np.ndarray, nverts: int) -> Tuple[int, int, bool]:
    """(open edges, non-manifold edges, winding consistent) of a face array.

    An edge is open when one face uses it, non-manifold when more than two
    do; winding is consistent when no directed edge is used twice (every
    shared edge is traversed in opposite directions by its faces).
    """
    if len(faces) == 0:
        return 0, 0, False
    uses, consistent = edge_uses(faces, nverts)
    return int(np.sum(uses == 1)), int(np.sum(uses > 2)), consistent


def mesh_stats(trace: trimesh.Trimesh, scale: float = 1.0,
               closed: bool = False) -> Dict[str, Any]:
    """Quality statistics of a position-merged mesh.

    Parameters
    ----------
    trace : trimesh.Trimesh
        Vertices (n, 3), faces (m, 3).
    scale : float
        Original units per unit of ``trace`` (for ``volume_original``).
    closed : bool
        Known to be closed and consistently wound (every edge in exactly two faces, which
        walk it in opposite directions, and no face with a repeated vertex): the edge
        analysis is skipped (its answer is known: no open or non-manifold edge, consistent).

    Returns a JSON-serialisable dict: ``faces``, ``vertices``,
    ``watertight`` (every edge shared by exactly two faces),
    ``winding_consistent``, ``bodies`` (face-connected components),
    ``open_edges``, ``nonmanifold_edges``, ``duplicate_faces``, ``area`` and
    ``volume`` (normalised units; ``volume`` only where watertight and
    consistently wound, else ``None``), ``volume_original`` (original units^3).
    """
    faces = np.asarray(trace.faces, dtype=np.int64)
    v = np.asarray(trace.vertices, dtype=np.float64)
    if closed and len(faces):
        open_edges, nonmanifold, consistent = 0, 0, True
    else:
        open_edges, nonmanifold, consistent = _edge_analysis(faces, len(v))
    watertight = bool(len(faces) > 0 and open_edges == 0 and nonmanifold == 0)
    # column by column (render.cleaning's face arithmetic: the bits of np.cross and
    # np.linalg.norm on (m, 3) rows, ~40 % faster at 262k faces)
    a, b, c = corner_columns(v, faces)
    cross = cross_columns([b[k] - a[k] for k in range(3)], [c[k] - a[k] for k in range(3)])
    area = float(0.5 * np.sum(norm_columns(cross)))
    volume = None
    if watertight and consistent:
        # summed as the (m, 3) rows of cross * a (the same order, hence the same bits)
        rows = np.empty((len(faces), 3))
        for k in range(3):
            np.multiply(cross[k], a[k], out=rows[:, k])
        volume = float(abs(np.sum(rows) / 6.0))
    return {
        "faces": int(len(faces)),
        "vertices": int(len(v)),
        "watertight": watertight,
        "winding_consistent": consistent,
        "bodies": int(components(faces, len(v)).max()) + 1 if len(faces) else 0,
        "open_edges": open_edges,
        "nonmanifold_edges": nonmanifold,
        "duplicate_faces": int(duplicate_faces(faces).sum()) if len(faces) else 0,
        "area": area,
        "volume": volume,
        "volume_original": None if volume is None else float(volume * scale ** 3),
    }


def _vertex_cluster(vertices, faces, max_faces):
    """Vertex-clustering decimation to at most ``max_faces`` faces."""
    edges = vertices[faces[:, [1, 2, 0]]] - vertices[faces]
    h = float(np.mean(np.linalg.norm(edges, axis=-1))) * np.sqrt(len(faces) / max_faces)
    h = max(h, 1e-9)
    for _ in range(60):
        keys = np.floor(vertices / h).astype(np.int64)
        _, inv, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inv = inv.ravel()
        sums = np.zeros((len(counts), 3))
        np.add.at(sums, inv, vertices)
        v = sums / counts[:, None]
        f = inv[faces]
        f = f[~repeated_vertex_faces(f)]
        f = f[~duplicate_faces(f)] if len(f) else f
        if len(f) <= max_faces:
            return v, f
        h *= 1.2
    return v, f


def _simplify(vertices, faces, max_faces) -> Tuple[np.ndarray, np.ndarray, str]:
    if importlib.util.find_spec("fast_simplification") is not None:
        m = trimesh.Trimesh(vertices, faces, process=False)
        m = m.simplify_quadric_decimation(face_count=max_faces)
        if 0 < len(m.faces) <= max_faces:
            return (np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64),
                    "quadric")
    v, f = _vertex_cluster(vertices, faces, max_faces)
    return v, f, "vertex_clustering"


def _merge_positions(vertices: np.ndarray, faces: np.ndarray, dedupe: bool):
    """The trace mesh: unused vertices dropped, vertices merged by position
    (:func:`render.cleaning.merge_by_position`, the tracer's own merge, so the statistics
    describe the topology it sees), faces with a repeated vertex dropped, with ``dedupe``
    faces repeating another's vertex set too, unused vertices dropped again.

    Returns ``(trimesh.Trimesh, faces with a repeated vertex, duplicate faces removed)``.
    """
    v, f, _ = _compact(np.asarray(vertices, dtype=np.float64), np.asarray(faces, np.int64), {})
    v, f = merge_by_position(v, f)
    repeated = repeated_vertex_faces(f)
    f = f[~repeated]
    dup_removed = 0
    if dedupe and len(f):
        dup = duplicate_faces(f)
        dup_removed = int(dup.sum())
        f = f[~dup]
    v, f, _ = _compact(v, f, {})
    return (trimesh.Trimesh(vertices=v, faces=f, process=False, validate=False),
            int(repeated.sum()), dup_removed)


def _closed_like(render: Sequence[trimesh.Trimesh], trace: trimesh.Trimesh) -> bool:
    """Whether the trace mesh is known to be closed and consistently wound: it has the faces
    of a single render part (nothing merged or removed) and that part is closed outward
    (:func:`render.materials.is_closed_outward`, which the cache entry and the renderer need
    anyway and keep in the part's trimesh cache). The trace mesh has no face with a repeated
    vertex, so the part's "every edge in two faces, walked in opposite directions" is
    :func:`mesh_stats`' edge analysis with no open or non-manifold edge, consistent."""
    return (len(render) == 1 and np.array_equal(render[0].faces, trace.faces)
            and is_closed_outward(render[0]))


def _relative_dependencies(path: str, files: Sequence[str]) -> List[str]:
    if not files or not os.path.isfile(path):
        return []
    base = os.path.dirname(os.path.abspath(path))
    return sorted({os.path.relpath(f, base).replace(os.sep, "/") for f in files})


def _texture_of(part: trimesh.Trimesh):
    return getattr(getattr(part.visual, "material", None), "baseColorTexture", None)


def combine_parts(render: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    """All render parts as one mesh (each part in its fallback colour).

    One part is returned as is (same object, visuals kept).
    """
    if len(render) == 1:
        return render[0]
    offsets = np.cumsum([0] + [len(r.vertices) for r in render[:-1]])
    faces = np.concatenate([np.asarray(r.faces, dtype=np.int64) + o
                            for r, o in zip(render, offsets)])
    vertices = np.concatenate([r.vertices for r in render])
    colours = np.concatenate([np.tile(np.asarray(r.metadata["fallback_color"], dtype=np.uint8),
                                      (len(r.vertices), 1)) for r in render])
    normals = np.concatenate([r.vertex_normals for r in render])
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals,
                           vertex_colors=colours, process=False, validate=False)
    mesh.metadata["visual_kind"] = "vertex"
    return mesh


def prepare_parts(parts: Sequence[trimesh.Trimesh], axes="y_up",
                  options: PrepareOptions = PrepareOptions(), path: str = "<memory>",
                  info: Optional[Dict[str, Any]] = None, record=None) -> LoadedMesh:
    """Normalise raw parts into a :class:`LoadedMesh`.

    Parameters
    ----------
    parts : list of trimesh.Trimesh
        Raw meshes in file coordinates, with visuals.
    axes : str or (3, 3) array
        Axis conversion to +Y up, -Z front (see :func:`axis_matrix`).
    options : PrepareOptions
    path : str
        For error messages.
    info : dict, optional
        From :func:`read_parts` (missing files are copied into ``stats``).
    """
    info = dict(info or {})
    missing = list(info.get("missing_files", []))
    rot = axis_matrix(axes)
    raw, nonfinite = _raw_parts(parts, options, path, missing)
    total_faces = sum(len(r[1]) for r in raw)
    over_limit = options.max_faces is not None and total_faces > options.max_faces
    if over_limit and options.face_limit == "skip":
        raise MeshLoadError(path, f"{total_faces} faces > max_faces {options.max_faces}",
                            stage="prepare")
    allv = np.concatenate([r[0] for r in raw]) @ rot.T
    centre, radius = _bounding_sphere(allv)
    if not np.isfinite(radius) or radius <= 0.0:
        raise MeshLoadError(path, "degenerate mesh: all vertices coincide", stage="prepare")

    stats: Dict[str, Any] = {}
    render = _render_parts(raw, rot, centre, radius)
    if over_limit:  # face_limit == "simplify"
        render, centre, radius, stats["simplified"] = _simplify_parts(
            render, options.max_faces, total_faces, centre, radius)
    transform = np.eye(4)
    transform[:3, :3] = rot / radius
    transform[:3, 3] = -centre / radius

    trace, degenerate, dup_removed = _merge_positions(*_concatenated(render),
                                                      options.remove_duplicate_faces)
    if len(trace.faces) == 0:
        raise MeshLoadError(path, "no non-degenerate faces", stage="prepare")
    mesh = combine_parts(render)
    stats.update(mesh_stats(trace, radius, closed=_closed_like(render, trace)))
    if not stats["area"] > 0.0:  # e.g. collinear vertices: nothing a ray can hit
        raise MeshLoadError(path, f"all {len(trace.faces)} faces have zero area", stage="prepare")
    stats.update(_render_stats(render))
    stats.update({
        "degenerate_faces_removed": int(degenerate),
        "duplicate_faces_removed": int(dup_removed),
        "nonfinite_vertices_dropped": int(nonfinite),
        "missing_files": sorted(set(missing)),
        "scale": radius,
        "center_original": [float(x) for x in centre],
        "extents_original": [float(x) for x in (allv.max(axis=0) - allv.min(axis=0))],
        "format": info.get("format", "memory"),
        "dependencies": _relative_dependencies(path, info.get("found_files", [])),
    })
    return LoadedMesh(record=record, mesh=mesh, render_meshes=tuple(render),
                      trace_mesh=trace, scale=radius, transform=transform, stats=stats)


def _raw_parts(parts, options: PrepareOptions, path: str, missing: List[str]):
    """The parts with faces as :func:`_raw_part` tuples, and the non-finite vertices
    dropped; a :class:`MeshLoadError` when no part has a face left."""
    raw, nonfinite = [], 0
    for p in parts:
        part, dropped = _raw_part(p, options, path, missing)
        nonfinite += dropped
        if part is not None:
            raw.append(part)
    if not raw:
        raise MeshLoadError(path, "zero vertices" if nonfinite == 0 else "no finite faces",
                            stage="prepare")
    return raw, nonfinite


def _render_parts(raw, rot, centre, radius) -> List[trimesh.Trimesh]:
    """One render part per raw part, in the normalised frame (rotated, centred, scaled to
    the unit sphere) with its visuals."""
    render = []
    for v, f, n, kind, data in raw:
        vn = (v @ rot.T - centre) / radius
        nn = None if n is None else n @ rot.T
        part = build_part(vn, f, nn, kind, data)
        if not data.get("per_face") and not _merge_keeps_all(part):
            # triangle soups (STL) and split OBJ vertices share positions: merge them
            # (UVs and file normals kept apart) so that pyrender shades smoothly
            part.merge_vertices()
        render.append(part)
    return render


def _merge_keeps_all(part: trimesh.Trimesh) -> bool:
    """Whether ``part.merge_vertices()`` would keep every vertex in place (then it only copies
    the arrays: ~55 ms at 131k vertices, against ~10 ms for this test).

    trimesh merges referenced vertices whose positions, rounded to ``tol.merge``'s digits
    (with UVs and normals, which only split groups further), are equal, and drops unreferenced
    ones: when every vertex is referenced and no two rounded positions are equal it changes
    nothing. The rounded rows are compared through a 64-bit hash
    (:func:`render.cleaning.rows_distinct`, one sort): distinct hashes
    are distinct rows; an equal pair (a shared position, or rarely two rows with one hash)
    answers False, and the merge runs.
    """
    v = np.asarray(part.vertices, dtype=np.float64)
    f = np.asarray(part.faces)
    if len(v) == 0 or len(f) == 0:
        return False
    used = np.zeros(len(v), dtype=bool)
    used[f.ravel()] = True
    if not used.all():
        return False
    digits = trimesh.util.decimal_to_digits(trimesh.tol.merge)
    return rows_distinct((v * 10 ** digits).round().astype(np.int64))  # trimesh's rounding


def _raw_part(p: trimesh.Trimesh, options: PrepareOptions, path: str, missing: List[str]):
    """One raw part as ``((v, f, normals, kind, data), nonfinite vertices)``: checked indices,
    canonical visuals, face colours unmerged to vertex colours, non-finite vertices dropped
    (or a :class:`MeshLoadError`), unused vertices compacted. The part is ``None`` when no
    face is left."""
    v = np.asarray(p.vertices, dtype=np.float64)
    f = np.asarray(p.faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0:
        return None, 0
    if f.min() < 0 or f.max() >= len(v):
        raise MeshLoadError(path, f"face index out of range (0..{len(v) - 1})", stage="prepare")
    kind, data = canonical_part(p, options, path, missing)
    normals = None
    cached = getattr(getattr(p, "_cache", None), "cache", {})
    if "vertex_normals" in cached:  # normals from the file (not recomputed)
        normals = np.asarray(cached["vertex_normals"], dtype=np.float64)
        if normals.shape != v.shape or not np.all(np.isfinite(normals)):
            normals = None
    if kind == "face":  # unmerge so that colours become per-vertex (pyrender smooth shading)
        fc = data.pop("face_colors")
        v, f = v[f].reshape(-1, 3), np.arange(3 * len(f), dtype=np.int64).reshape(-1, 3)
        normals = None
        kind, data["vertex_colors"] = "vertex", np.repeat(fc, 3, axis=0)
        data["per_face"] = True
    bad = ~np.all(np.isfinite(v), axis=1)
    dropped = int(bad.sum())
    if bad.any():
        if options.nonfinite == "error":
            raise MeshLoadError(path, f"{dropped} NaN/inf vertices", stage="prepare")
        f = f[~np.any(bad[f], axis=1)]
        if len(f) == 0:
            return None, dropped
    extra = {"uv": data.get("uv"), "vertex_colors": data.get("vertex_colors"),
             "normals": normals}
    v, f, extra = _compact(v, f, extra)
    for k in ("uv", "vertex_colors"):
        if k in data:
            data[k] = extra[k]
    return (v, f, extra["normals"], kind, data), dropped


def _bounding_sphere(v: np.ndarray) -> Tuple[np.ndarray, float]:
    """Centre of the bounding box of (n, 3) points and the radius about it."""
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = (lo + hi) / 2.0
    return centre, float(np.sqrt(np.max(np.sum((v - centre) ** 2, axis=1))))


def _concatenated(render: Sequence[trimesh.Trimesh]) -> Tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of all parts in one array pair."""
    offsets = np.cumsum([0] + [len(r.vertices) for r in render[:-1]])
    allf = np.concatenate([r.faces + o for r, o in zip(render, offsets)])
    return np.concatenate([r.vertices for r in render]), allf


def _simplify_parts(render, max_faces: int, total_faces: int, centre, radius: float):
    """``face_limit="simplify"``: one simplified part in the main material's colour, back on
    the unit sphere; returns ``(parts, centre, radius, stats["simplified"])``."""
    allv, allf = _concatenated(render)
    merged, _, _ = _merge_positions(allv, allf, True)
    sv, sf, method = _simplify(np.asarray(merged.vertices), np.asarray(merged.faces), max_faces)
    # quadric decimation moves vertices (outwards too): normalise the result again so
    # that the mesh keeps its unit bounding sphere about the origin
    sc, sr = _bounding_sphere(sv)
    if np.isfinite(sr) and sr > 0.0:
        sv = (sv - sc) / sr
        centre = centre + sc * radius
        radius = radius * sr
    main = int(np.argmax([len(r.faces) for r in render]))
    colour = np.asarray(render[main].metadata["fallback_color"], dtype=np.uint8)
    parts = [build_part(sv, sf, None, "vertex",
                        {"vertex_colors": np.tile(colour, (len(sv), 1)), "fallback": colour})]
    simplified = {"from": int(total_faces), "to": int(len(sf)), "method": method,
                  "reason": f"{total_faces} faces > max_faces {max_faces}"}
    return parts, centre, radius, simplified


def _render_stats(render: Sequence[trimesh.Trimesh]) -> Dict[str, Any]:
    """Counts of the render parts for ``stats``."""
    uv_outside = False
    for r in render:
        uv = getattr(r.visual, "uv", None)
        if uv is not None and len(uv) and (uv.min() < 0.0 or uv.max() > 1.0):
            uv_outside = True
    return {
        "render_faces": int(sum(len(r.faces) for r in render)),
        "render_vertices": int(sum(len(r.vertices) for r in render)),
        "parts": len(render),
        "textured_parts": int(sum(1 for r in render if _texture_of(r) is not None)),
        "uv_outside_unit": bool(uv_outside),
    }


def load_mesh_file(path: str, axes="y_up", options: PrepareOptions = PrepareOptions(),
                   record=None) -> LoadedMesh:
    """Read and prepare one mesh file (no cache).

    Raises
    ------
    MeshLoadError
        Empty or corrupt file, zero vertices, missing MTL, NaN vertices,
        too many faces, time limit exceeded.
    """
    path = os.fspath(path)
    start = time.perf_counter()
    with time_limit(options.timeout_s, path):
        parts, info = read_parts(path, options)
        try:
            loaded = prepare_parts(parts, axes=axes, options=options, path=path, info=info,
                                   record=record)
        except (MeshLoadError, _Timeout):
            raise
        except (ValueError, IndexError, TypeError) as exc:
            raise MeshLoadError(path, f"cannot prepare mesh: {type(exc).__name__}: {exc}",
                                stage="prepare") from exc
    log.debug("%s: loaded in %.3f s", path, time.perf_counter() - start)
    return loaded
