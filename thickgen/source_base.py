"""Records, model-level splits and the :class:`Source` base class.

Subclasses (in :mod:`thickgen.sources`) only discover models; naming rules,
splits, denylists, caching and error handling live here.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import re
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from .failures import Failure, MeshLoadError, read_denylist
from .meshes import LoadedMesh, PrepareOptions, load_mesh_file

__all__ = ["MeshRecord", "Source", "sanitize_id", "assign_split", "read_split_file",
           "DEFAULT_FRACTIONS"]

log = logging.getLogger(__name__)

DEFAULT_FRACTIONS = {"train": 0.8, "val": 0.1, "test": 0.1}


def sanitize_id(text: str) -> str:
    """An id or category safe for webdataset keys: ``[A-Za-z0-9_-]`` only (no dots)."""
    out = re.sub(r"[^A-Za-z0-9_\-]+", "_", str(text)).strip("_")
    return out or "x"


@dataclass(frozen=True)
class MeshRecord:
    """One model of a source.

    Attributes
    ----------
    id : str
        Unique within the source, ``[A-Za-z0-9_-]`` (no dots).
    category : str
        Category name, same character set.
    source : str
        ``"solids"``, ``"meshes"``, ``"shapenet-v1"`` or ``"shapenet-v2"``.
    path : str
        Absolute path of the model file (``""`` for solids).
    split : str
        ``"train"``, ``"val"``, ``"test"`` (or the split file's name, or
        ``"unlisted"`` for models a split file leaves out).
    meta : dict
        Provenance (synset, raw model name, kind, index, axes...).
    """

    id: str
    category: str
    source: str
    path: str
    split: str
    meta: Mapping[str, Any] = field(default_factory=dict, compare=False, hash=False)


# --------------------------------------------------------------------------- splits

def _check_fractions(fractions) -> Dict[str, float]:
    if fractions is None:
        return dict(DEFAULT_FRACTIONS)
    if not isinstance(fractions, Mapping):
        fr = list(fractions)
        names = ["train", "val", "test"][:len(fr)]
        if len(fr) > 3:
            raise ValueError(f"give at most 3 split fractions (train, val, test), got {fr}")
        fractions = dict(zip(names, fr))
    fractions = {str(k): float(v) for k, v in fractions.items()}
    total = sum(fractions.values())
    if any(v < 0 for v in fractions.values()) or not abs(total - 1.0) < 1e-6:
        raise ValueError(f"split fractions must be >= 0 and sum to 1, got {fractions}")
    return fractions


def assign_split(model_id: str, seed: int, fractions: Mapping[str, float]) -> str:
    """Deterministic split of one model from (seed, id) alone."""
    digest = hashlib.sha256(f"{int(seed)}:{model_id}".encode()).digest()
    u = int.from_bytes(digest[:8], "big") / 2.0 ** 64
    acc = 0.0
    last = None
    for name, frac in fractions.items():
        acc += frac
        last = name if frac > 0 else last
        if u < acc and frac > 0:
            return name
    return last


def read_split_file(path: str) -> Dict[str, str]:
    """``id -> split`` from a CSV or JSON split file.

    CSV: columns ``id,split`` (header optional); a header with ``modelId``
    (ShapeNet's ``all.csv``) or ``model_id`` / ``model`` uses that column.
    JSON: ``{"id": "split"}`` or ``{"split": ["id", ...]}``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: split file not found")
    out: Dict[str, str] = {}
    if path.lower().endswith(".json"):
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
        if not isinstance(data, dict):
            raise ValueError(f"{path}: JSON split file must be an object")
        for k, v in data.items():
            if isinstance(v, list):
                out.update({str(i): str(k) for i in v})
            else:
                out[str(k)] = str(v)
        return out
    with open(path, newline="", encoding="utf-8") as f:
        rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
    if not rows:
        return out
    head = [c.strip().lower() for c in rows[0]]
    if "split" in head:
        s = head.index("split")
        for name in ("modelid", "model_id", "model", "id"):
            if name in head:
                i = head.index(name)
                break
        else:
            raise ValueError(f"{path}: split CSV header needs an id column (id or modelId)")
        rows = rows[1:]
    else:
        i, s = 0, 1
    for r in rows:
        if len(r) <= max(i, s):
            raise ValueError(f"{path}: split CSV row {r} has too few columns")
        out[r[i].strip()] = r[s].strip()
    return out


# --------------------------------------------------------------------------- base

class Source:
    """A set of models with deterministic ids, categories and splits.

    Parameters (common to every source; keyword-only)
    ----------
    split_seed : int
        Seed of the model-level split.
    split_fractions : dict or sequence
        ``{"train": 0.8, "val": 0.1, "test": 0.1}`` (default) or ``(0.8, 0.1, 0.1)``.
    split_file : path, optional
        Explicit ``id -> split`` (overrides fractions).
    denylist : path or list of paths, optional
        Models to leave out (see :mod:`thickgen.failures`).
    prepare : PrepareOptions or dict, optional
        Loading and preparation options (a dict gives the fields of
        :class:`~thickgen.meshes.PrepareOptions`, e.g. ``{"max_faces": 500000}``).
    cache : MeshCache or path, optional
        On-disk cache of prepared meshes (file sources only).
    """

    kind = "base"

    def __init__(self, *, split_seed: int = 0, split_fractions=None, split_file=None,
                 denylist=None, prepare: Optional[PrepareOptions] = None, cache=None):
        self.split_seed = int(split_seed)
        self.split_fractions = _check_fractions(split_fractions)
        self.split_file = (os.path.expanduser(os.fspath(split_file)) if split_file is not None
                           else None)
        self._split_map = read_split_file(self.split_file) if self.split_file else None
        self.denied: Dict[str, str] = read_denylist(denylist, source_kind=self.kind)
        if isinstance(prepare, Mapping):  # from JSON/YAML configs and --source-option
            unknown = sorted(set(prepare) - set(PrepareOptions.__dataclass_fields__))
            if unknown:
                raise ValueError(f"prepare: unknown options {unknown}; known: "
                                 f"{sorted(PrepareOptions.__dataclass_fields__)}")
            prepare = PrepareOptions(**prepare)
        self.prepare = prepare if prepare is not None else PrepareOptions()
        if not isinstance(self.prepare, PrepareOptions):
            raise ValueError(f"prepare must be a PrepareOptions, got {type(self.prepare).__name__}")
        if cache is not None and not hasattr(cache, "get_or_create"):
            from .cache import MeshCache
            cache = MeshCache(cache)
        self.cache = cache
        self._records: Optional[List[MeshRecord]] = None
        self._index: Optional[Dict[Any, MeshRecord]] = None
        self._failures: List[Failure] = []

    # subclasses: return (list of (id, category, path, meta), failures)
    def _discover(self) -> Tuple[List[Tuple[str, str, str, dict]], List[Failure]]:
        raise NotImplementedError

    def _split_of(self, model_id: str, meta: Mapping) -> str:
        if self._split_map is not None:
            for k in (model_id, meta.get("model"), f"{meta.get('synset')}/{meta.get('model')}"):
                if k is not None and k in self._split_map:
                    return sanitize_id(self._split_map[k])
            return "unlisted"
        return assign_split(model_id, self.split_seed, self.split_fractions)

    def _ensure(self) -> List[MeshRecord]:
        if self._records is None:
            found, failures = self._discover()
            records = []
            for model_id, category, path, meta in found:
                if model_id in self.denied or meta.get("model") in self.denied:
                    continue
                records.append(MeshRecord(id=model_id, category=category,
                                          source=self.source_name(meta), path=path,
                                          split=self._split_of(model_id, meta), meta=meta))
            records.sort(key=lambda r: r.id)
            ids = [r.id for r in records]
            if len(set(ids)) != len(ids):  # guaranteed by the subclasses; checked anyway
                raise RuntimeError(f"{self}: duplicate model ids")
            self._records = records
            self._failures = sorted(failures, key=lambda f: f.id)
        return self._records

    def source_name(self, meta: Mapping) -> str:
        return self.kind

    # ------------------------------------------------------------------ public
    def records(self, split: Union[None, str, Sequence[str]] = None) -> List[MeshRecord]:
        """Loadable-looking models, sorted by id; ``split`` filters (a name or names)."""
        recs = self._ensure()
        if split is None:
            return list(recs)
        wanted = {split} if isinstance(split, str) else set(split)
        return [r for r in recs if r.split in wanted]

    @property
    def failures(self) -> List[Failure]:
        """Models found but not loadable at discovery (e.g. an empty model folder)."""
        self._ensure()
        return list(self._failures)

    def get(self, model_id: str) -> MeshRecord:
        """The record with this id (``KeyError`` naming the id if unknown)."""
        if self._index is None:
            self._index = {}
            for r in self._ensure():
                self._index.setdefault(r.meta.get("model"), r)
            self._index.update({r.id: r for r in self._records})
        if model_id in self._index:
            return self._index[model_id]
        if model_id in self.denied:
            raise KeyError(f"{model_id}: denylisted ({self.denied[model_id]})")
        for f in self._failures:
            if f.id == model_id:
                raise KeyError(f"{model_id}: not loadable ({f.error})")
        raise KeyError(f"{model_id}: no such model in {self}")

    def __len__(self) -> int:
        return len(self._ensure())

    def __iter__(self):
        return iter(self.records())

    def categories(self) -> Dict[str, int]:
        """``category -> number of models`` (sorted by name)."""
        out: Dict[str, int] = {}
        for r in self._ensure():
            out[r.category] = out.get(r.category, 0) + 1
        return dict(sorted(out.items()))

    def split_counts(self) -> Dict[str, Dict[str, int]]:
        """``split -> category -> count``."""
        out: Dict[str, Dict[str, int]] = {}
        for r in self._ensure():
            d = out.setdefault(r.split, {})
            d[r.category] = d.get(r.category, 0) + 1
        return {k: dict(sorted(v.items())) for k, v in sorted(out.items())}

    def load(self, record: Union[MeshRecord, str]) -> LoadedMesh:
        """Load and prepare one model.

        Raises
        ------
        MeshLoadError
            For any model that cannot be used (the generator records it and skips).
        """
        if isinstance(record, str):
            record = self.get(record)
        if record.id in self.denied:
            raise MeshLoadError(record.path or record.id, f"denylisted: {self.denied[record.id]}",
                                stage="denylist")
        try:
            return self._load(record)
        except MeshLoadError:
            raise
        except (MemoryError, RecursionError) as exc:
            raise MeshLoadError(record.path or record.id, f"{type(exc).__name__}",
                                stage="load") from exc
        except Exception as exc:  # any other error in third-party parsing: skip the model
            raise MeshLoadError(record.path or record.id, f"{type(exc).__name__}: {exc}",
                                stage="load") from exc

    def _axes(self, record: MeshRecord):
        return "y_up"

    def _load(self, record: MeshRecord) -> LoadedMesh:
        axes = self._axes(record)

        def create():
            return load_mesh_file(record.path, axes=axes, options=self.prepare, record=record)

        if self.cache is None:
            return create()
        key = dict(self.prepare.key())
        key["axes"] = np.asarray(axes if not isinstance(axes, str) else [axes]).tolist()
        return self.cache.get_or_create(record.path, key, create, record=record)

    def summary(self, records: Optional[Sequence[MeshRecord]] = None) -> Dict[str, Any]:
        """Counts for reports: models, categories, splits, failed, denylisted.

        ``records`` (default: all) restricts the counts, e.g. to the loadable ones.
        """
        recs = self._ensure() if records is None else list(records)
        cats: Dict[str, int] = {}
        per_split: Dict[str, Dict[str, int]] = {}
        for r in recs:
            cats[r.category] = cats.get(r.category, 0) + 1
            d = per_split.setdefault(r.split, {})
            d[r.category] = d.get(r.category, 0) + 1
        per_split = {k: dict(sorted(v.items())) for k, v in sorted(per_split.items())}
        return {
            "source": str(self),
            "models": len(recs),
            "categories": dict(sorted(cats.items())),
            "splits": {k: sum(v.values()) for k, v in per_split.items()},
            "split_categories": per_split,
            "failed": [f.to_dict() for f in self._failures],
            "denylisted": dict(sorted(self.denied.items())),
        }
