"""Mesh sources: where models come from, how they are named and split.

``open_source(SPEC, **opts)`` with SPEC one of

* ``solids`` or ``solids:N`` -- N built-in procedural solids (default 200),
  ids ``{kind}_{index:04d}``, category = kind;
* ``meshes:PATH`` -- every .obj/.glb/.gltf/.ply/.stl/.off under PATH
  (recursively), category = first folder under PATH (or a CSV manifest);
* ``shapenet:PATH`` -- ShapeNetCore v2 (``synset/model/models/model_normalized.obj``)
  or v1 (``synset/model/model.obj``), detected per model, category names from
  ``taxonomy.json`` (or v1's per-synset CSVs).

Every source yields +Y up, -Z front (ShapeNetCore v2's frame): v1 models are
rotated +90 deg about +Y (their +X front becomes -Z). ``meshes:`` assumes +Y
up unless ``axes="z_up"``.

Splits are by **model**: a model's split is a function of (split seed, id)
alone (sha256), so adding models never moves another model, or they come
from an explicit split file (CSV ``id,split`` -- ShapeNet's ``all.csv`` with
``modelId`` and ``split`` columns works too -- or JSON ``{id: split}`` /
``{split: [ids]}``). See docs/sources.md.
"""
from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import re
from typing import Callable, Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from .failures import Failure
from .meshes import MESH_EXTENSIONS, LoadedMesh, prepare_parts
from .source_base import (DEFAULT_FRACTIONS, MeshRecord, Source, assign_split, read_split_file,
                          sanitize_id)

__all__ = [
    "MeshRecord",
    "Source",
    "SolidsSource",
    "MeshFolderSource",
    "ShapeNetSource",
    "open_source",
    "parse_spec",
    "sanitize_id",
    "assign_split",
    "read_split_file",
    "DEFAULT_FRACTIONS",
    "LoadedMesh",
]

log = logging.getLogger(__name__)

DEFAULT_SOLIDS = 200
_SYNSET_RE = re.compile(r"^\d{8}$")
_SPECS = "'solids', 'solids:N', 'meshes:PATH' or 'shapenet:PATH'"


# --------------------------------------------------------------------------- solids

class SolidsSource(Source):
    """``n`` built-in solids; model ``i`` is ``kinds[i % len(kinds)]`` drawn from
    ``np.random.default_rng([seed, i])`` (independent of every other model).

    ``kinds`` may repeat a kind to weight the mix (``["cup", "cup", "box"]``: two cups per
    box). ``walls`` is the hollow kinds' wall range (see :func:`thickgen.solids.make_solid`:
    ``"thin"`` or ``[lo, hi]`` fractions of the radius; default the per-kind ranges).
    ``pale`` is the share of solids given a pale, plain colour (white, off-white, a faint
    tint), decided and drawn from ``default_rng([seed, i, 1])`` so that shapes and the other
    solids' colours are the same as with ``pale=0`` (the default)."""

    kind = "solids"

    def __init__(self, n: int = DEFAULT_SOLIDS, *, seed: int = 0,
                 kinds: Optional[Sequence[str]] = None, walls=None, pale: float = 0.0,
                 **opts):
        from . import solids

        try:
            ok = not isinstance(n, bool) and int(n) == n and n >= 1
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ValueError(f"solids: number of models must be a positive integer, got {n!r}")
        kinds = tuple(solids.KINDS if kinds is None else kinds)
        unknown = [k for k in kinds if k not in solids.KINDS]
        if unknown or not kinds:
            raise ValueError(f"solids: unknown kinds {unknown}; "
                             f"expected some of {tuple(solids.KINDS)}")
        walls = solids.resolve_walls(walls)
        try:
            pale = float(pale)
        except (TypeError, ValueError):
            pale = float("nan")
        if not 0.0 <= pale <= 1.0:
            raise ValueError(f"solids: pale must be a share in [0, 1], got {pale!r}")
        self.n, self.seed, self.kinds = int(n), int(seed), kinds
        self.walls, self.pale = walls, pale
        opts.pop("cache", None)  # solids are cheaper to build than to read back
        super().__init__(**opts)

    def __str__(self) -> str:
        return f"solids:{self.n}"

    def _discover(self):
        found = []
        for i in range(self.n):
            kind = self.kinds[i % len(self.kinds)]
            found.append((f"{sanitize_id(kind)}_{i:04d}", sanitize_id(kind), "",
                          {"kind": kind, "index": i, "seed": self.seed}))
        return found, []

    def _load(self, record: MeshRecord) -> LoadedMesh:
        from . import solids

        index = int(record.meta["index"])
        rng = np.random.default_rng([self.seed, index])
        look = {}
        if self.pale > 0:
            prng = np.random.default_rng([self.seed, index, 1])
            if prng.uniform() < self.pale:
                look = {"color": solids.pale_color(prng), "texture": "plain"}
        solid = solids.make_solid(record.meta["kind"], rng, walls=self.walls, **look)
        loaded = prepare_parts([solid.mesh], axes="y_up", options=self.prepare,
                               path=record.id, record=record)
        s = loaded.scale
        loaded.stats["solid"] = {
            "kind": solid.kind,
            "params": {k: (float(v) if isinstance(v, (int, float, np.floating, np.integer))
                           else str(v)) for k, v in dict(solid.params).items()},
            "volume_original": float(solid.volume),
            "volume_reference": float(solid.volume) / s ** 3,
            "closed": bool(getattr(solid, "closed", True)),
        }
        return loaded


# --------------------------------------------------------------------------- folders

def _walk_files(root: str, errors: Optional[List[OSError]] = None) -> List[str]:
    """Mesh files under ``root`` (sorted, hidden entries skipped); folders that cannot be
    listed are appended to ``errors``.

    Symbolic links to folders are followed (datasets are often linked into a folder); a
    folder reached a second time (a link loop, or two links to one folder) is walked once,
    under the first path in sorted order. A link that points up -- to the folder holding it
    or one of that folder's ancestors (``sub -> ..``) -- is never followed: it would leave
    the root (or the linked dataset) and pull in its siblings; it is logged and skipped.
    """
    out = []
    seen = {os.path.realpath(root)}
    for dirpath, dirnames, files in os.walk(root, followlinks=True,
                                            onerror=(errors.append if errors is not None
                                                     else None)):
        keep = []
        here = os.path.realpath(dirpath)
        for d in sorted(d for d in dirnames if not d.startswith(".")):
            real = os.path.realpath(os.path.join(dirpath, d))
            if os.path.islink(os.path.join(dirpath, d)) and _contains(real, here):
                log.warning("%s: not following the link %s -> %s (it points up, out of the "
                            "folder that holds it)", root, os.path.join(dirpath, d),
                            os.readlink(os.path.join(dirpath, d)))
                continue
            if real not in seen:
                seen.add(real)
                keep.append(d)
        dirnames[:] = keep
        for name in sorted(files):
            if not name.startswith(".") and os.path.splitext(name)[1].lower() in MESH_EXTENSIONS:
                out.append(os.path.join(dirpath, name))
    return out


def _contains(folder: str, path: str) -> bool:
    """Whether real path ``path`` is ``folder`` or inside it."""
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


#: the columns of thickgen's own manifest (``path,category``)
MANIFEST_COLUMNS = ("path", "category")


def _is_our_manifest(path: str) -> bool:
    """Whether a CSV's first row is exactly thickgen's header ``path,category``."""
    try:
        with open(path, newline="", encoding="utf-8", errors="replace") as f:
            for row in csv.reader(f):
                if row and not row[0].startswith("#"):
                    return tuple(c.strip().lower() for c in row) == MANIFEST_COLUMNS
    except OSError:
        return False
    return False


def _unique_ids(items: List[Tuple[str, str]]) -> List[str]:
    """Make base ids unique: colliding ones get ``_<ext>``, then a short hash of the path."""
    base = [b for b, _ in items]
    counts: Dict[str, int] = {}
    for b in base:
        counts[b] = counts.get(b, 0) + 1
    ids = []
    for b, rel in items:
        if counts[b] > 1:
            b = f"{b}_{sanitize_id(os.path.splitext(rel)[1].lstrip('.'))}"
        ids.append(b)
    counts = {}
    for b in ids:
        counts[b] = counts.get(b, 0) + 1
    return [b if counts[b] == 1 else f"{b}_{hashlib.sha1(rel.encode()).hexdigest()[:8]}"
            for b, (_, rel) in zip(ids, items)]


class MeshFolderSource(Source):
    """Every mesh file under ``root``.

    Parameters
    ----------
    root : path
    manifest : path, optional
        CSV ``path,category`` (header optional; paths relative to the
        manifest's folder). With a manifest only the listed files are models.
        Without one, ``root/manifest.csv`` is used only when its header row is
        exactly ``path,category``; any other CSV of that name (scan and asset
        folders often have their own) is ignored with a log line, and the
        meshes are listed.
    category_from : {"top", "parent"}
        Category = first folder under ``root`` (default: ``root/chair/train/a.off``
        is a chair) or the file's parent folder. Files directly under ``root``
        get ``root``'s name.
    axes : str or (3, 3)
        Axis convention of the files (``"y_up"`` default, ``"z_up"``).
    """

    kind = "meshes"

    def __init__(self, root: str, *, manifest: Optional[str] = None, category_from: str = "top",
                 axes="y_up", **opts):
        from .meshes import axis_matrix

        self.root = os.path.abspath(os.path.expanduser(os.fspath(root)))
        if not os.path.isdir(self.root):
            raise ValueError(f"{self.root}: mesh folder not found")
        if category_from not in ("top", "parent"):
            raise ValueError(f"category_from must be 'top' or 'parent', got {category_from!r}")
        found = os.path.join(self.root, "manifest.csv")
        if manifest is None and os.path.isfile(found):
            if _is_our_manifest(found):
                manifest = found
            else:
                log.warning("%s: not a thickgen manifest (its header is not exactly 'path,category'"
                         "); ignored, listing the mesh files (pass manifest= to use it)", found)
        self.manifest = os.path.abspath(os.path.expanduser(manifest)) if manifest else None
        if self.manifest and not os.path.isfile(self.manifest):
            raise ValueError(f"{self.manifest}: manifest not found")
        self.category_from = category_from
        axis_matrix(axes)  # validate
        self.axes = axes
        super().__init__(**opts)

    def __str__(self) -> str:
        return f"meshes:{self.root}"

    def _axes(self, record):
        return self.axes

    def _category(self, path: str) -> str:
        rel = os.path.relpath(path, self.root).split(os.sep)
        if len(rel) == 1:
            return sanitize_id(os.path.basename(self.root))
        return sanitize_id(rel[0] if self.category_from == "top" else rel[-2])

    def _discover(self):
        failures: List[Failure] = []
        entries: List[Tuple[str, str]] = []  # (abs path, category)
        if self.manifest:
            base = os.path.dirname(self.manifest)
            with open(self.manifest, newline="", encoding="utf-8") as f:
                rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
            if rows and [c.strip().lower() for c in rows[0][:2]] == ["path", "category"]:
                rows = rows[1:]
            for r in rows:
                if len(r) < 2:
                    raise ValueError(f"{self.manifest}: row {r} needs path,category")
                p = os.path.normpath(os.path.join(base, r[0].strip().replace("\\", "/")))
                if not os.path.isfile(p):
                    failures.append(Failure(id=sanitize_id(os.path.splitext(r[0])[0]),
                                            stage="discover", path=p, source=str(self),
                                            error="file listed in manifest not found"))
                    continue
                entries.append((p, sanitize_id(r[1].strip())))
        else:
            errors: List[OSError] = []
            entries = [(p, self._category(p)) for p in _walk_files(self.root, errors)]
            for exc in errors:
                where = exc.filename or self.root
                rel = os.path.relpath(where, self.root).replace(os.sep, "/")
                failures.append(Failure(id=sanitize_id(rel), stage="discover", path=where,
                                        source=str(self),
                                        error=f"cannot list folder: {exc.strerror or exc}"))
        items = []
        for p, _ in entries:
            rel = os.path.relpath(p, self.root).replace(os.sep, "/")
            items.append((sanitize_id(os.path.splitext(rel)[0].replace("/", "_")), rel))
        ids = _unique_ids(items)
        axes = self.axes if isinstance(self.axes, str) else "matrix"
        found = [(i, c, p, {"relpath": rel, "axes": axes})
                 for i, (p, c), (_, rel) in zip(ids, entries, items)]
        return found, failures


# --------------------------------------------------------------------------- shapenet

def _read_taxonomy(root: str) -> Dict[str, str]:
    """``synset id -> name`` from taxonomy.json (root or its parent) or v1 CSVs."""
    names: Dict[str, str] = {}
    for cand in (os.path.join(root, "taxonomy.json"),
                 os.path.join(os.path.dirname(root), "taxonomy.json")):
        if os.path.isfile(cand):
            try:
                with open(cand, encoding="utf-8") as f:
                    data = json.load(f)
                for node in data:
                    names[str(node["synsetId"])] = str(node.get("name", node["synsetId"]))
            except (ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"{cand}: unreadable taxonomy ({exc})") from exc
            break
    for cand in ("synsetoffset2category.txt",):
        p = os.path.join(root, cand)
        if os.path.isfile(p):
            with open(p, encoding="utf-8") as f:
                for line in f:
                    parts = line.split()
                    if len(parts) == 2 and _SYNSET_RE.match(parts[1]):
                        names.setdefault(parts[1], parts[0].lower())
    return names


def _v1_csv_names(root: str, synset: str) -> Tuple[Optional[str], Dict[str, dict]]:
    """v1's ``SYNSET.csv`` (fullId,wnsynset,wnlemmas,up,front,name,tags): lemma + per-model info."""
    p = os.path.join(root, f"{synset}.csv")
    if not os.path.isfile(p):
        return None, {}
    lemma = None
    models: Dict[str, dict] = {}
    with open(p, newline="", encoding="utf-8", errors="replace") as f:
        for row in csv.DictReader(f):
            full = (row.get("fullId") or "").strip()
            model = full.split(".", 1)[-1]
            if not model:
                continue
            if lemma is None and row.get("wnlemmas"):
                lemma = row["wnlemmas"]
            models[model] = {k: row.get(k, "") for k in ("name", "up", "front") if row.get(k)}
    return lemma, models


def _category_name(name: str) -> str:
    return sanitize_id(name.split(",")[0].strip().lower().replace(" ", "_"))


class ShapeNetSource(Source):
    """ShapeNetCore v2 or v1 under ``root``.

    Parameters
    ----------
    root : path
        The folder holding the 8-digit synset folders (and taxonomy.json).
    synsets : sequence of str, optional
        Synset ids (``"03797390"``) or names (``"mug"``, ``"chair"``; any of
        the comma-separated taxonomy names, case-insensitive).
    version : {"auto", 1, 2}
        Which layout to look for (``auto``: per model, v2 first).
    """

    kind = "shapenet"

    def __init__(self, root: str, *, synsets: Optional[Iterable[str]] = None, version="auto",
                 **opts):
        self.root = os.path.abspath(os.fspath(root))
        if not os.path.isdir(self.root):
            raise ValueError(f"{self.root}: ShapeNet folder not found")
        if version not in ("auto", 1, 2, "1", "2"):
            raise ValueError(f"version must be 'auto', 1 or 2, got {version!r}")
        self.version = version if version == "auto" else int(version)
        self.taxonomy = _read_taxonomy(self.root)
        self.available = sorted(d for d in os.listdir(self.root)
                                if _SYNSET_RE.match(d)
                                and os.path.isdir(os.path.join(self.root, d)))
        if not self.available:
            raise ValueError(f"{self.root}: no synset folders (8-digit names) found")
        self.synsets = self._select(synsets)
        super().__init__(**opts)

    def __str__(self) -> str:
        return f"shapenet:{self.root}"

    def _names(self, synset: str) -> List[str]:
        name = self.taxonomy.get(synset)
        if name is None:
            lemma, _ = _v1_csv_names(self.root, synset)
            name = lemma or synset
        return [n.strip().lower() for n in name.split(",") if n.strip()]

    def _category(self, synset: str) -> str:
        names = self._names(synset)
        return _category_name(",".join(names)) if names else synset

    def _select(self, synsets) -> List[str]:
        if synsets is None:
            return list(self.available)
        if isinstance(synsets, str):
            synsets = [s for s in synsets.split(",")]
        chosen = []
        for s in synsets:
            s = str(s).strip()
            if not s:
                continue
            if _SYNSET_RE.match(s):
                if s not in self.available:
                    raise ValueError(f"{self.root}: synset {s} not found "
                                     f"(have {', '.join(self.available)})")
                hit = [s]
            else:
                want = s.lower().replace("_", " ")
                hit = [a for a in self.available
                       if want in self._names(a) or want == self._category(a).replace("_", " ")]
                if not hit:
                    known = ", ".join(f"{a} ({self._category(a)})" for a in self.available)
                    raise ValueError(f"{self.root}: no synset named {s!r}; available: {known}")
            chosen.extend(h for h in hit if h not in chosen)
        return sorted(chosen)

    def source_name(self, meta):
        return f"shapenet-v{meta.get('version', 2)}"

    def _axes(self, record):
        return "shapenet_v1" if record.meta.get("version") == 1 else "y_up"

    def _discover(self):
        failures: List[Failure] = []
        raw = []
        for synset in self.synsets:
            names = self._names(synset)
            category = _category_name(",".join(names)) if names else synset
            _, v1_info = _v1_csv_names(self.root, synset)
            sdir = os.path.join(self.root, synset)
            for model in sorted(os.listdir(sdir)):
                mdir = os.path.join(sdir, model)
                if model.startswith(".") or not os.path.isdir(mdir):
                    continue
                v2 = os.path.join(mdir, "models", "model_normalized.obj")
                v1 = os.path.join(mdir, "model.obj")
                path, version = None, None
                if self.version in ("auto", 2) and os.path.isfile(v2):
                    path, version = v2, 2
                elif self.version in ("auto", 1) and os.path.isfile(v1):
                    path, version = v1, 1
                meta = {"synset": synset, "synset_name": ",".join(names), "model": model}
                if path is None:
                    want = {"auto": "models/model_normalized.obj or model.obj",
                            2: "models/model_normalized.obj", 1: "model.obj"}[self.version]
                    failures.append(Failure(id=sanitize_id(model), stage="discover", path=mdir,
                                            error=f"no model file ({want})", source=str(self)))
                    continue
                meta["version"] = version
                if version == 1 and model in v1_info:
                    meta.update({f"v1_{k}": v for k, v in v1_info[model].items()})
                raw.append((sanitize_id(model), category, path, meta))
        counts: Dict[str, int] = {}
        for r in raw:
            counts[r[0]] = counts.get(r[0], 0) + 1
        found = [((f"{r[3]['synset']}_{r[0]}" if counts[r[0]] > 1 else r[0]), r[1], r[2], r[3])
                 for r in raw]
        return found, failures


# --------------------------------------------------------------------------- factory

_COMMON_OPTIONS = frozenset({"split_seed", "split_fractions", "split_file", "denylist", "prepare",
                             "cache"})
def _open_solids(spec: str, arg: Optional[str], opts: dict) -> Source:
    if arg is not None:
        try:
            opts["n"] = int(arg)
        except ValueError:
            raise ValueError(f"source {spec!r}: solids:N needs an integer N") from None
    return SolidsSource(**opts)


def _folder_opener(cls):
    def open_folder(spec: str, arg: Optional[str], opts: dict) -> Source:
        return cls(os.path.expanduser(arg), **opts)
    return open_folder


class _Kind(NamedTuple):
    options: frozenset  # the kind's own keyword options (beside _COMMON_OPTIONS)
    needs_path: bool    # "kind:PATH"
    open: Callable[[str, Optional[str], dict], Source]


#: Source kind -> its options and opener (trimesh's loader-dict pattern: no if-chain).
_KINDS: Dict[str, _Kind] = {
    "solids": _Kind(frozenset({"n", "seed", "kinds", "walls", "pale"}), False, _open_solids),
    "meshes": _Kind(frozenset({"manifest", "category_from", "axes"}), True,
                    _folder_opener(MeshFolderSource)),
    "shapenet": _Kind(frozenset({"synsets", "version"}), True, _folder_opener(ShapeNetSource)),
}


def parse_spec(spec: str) -> Tuple[str, Optional[str]]:
    """``"meshes:/data/x"`` -> ``("meshes", "/data/x")``; ``"solids"`` -> ``("solids", None)``."""
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"source must be {_SPECS}, got {spec!r}")
    kind, sep, arg = spec.strip().partition(":")
    kind = kind.lower()
    if kind not in _KINDS:
        raise ValueError(f"unknown source {spec!r}: expected {_SPECS}")
    if _KINDS[kind].needs_path and not arg:
        raise ValueError(f"source {spec!r} needs a path: {kind}:PATH")
    return kind, (arg if sep else None)


def open_source(spec: Union[str, Source], **opts) -> Source:
    """Open a source from its SPEC string (see the module docstring).

    Keyword options: ``split_seed``, ``split_fractions``, ``split_file``,
    ``denylist``, ``prepare``, ``cache``; ``seed``, ``kinds``, ``n``, ``walls``, ``pale`` (solids);
    ``manifest``, ``category_from``, ``axes`` (meshes); ``synsets``,
    ``version`` (shapenet). ``None`` values are ignored.
    """
    if isinstance(spec, Source):
        return spec
    opts = {k: v for k, v in opts.items() if v is not None}
    kind, arg = parse_spec(spec)
    own = _KINDS[kind].options
    unknown = sorted(set(opts) - _COMMON_OPTIONS - own)
    if unknown:
        raise ValueError(f"source {spec!r}: unknown option(s) {unknown}; "
                         f"{kind} takes {sorted(_COMMON_OPTIONS | own)}")
    return _KINDS[kind].open(spec, arg, opts)
