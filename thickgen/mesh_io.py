"""Reading mesh files: options, texture resolution, time limits and visuals.

The first half of loading (see :mod:`thickgen.meshes` for the second):
:func:`read_parts` turns a file into raw ``trimesh.Trimesh`` parts (one per
material), finding MTL files and textures the way real-world OBJs reference
them (:class:`TextureResolver`), under a per-model time limit
(:func:`time_limit`). :func:`canonical_part` / :func:`build_part` give every
part one of three visual kinds that pyrender renders directly and the cache
stores exactly: ``"texture"`` (``PBRMaterial`` + UVs), ``"vertex"`` (vertex
colours) or ``"none"``.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import re
import signal
import threading
import time
from dataclasses import dataclass, field, fields
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import trimesh
from PIL import Image

from render.materials import shrink_texture

from .failures import MeshLoadError

__all__ = ["MESH_EXTENSIONS", "PrepareOptions", "TextureResolver", "axis_matrix", "build_part",
           "canonical_part", "read_parts", "time_limit"]

log = logging.getLogger(__name__)

MESH_EXTENSIONS = (".obj", ".glb", ".gltf", ".ply", ".stl", ".off")
_MTLLIB = re.compile(rb"(?im)^[ \t]*mtllib[ \t]+(.*?)[ \t]*\r?$")

# Named axis conversions (3x3, applied to column vectors: v' = R v).
_AXES = {
    # identity: +Y up, -Z front (ShapeNetCore v2, glTF)
    "y_up": np.eye(3),
    # ShapeNetCore v1: +Y up, +X front -> rotate +90 deg about +Y so +X -> -Z
    "shapenet_v1": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]]),
    # +Z up (scans, YCB, many CAD files) -> rotate -90 deg about +X so +Z -> +Y, +Y -> -Z
    "z_up": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}


def axis_matrix(axes) -> np.ndarray:
    """3x3 rotation for a named axis convention (``"y_up"``, ``"z_up"``,
    ``"shapenet_v1"``) or a given 3x3 / 4x4 matrix (rotation part is used)."""
    if isinstance(axes, str):
        if axes not in _AXES:
            raise ValueError(f"unknown axes {axes!r}; expected one of {sorted(_AXES)} "
                             "or a 3x3 matrix")
        return _AXES[axes].copy()
    a = np.asarray(axes, dtype=np.float64)
    if a.shape == (4, 4):
        a = a[:3, :3]
    if a.shape != (3, 3) or not np.allclose(a.T @ a, np.eye(3), atol=1e-6) or np.linalg.det(a) < 0:
        raise ValueError("axes matrix must be a proper 3x3 rotation")
    return a


@dataclass(frozen=True)
class PrepareOptions:
    """How files are loaded and prepared (part of the cache key).

    Attributes
    ----------
    max_faces : int or None
        Face limit over all parts; ``None`` for no limit.
    face_limit : {"skip", "simplify"}
        Over the limit: raise :class:`MeshLoadError` ("skip"), or simplify the
        geometry to at most ``max_faces`` faces (quadric decimation when
        ``fast_simplification`` is installed, else vertex clustering); the
        simplified mesh loses its UVs and is coloured with its main
        material's colour. Recorded in ``stats["simplified"]``.
    missing_mtl : {"color", "error"}
        An OBJ whose ``mtllib`` cannot be found: load it with the default
        material (default; recorded in ``stats["missing_files"]``, which goes
        into every sample's JSON, and logged once), or fail.
    strict_materials : bool
        Fail on any material problem: a missing MTL (whatever ``missing_mtl``
        says) or an MTL/texture that cannot be read or decoded. By default
        such a model keeps its geometry -- all that thickness needs -- and is
        rendered with the default material (recorded like a missing MTL).
    nonfinite : {"error", "drop"}
        NaN/inf vertices: fail, or drop them with the faces that use them.
    max_texture_size : int or None
        Textures larger than this (either side) are shrunk, once, at load
        (:func:`render.materials.shrink_texture`: bilinear); ``None`` and larger
        values mean the renderer's upload limit,
        ``render.materials.MAX_TEXTURE_SIZE`` (2048).
    timeout_s : float or None
        Per-model load time limit (SIGALRM in a main thread, otherwise
        checked after loading).
    remove_duplicate_faces : bool
        Remove faces of the trace mesh that repeat another face's vertices
        (either winding).
    """

    max_faces: Optional[int] = 2_000_000
    face_limit: str = "skip"
    missing_mtl: str = "color"
    nonfinite: str = "error"
    max_texture_size: Optional[int] = None
    # how long loading may take does not change the arrays: not part of the cache key
    timeout_s: Optional[float] = field(default=120.0, metadata={"cache_key": False})
    remove_duplicate_faces: bool = False
    strict_materials: bool = False

    def __post_init__(self):
        if self.max_faces is not None and int(self.max_faces) < 4:
            raise ValueError(f"max_faces must be >= 4 or None, got {self.max_faces}")
        if self.face_limit not in ("skip", "simplify"):
            raise ValueError(f"face_limit must be 'skip' or 'simplify', got {self.face_limit!r}")
        if self.missing_mtl not in ("error", "color"):
            raise ValueError(f"missing_mtl must be 'error' or 'color', got {self.missing_mtl!r}")
        if self.nonfinite not in ("error", "drop"):
            raise ValueError(f"nonfinite must be 'error' or 'drop', got {self.nonfinite!r}")
        if self.max_texture_size is not None and int(self.max_texture_size) < 1:
            raise ValueError(f"max_texture_size must be >= 1 or None, got {self.max_texture_size}")
        if self.timeout_s is not None and not self.timeout_s > 0:
            raise ValueError(f"timeout_s must be positive or None, got {self.timeout_s}")

    def key(self) -> dict:
        """The options that change the prepared arrays (for cache keys): every field but
        those marked ``cache_key: False`` (``timeout_s``), so a new option is in the key."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.metadata.get("cache_key", True)}


# --------------------------------------------------------------------------- timeouts

class _Timeout(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: Optional[float], path: str = ""):
    """Raise :class:`MeshLoadError` (stage ``"timeout"``) if the block runs
    longer than ``seconds``.

    In the main thread of a process with ``SIGALRM`` the block is
    interrupted; elsewhere (threads, Windows) it runs to the end and the error
    is raised afterwards. An outer timer (the generator's per-model timeout)
    is never extended: when it is due first it fires on time, through its own
    handler, and otherwise it is re-armed afterwards with the time it had left.
    """
    if seconds is None:
        yield
        return
    can_alarm = (hasattr(signal, "setitimer") and
                 threading.current_thread() is threading.main_thread())
    start = time.perf_counter()
    fired = [False]
    outer_fired = [False]
    message = f"timed out after {seconds:g} s"
    if can_alarm:
        outer = signal.getitimer(signal.ITIMER_REAL)[0]
        old = signal.getsignal(signal.SIGALRM)
        outer_first = 0 < outer <= seconds

        def _handler(signum, frame):
            if outer_first:  # the outer deadline: its handler decides, now
                outer_fired[0] = True
                signal.signal(signal.SIGALRM, old)
                if callable(old):
                    old(signum, frame)
                else:  # SIG_DFL / SIG_IGN: let the kernel apply it
                    signal.setitimer(signal.ITIMER_REAL, 1e-6)
                return
            fired[0] = True
            raise _Timeout()
        signal.signal(signal.SIGALRM, _handler)
        signal.setitimer(signal.ITIMER_REAL, float(outer if outer_first else seconds))
    try:
        yield
    except Exception:
        if fired[0]:  # whatever a library turned our interrupt into
            raise MeshLoadError(path, message, stage="timeout") from None
        raise
    finally:
        if can_alarm and not outer_fired[0]:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
            if outer > 0:
                left = outer - (time.perf_counter() - start)
                signal.setitimer(signal.ITIMER_REAL, max(left, 1e-3))
    if fired[0] or time.perf_counter() - start > seconds:
        raise MeshLoadError(path, message, stage="timeout")


# --------------------------------------------------------------------------- resolver

class TextureResolver(trimesh.resolvers.Resolver):
    """Finds MTL files and textures the way real-world OBJs reference them.

    Tries, in order: the name as written (absolute, or relative to the
    model's folder, ``../`` allowed, ``\\`` read as ``/``), then its base name
    in the model folder, ``images/``, ``textures/``, ``../images/``,
    ``../textures/``, ``../../textures/``, case-insensitively. Names that
    cannot be found are kept in :attr:`missing`.
    """

    _SEARCH = (".", "images", "textures", "texture", os.path.join("..", "images"),
               os.path.join("..", "textures"), os.path.join("..", "..", "textures"))

    def __init__(self, source_path: str):
        self.parent = os.path.dirname(os.path.abspath(source_path))
        self.file_name = os.path.basename(source_path)
        self.missing: List[str] = []
        self.found: Dict[str, str] = {}

    def find(self, name: str) -> Optional[str]:
        raw = str(name).strip().strip('"')
        norm = raw.replace("\\", "/")
        candidates = []
        if os.path.isabs(raw) or os.path.isabs(norm) or (len(norm) > 2 and norm[1] == ":"):
            candidates.append(raw)
        candidates.append(os.path.normpath(os.path.join(self.parent, norm)))
        base = norm.rsplit("/", 1)[-1]
        for sub in self._SEARCH:
            candidates.append(os.path.normpath(os.path.join(self.parent, sub, base)))
        for c in candidates:
            if os.path.isfile(c):
                return c
        low = base.lower()
        for sub in self._SEARCH:
            d = os.path.normpath(os.path.join(self.parent, sub))
            if os.path.isdir(d):
                for entry in sorted(os.listdir(d)):
                    if entry.lower() == low and os.path.isfile(os.path.join(d, entry)):
                        return os.path.join(d, entry)
        return None

    def get(self, name):
        path = self.find(name)
        if path is None:
            if name not in self.missing:
                self.missing.append(str(name))
            raise FileNotFoundError(f"{name} (referenced by {self.file_name})")
        self.found[str(name)] = path
        with open(path, "rb") as f:
            return f.read()

    def namespaced(self, namespace):
        return self

    def keys(self):
        return iter(sorted(os.listdir(self.parent)))

    def write(self, name, data):
        raise NotImplementedError("TextureResolver is read-only")


# --------------------------------------------------------------------------- reading

def _scene_parts(loaded) -> List[trimesh.Trimesh]:
    if isinstance(loaded, trimesh.Trimesh):
        return [loaded]
    if isinstance(loaded, trimesh.Scene):
        return [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    return []


class _NoFiles(trimesh.resolvers.Resolver):
    """A resolver that finds nothing: loads a file's geometry without its materials."""

    def __init__(self, path: str):
        self.file_name = path
        self.missing: List[str] = []
        self.found: Dict[str, str] = {}

    def get(self, name):
        raise FileNotFoundError(f"{name} (materials are not read)")

    def write(self, name, data):
        raise NotImplementedError("read-only")

    def namespaced(self, namespace):
        return self

    def keys(self):
        return iter(())


def _load_scene(path: str, ext: str, resolver):
    loaded = trimesh.load_scene(path, file_type=ext[1:], resolver=resolver, process=False)
    return loaded, _scene_parts(loaded)  # images decode lazily: here, if at all


def _corrupt(path: str, ext: str, exc: Exception) -> MeshLoadError:
    hint = ("faces reference vertices that do not exist; "
            if isinstance(exc, IndexError) and "out of bounds" in str(exc) else "")
    return MeshLoadError(path, f"corrupt or unreadable {ext[1:].upper()} file: {hint}"
                               f"{type(exc).__name__}: {exc}")


def _mtl_libs(path: str) -> List[str]:
    """``mtllib`` names in an OBJ (read as bytes, no full parse)."""
    with open(path, "rb") as f:
        data = f.read()
    return [m.decode("utf-8", "replace") for m in _MTLLIB.findall(data)]


def _not_a_file(path: str) -> str:
    """Why ``path`` is not a readable regular file."""
    if os.path.islink(path):
        try:
            os.stat(path)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                return "symbolic link loop"
            return f"broken symbolic link (target {os.readlink(path)!r} not found)"
    if os.path.isdir(path):
        return "is a directory, not a mesh file"
    if os.path.exists(path):
        return "not a regular file"
    return "file not found"


def read_parts(path: str, options: PrepareOptions = PrepareOptions()
               ) -> Tuple[List[trimesh.Trimesh], Dict[str, Any]]:
    """Read a mesh file into raw parts (file coordinates, visuals as loaded).

    Returns
    -------
    parts : list of trimesh.Trimesh
        One per material/primitive, transforms of the file's scene applied.
    info : dict
        ``missing_files`` (names not found), ``found_files`` (absolute paths
        of the MTL/textures used), ``format``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise MeshLoadError(path, _not_a_file(path))
    if not os.access(path, os.R_OK):
        raise MeshLoadError(path, "permission denied (file not readable)")
    ext = os.path.splitext(path)[1].lower()
    if ext not in MESH_EXTENSIONS:
        raise MeshLoadError(path, f"unsupported extension {ext!r}; "
                                  f"expected one of {MESH_EXTENSIONS}")
    if os.path.getsize(path) == 0:
        raise MeshLoadError(path, "empty file (0 bytes)")
    resolver = TextureResolver(path)
    info: Dict[str, Any] = {"format": ext[1:], "missing_files": [], "found_files": []}
    if ext == ".obj":
        for lib in _mtl_libs(path):
            if resolver.find(lib) is None and not (
                    len(lib.split()) > 1 and all(resolver.find(x) for x in lib.split())):
                if options.missing_mtl == "error" or options.strict_materials:
                    raise MeshLoadError(path, f"missing MTL file {lib!r}")
                info["missing_files"].append(lib)
                log.warning("%s: MTL file %r not found; rendering with the default material",
                            path, lib)
    try:
        loaded, parts = _load_scene(path, ext, resolver)
    except (MeshLoadError, _Timeout):
        raise
    except Exception as exc:  # a parser error: the file, or one of its materials
        if not (resolver.found or resolver.missing):
            raise _corrupt(path, ext, exc) from exc
        why = " ".join(f"{type(exc).__name__}: {exc}".split())[:200]
        if options.strict_materials:
            raise MeshLoadError(path, f"unreadable material or texture ({why}; "
                                      f"strict_materials is set)") from exc
        try:  # the geometry alone, no material files
            loaded, parts = _load_scene(path, ext, _NoFiles(path))
        except (MeshLoadError, _Timeout):
            raise
        except Exception:  # the geometry itself is unreadable: report the first error
            raise _corrupt(path, ext, exc) from exc
        info["missing_files"].append(f"unreadable material or texture ({why}); "
                                     f"rendered with the default material")
        log.warning("%s: cannot read its material or texture (%s); rendering with the default "
                    "material", path, why)
        resolver = _NoFiles(path)
    parts = [p for p in parts if len(p.faces) > 0 or len(p.vertices) > 0]
    if not parts and isinstance(loaded, trimesh.Scene) and any(
            len(getattr(g, "vertices", ())) for g in loaded.geometry.values()):
        raise MeshLoadError(path, "no faces (points or lines only)")
    nverts = sum(len(p.vertices) for p in parts)
    if nverts == 0:
        raise MeshLoadError(path, "zero vertices")
    if sum(len(p.faces) for p in parts) == 0:
        raise MeshLoadError(path, "no faces (points only)")
    for name in resolver.missing:
        if name not in info["missing_files"]:
            info["missing_files"].append(name)
    info["found_files"] = sorted(set(resolver.found.values()))
    return parts, info


# --------------------------------------------------------------------------- visuals

def _rgba_u8(color) -> np.ndarray:
    c = np.asarray(color if color is not None else [255, 255, 255, 255], dtype=np.float64).ravel()
    if c.size == 3:
        c = np.append(c, 255.0 if c.max() > 1.0 else 1.0)
    if c.max() <= 1.0 and c.dtype.kind == "f":
        c = c * 255.0
    return np.clip(np.round(c[:4]), 0, 255).astype(np.uint8)


def _canonical_image(img, path, missing) -> Optional[Image.Image]:
    """The texture decoded, as RGB or RGBA (not shrunk), or None (recorded in ``missing``)."""
    if img is None:
        return None
    try:
        if not isinstance(img, Image.Image):
            img = Image.fromarray(np.asarray(img))
        img.load()
        alpha = "A" in img.getbands() or (img.mode == "P" and "transparency" in img.info)
        mode = "RGBA" if alpha else "RGB"
        img = img.convert(mode)
    except Exception as exc:  # unreadable texture: fall back to the colour
        missing.append(f"unreadable texture ({type(exc).__name__}: {exc})")
        return None
    return img


def canonical_part(part: trimesh.Trimesh, options: PrepareOptions, path: str,
                    missing: List[str]) -> Tuple[str, Dict[str, Any]]:
    """Visual of one part as (kind, data): kind in {"texture", "vertex", "none"}.

    data: ``uv`` (n, 2) float64, ``vertex_colors`` (n, 4) uint8,
    ``material`` dict (name, baseColorFactor (4,) uint8, metallicFactor,
    roughnessFactor, doubleSided, alphaMode), ``image`` PIL image or None,
    ``fallback`` (4,) uint8 colour for untextured use.
    """
    vis = part.visual
    kind = getattr(vis, "kind", None)
    if isinstance(vis, trimesh.visual.TextureVisuals):
        mat = vis.material
        try:
            pbr = mat.to_pbr() if hasattr(mat, "to_pbr") else mat
        except Exception:  # exotic material: keep its main colour
            pbr = trimesh.visual.material.PBRMaterial(
                baseColorFactor=getattr(mat, "main_color", None))
        base = _rgba_u8(getattr(pbr, "baseColorFactor", None))
        image = _canonical_image(getattr(pbr, "baseColorTexture", None), path, missing)
        metallic = getattr(pbr, "metallicFactor", None)
        rough = getattr(pbr, "roughnessFactor", None)
        material = {
            "name": str(getattr(mat, "name", None) or "material"),
            "baseColorFactor": base,
            "metallicFactor": float(0.0 if metallic is None else metallic),
            "roughnessFactor": float(0.9 if rough is None else rough),
            "doubleSided": bool(getattr(pbr, "doubleSided", False) or False),
            "alphaMode": str(getattr(pbr, "alphaMode", None) or "OPAQUE"),
        }
        uv = vis.uv
        if uv is not None:
            uv = np.asarray(uv, dtype=np.float64)
            if uv.shape != (len(part.vertices), 2) or not np.all(np.isfinite(uv)):
                uv = None
        fallback = base
        if image is not None:
            # mean of the full-size texture (exact integer sums: no float64 copy of it)
            rgb = np.asarray(image.convert("RGB")).reshape(-1, 3)
            mean = rgb.sum(axis=0, dtype=np.int64) / len(rgb)
            fallback = _rgba_u8(np.append(mean * base[:3] / 255.0, base[3]))
            if uv is None:
                image = None  # a texture without UVs cannot be used: its mean colour instead
                material["baseColorFactor"] = fallback
            else:
                image = shrink_texture(image, options.max_texture_size)
        return "texture", {"uv": uv, "material": material, "image": image, "fallback": fallback}
    if kind == "vertex":
        vc = np.asarray(vis.vertex_colors, dtype=np.uint8)
        return "vertex", {"vertex_colors": vc,
                          "fallback": _rgba_u8(vc.reshape(-1, 4).mean(axis=0))}
    if kind == "face":
        fc = np.asarray(vis.face_colors, dtype=np.uint8)
        return "face", {"face_colors": fc, "fallback": _rgba_u8(fc.reshape(-1, 4).mean(axis=0))}
    return "none", {"fallback": _rgba_u8([178, 178, 178, 255])}


def _make_visual(kind: str, data: Dict[str, Any]):
    if kind == "texture":
        m = data["material"]
        mat = trimesh.visual.material.PBRMaterial(
            name=m["name"], baseColorFactor=np.asarray(m["baseColorFactor"], dtype=np.uint8),
            baseColorTexture=data.get("image"), metallicFactor=m["metallicFactor"],
            roughnessFactor=m["roughnessFactor"], doubleSided=m["doubleSided"],
            alphaMode=m["alphaMode"])
        return trimesh.visual.TextureVisuals(uv=data.get("uv"), material=mat)
    if kind == "vertex":
        return trimesh.visual.ColorVisuals(vertex_colors=data["vertex_colors"])
    return None


def build_part(vertices, faces, normals, kind, data) -> trimesh.Trimesh:
    """A render part from arrays (used by preparation and by the cache)."""
    m = trimesh.Trimesh(vertices=vertices, faces=faces, vertex_normals=normals, process=False,
                        validate=False)
    vis = _make_visual(kind, data)
    if vis is not None:
        m.visual = vis
    m.metadata["fallback_color"] = [int(x) for x in data["fallback"]]
    m.metadata["visual_kind"] = kind
    return m
