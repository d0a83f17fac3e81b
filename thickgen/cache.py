"""On-disk cache of prepared meshes.

Parsing a 500k-face OBJ takes most of a second; reloading its arrays from an
uncompressed ``.npz`` takes milliseconds. :class:`MeshCache` stores each
prepared :class:`~thickgen.meshes.LoadedMesh` (trace arrays, render parts
with UVs, colours, normals, materials and textures as PNG) as **one
uncompressed .npz file** per entry, with what a model's first render would
derive from it again (face normals, the cull test of
:func:`render.materials.is_closed_outward`, the convex hull that
:func:`thickgen.sample.object_points` reads; ~0.2 s at 262k faces), restored
into the meshes' trimesh caches, which trimesh clears when the geometry
changes::

    ROOT/ab/abcdef....npz      # key = sha256 of the source fingerprint + options

* **Key**: the model file's fingerprint (``"content"``: sha256 of its bytes,
  the default; ``"stat"``: size + mtime), the axis conversion, the
  :class:`~thickgen.meshes.PrepareOptions` that change arrays, and the cache
  format version. The files the model pulled in (MTL, textures) are
  fingerprinted in the entry and checked on every hit: edit a texture and
  the entry is rebuilt.
* **Atomic**: an entry is written with :func:`shards.atomic.atomic_write` (a
  temporary file in the same folder moved into place with ``os.replace``): readers see a complete old entry, a
  complete new one, or none, whatever the number of concurrent workers. Two
  workers preparing the same model both write identical bytes.
* A corrupt entry is treated as a miss, removed and rebuilt.

Cached and uncached loads give identical arrays (tested).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import zipfile
from dataclasses import dataclass
from typing import Any, Callable, Dict, Optional

import numpy as np
from PIL import Image

from shards.atomic import atomic_write

from render.materials import CLOSED_OUTWARD_KEY, is_closed_outward

from .meshes import LoadedMesh, build_part, combine_parts

__all__ = ["MeshCache", "CacheReport", "default_cache_dir", "file_fingerprint"]

log = logging.getLogger(__name__)

#: Entries also hold the render parts' face normals and cull test and the convex hull
#: (optional arrays, so entries written before them stay valid and are used without them)
FORMAT_VERSION = 1


def default_cache_dir() -> str:
    """``$THICKGEN_CACHE``, else ``$XDG_CACHE_HOME/thickgen/meshes`` (``~/.cache``)."""
    if os.environ.get("THICKGEN_CACHE"):
        return os.environ["THICKGEN_CACHE"]
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "thickgen", "meshes")


def file_fingerprint(path: str, mode: str = "content") -> str:
    """A string that changes when the file changes.

    ``mode="content"``: sha256 of the bytes; ``"stat"``: size and mtime (ns).
    """
    if mode == "stat":
        st = os.stat(path)
        return f"stat:{st.st_size}:{st.st_mtime_ns}"
    if mode != "content":
        raise ValueError(f"fingerprint mode must be 'content' or 'stat', got {mode!r}")
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return "sha256:" + h.hexdigest()


@dataclass(frozen=True)
class CacheReport:
    """What a cache folder holds."""

    root: str
    entries: int
    bytes: int
    temporary: int

    def to_dict(self) -> dict:
        return {"root": self.root, "entries": self.entries, "bytes": self.bytes,
                "temporary": self.temporary}

    def __str__(self) -> str:
        return f"{self.root}: {self.entries} entries, {self.bytes / 2**20:.1f} MiB"


def _png_bytes(img: Image.Image) -> np.ndarray:
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=1)
    return np.frombuffer(buf.getvalue(), dtype=np.uint8)


def _small_int(faces) -> np.ndarray:
    """Faces as int32 on disk when they fit (read back as int64: identical values)."""
    f = np.asarray(faces, dtype=np.int64)
    return f.astype(np.int32) if (f.size == 0 or f.max() < 2 ** 31) else f


def _hull_arrays(mesh) -> Dict[str, np.ndarray]:
    """The convex hull of ``mesh`` as arrays (what :func:`thickgen.sample.object_points`
    reads; 60 ms at 262k faces), or nothing where qhull fails."""
    try:
        hull = mesh.convex_hull
    except Exception:  # qhull raises assorted errors on flat input: object_points falls back
        return {}
    return {"hull_vertices": np.asarray(hull.vertices, dtype=np.float64),
            "hull_faces": _small_int(hull.faces),
            "hull_normals": np.asarray(hull.face_normals, dtype=np.float64)}


def _restore_hull(mesh, z) -> None:
    """Put the stored hull into ``mesh``'s trimesh cache, where ``mesh.convex_hull`` looks
    first (trimesh clears it when the geometry changes)."""
    import trimesh

    if "hull_vertices" not in z.files:
        return
    hull = trimesh.Trimesh(vertices=z["hull_vertices"], faces=z["hull_faces"].astype(np.int64),
                           face_normals=z["hull_normals"], process=False, validate=False)
    mesh._cache["convex_hull"] = hull


def _encode(loaded: LoadedMesh, deps: Dict[str, str]) -> Dict[str, np.ndarray]:
    arrays: Dict[str, np.ndarray] = {
        "trace_vertices": np.asarray(loaded.trace_mesh.vertices, dtype=np.float64),
        "trace_faces": _small_int(loaded.trace_mesh.faces),
        "transform": np.asarray(loaded.transform, dtype=np.float64),
        **_hull_arrays(loaded.mesh),
    }
    parts = []
    for i, r in enumerate(loaded.render_meshes):
        arrays[f"p{i}_vertices"] = np.asarray(r.vertices, dtype=np.float64)
        arrays[f"p{i}_faces"] = _small_int(r.faces)
        arrays[f"p{i}_normals"] = np.asarray(r.vertex_normals, dtype=np.float64)
        # what the renderer derives from the geometry on a model's first view, kept so that
        # a cached model skips it (trimesh's exact values: the same bytes)
        arrays[f"p{i}_face_normals"] = np.asarray(r.face_normals, dtype=np.float64)
        kind = r.metadata.get("visual_kind", "none")
        desc: Dict[str, Any] = {"kind": kind, "fallback": list(r.metadata["fallback_color"]),
                                "closed_outward": is_closed_outward(r)}
        if kind == "texture":
            m = r.visual.material
            desc["material"] = {
                "name": m.name, "baseColorFactor": [int(x) for x in m.baseColorFactor],
                "metallicFactor": float(m.metallicFactor),
                "roughnessFactor": float(m.roughnessFactor),
                "doubleSided": bool(m.doubleSided), "alphaMode": str(m.alphaMode)}
            if r.visual.uv is not None:
                arrays[f"p{i}_uv"] = np.asarray(r.visual.uv, dtype=np.float64)
            if m.baseColorTexture is not None:
                arrays[f"p{i}_image"] = _png_bytes(m.baseColorTexture)
        elif kind == "vertex":
            arrays[f"p{i}_colors"] = np.asarray(r.visual.vertex_colors, dtype=np.uint8)
        parts.append(desc)
    meta = {"version": FORMAT_VERSION, "scale": float(loaded.scale), "stats": loaded.stats,
            "parts": parts, "dependencies": deps}
    arrays["meta"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    return arrays


def _decode(z, record=None) -> LoadedMesh:
    import trimesh

    meta = json.loads(bytes(z["meta"]).decode("utf-8"))
    if meta.get("version") != FORMAT_VERSION:
        raise ValueError(f"cache format {meta.get('version')} != {FORMAT_VERSION}")
    render = []
    for i, desc in enumerate(meta["parts"]):
        kind = desc["kind"]
        data: Dict[str, Any] = {"fallback": np.asarray(desc["fallback"], dtype=np.uint8)}
        if kind == "texture":
            data["material"] = desc["material"]
            data["uv"] = z[f"p{i}_uv"] if f"p{i}_uv" in z.files else None
            image = None
            if f"p{i}_image" in z.files:
                image = Image.open(io.BytesIO(z[f"p{i}_image"].tobytes()))
                image.load()
            data["image"] = image
        elif kind == "vertex":
            data["vertex_colors"] = z[f"p{i}_colors"]
        part = build_part(z[f"p{i}_vertices"], z[f"p{i}_faces"].astype(np.int64),
                          z[f"p{i}_normals"], kind, data)
        if f"p{i}_face_normals" in z.files:
            part.face_normals = z[f"p{i}_face_normals"]  # trimesh keeps them in its cache
        if "closed_outward" in desc:
            part._cache[CLOSED_OUTWARD_KEY] = bool(desc["closed_outward"])
        render.append(part)
    trace = trimesh.Trimesh(vertices=z["trace_vertices"],
                            faces=z["trace_faces"].astype(np.int64), process=False,
                            validate=False)
    mesh = combine_parts(render)
    _restore_hull(mesh, z)
    return LoadedMesh(record=record, mesh=mesh, render_meshes=tuple(render),
                      trace_mesh=trace, scale=float(meta["scale"]), transform=z["transform"],
                      stats=meta["stats"])


class MeshCache:
    """Prepared meshes on disk, safe to share between concurrent workers.

    Parameters
    ----------
    root : path, optional
        Cache folder (created on first write); default :func:`default_cache_dir`.
    fingerprint : {"content", "stat"}
        How model files are recognised (see :func:`file_fingerprint`).
    """

    def __init__(self, root: Optional[str] = None, fingerprint: str = "content"):
        if fingerprint not in ("content", "stat"):
            raise ValueError(f"fingerprint must be 'content' or 'stat', got {fingerprint!r}")
        self.root = os.path.abspath(os.path.expanduser(
            os.fspath(root) if root is not None else default_cache_dir()))
        self.fingerprint = fingerprint
        self.hits = 0
        self.misses = 0

    def __repr__(self) -> str:
        return f"MeshCache({self.root!r}, fingerprint={self.fingerprint!r})"

    # ------------------------------------------------------------------ keys
    def key(self, path: str, options_key: dict, extra: Any = None) -> str:
        """Entry key of a model file prepared with the given options."""
        payload = {"v": FORMAT_VERSION, "file": file_fingerprint(path, self.fingerprint),
                   "ext": os.path.splitext(path)[1].lower(), "options": options_key, "extra": extra}
        return hashlib.sha256(json.dumps(payload, sort_keys=True, default=str).encode()).hexdigest()

    def entry_path(self, key: str) -> str:
        return os.path.join(self.root, key[:2], key + ".npz")

    # ------------------------------------------------------------------ access
    def get(self, key: str, base_dir: Optional[str] = None, record=None) -> Optional[LoadedMesh]:
        """The cached mesh, or ``None`` (missing, stale dependency or corrupt)."""
        path = self.entry_path(key)
        if not os.path.exists(path):
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode("utf-8"))
                deps = meta.get("dependencies", {})
                if base_dir is not None and not self._deps_fresh(deps, base_dir):
                    log.debug("%s: stale dependency, rebuilding", path)
                    return None
                return _decode(z, record=record)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as exc:
            log.warning("%s: corrupt cache entry (%s), removing it", path, exc)
            try:
                os.remove(path)
            except OSError:
                pass
            return None

    def _deps_fresh(self, deps: Dict[str, str], base_dir: str) -> bool:
        for rel, fp in deps.items():
            p = os.path.join(base_dir, rel)
            try:
                if file_fingerprint(p, self.fingerprint) != fp:
                    return False
            except OSError:
                return False
        return True

    def put(self, key: str, loaded: LoadedMesh, base_dir: Optional[str] = None) -> str:
        """Write an entry atomically; returns its path."""
        deps = {}
        if base_dir is not None:
            for rel in loaded.stats.get("dependencies", []):
                p = os.path.join(base_dir, rel)
                if os.path.isfile(p):
                    deps[rel] = file_fingerprint(p, self.fingerprint)
        arrays = _encode(loaded, deps)
        final = self.entry_path(key)
        os.makedirs(os.path.dirname(final), exist_ok=True)
        # a cache entry need not survive a crash (no fsync); threads may write the same key
        with atomic_write(final, "wb", fsync=False, unique=True) as f:
            np.savez(f, **arrays)
        return final

    def get_or_create(self, path: str, options_key: dict, create: Callable[[], LoadedMesh],
                      extra: Any = None, record=None) -> LoadedMesh:
        """Load ``path`` from the cache, or call ``create()`` and store its result.

        Errors raised by ``create`` (e.g. :class:`~thickgen.failures.MeshLoadError`)
        propagate; failed models are not cached.
        """
        key = self.key(path, options_key, extra)
        base_dir = os.path.dirname(os.path.abspath(path))
        hit = self.get(key, base_dir=base_dir, record=record)
        if hit is not None:
            self.hits += 1
            return hit
        self.misses += 1
        loaded = create()
        try:
            self.put(key, loaded, base_dir=base_dir)
        except OSError as exc:  # a full or read-only disk must not stop the run
            log.warning("%s: cannot write cache entry (%s)", self.entry_path(key), exc)
        return loaded

    # ------------------------------------------------------------------ housekeeping
    def report(self) -> CacheReport:
        """Number of entries and bytes on disk."""
        entries = size = tmp = 0
        if os.path.isdir(self.root):
            for dirpath, _, files in os.walk(self.root):
                for name in files:
                    p = os.path.join(dirpath, name)
                    try:
                        s = os.path.getsize(p)
                    except OSError:
                        continue
                    if name.endswith(".npz"):
                        entries += 1
                        size += s
                    elif name.endswith(".tmp"):
                        tmp += 1
                        size += s
        return CacheReport(root=self.root, entries=entries, bytes=size, temporary=tmp)

    def clear(self) -> int:
        """Remove every entry (and leftover temporary files); returns the count removed."""
        removed = 0
        if not os.path.isdir(self.root):
            return 0
        for dirpath, _, files in os.walk(self.root, topdown=False):
            for name in files:
                if name.endswith(".npz") or name.endswith(".tmp"):
                    try:
                        os.remove(os.path.join(dirpath, name))
                        removed += name.endswith(".npz")
                    except OSError:
                        pass
            if dirpath != self.root:
                try:
                    os.rmdir(dirpath)
                except OSError:
                    pass
        return removed
