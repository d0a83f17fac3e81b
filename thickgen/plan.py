"""Generation configuration and the deterministic plan of shards.

The plan is a pure function of the configuration and the source's records: which model
views go into which shard, in which order, with which seed. It never depends on the
number of workers, the backend or the shard range being run, which is what makes the
output bytes reproducible.

* Models are sorted, shuffled within their category and interleaved across categories
  proportionally (a seeded, stratified mix), so every shard holds a mix of categories.
* Each model gets ``views_per_model`` views (or ``num_samples`` are spread evenly over the
  models); the views of one model are consecutive in the plan, so a worker loads a mesh
  and builds its Embree scene once per shard.
* The flat list is cut into shards of ``samples_per_shard``; inside a shard the write
  order is a seeded permutation (a shard is a mix even before the trainer's shuffle).
* Sample seeds come from ``np.random.SeedSequence((seed, model id, view))``.
* Every shard carries an ordered **reserve**: a seeded list of candidate models (up to
  :data:`RESERVE_MODELS` of the whole mix) whose extra views replace, in write order, the
  views of models that fail in that shard. Reserve slot ``j`` of shard ``k`` is view
  ``base + k * slots + j`` of candidate ``(j // views) % len(reserve)``: view indices that
  no planned sample and no other shard's reserve uses, so keys stay unique. Which slots
  are used depends only on which models fail (a property of the models), never on the
  timing, so the same seed gives the same bytes.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields, replace
from importlib import import_module
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from shards.cli import FLAT, check_field_types, fingerprint, flat_names, flatten, opt
from shards.manifest import shard_name
from shards.schema import make_key
from render.scene_options import AUTO_SSAA2_FACES_PER_PIXEL
from thickgen.sample import SampleConfig, sample_seed
from thickgen.views import ViewConfig

__all__ = ["GenerateConfig", "PlanItem", "ShardPlan", "resolve_source", "select_records",
           "plan_shards", "parse_shard_range"]

_PLAN_TAG = 0x7468696B  # "thik": separates the plan's random stream from sample seeds

#: candidate models in each shard's reserve
RESERVE_MODELS = 16


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a generated split (saved as ``config-{split}.json``).

    Attributes
    ----------
    source : str
        Source spec: ``solids``, ``meshes:PATH``, ``shapenet:PATH`` or
        ``python:MODULE:FACTORY`` (a plugin: ``FACTORY(**source_options)`` returns an object
        with ``records(split=None)`` and ``load(record)``).
    out : str
        Output folder.
    split : str
        Output split name (shards ``{split}-{index:06d}.tar``).
    source_split : str or None
        Which split of the source to draw models from: ``"auto"`` (default) uses ``split``
        when the source's records carry splits and all records otherwise; ``None``: all.
    source_options : dict
        Keyword arguments for the source.
    num_samples, views_per_model : int or None
        Total samples, or views per model (default 10 views per model).
    max_models : int or None
        Use only the first N models of the seeded mix.
    seed : int
    sample : SampleConfig
        What one sample looks like (``rgb_size``, ``thickness_size``, ``grid``,
        ``image_format``, ``jpeg_quality``, ``png_compression``, ``view``). Nested here, but
        flat in the on-disk form (:meth:`to_dict`, ``config-{split}.json``, the
        fingerprint) and in :meth:`from_dict`: ``{"rgb_size": 256, "view": {...}, ...}``.
    samples_per_shard : int
    model_timeout_s : float
        Per model and shard (load + its views); 0 disables.
    name : str
        Dataset name in the manifest.
    """

    # help and flags of ``thickgen generate`` (shards.cli's dataclass <-> argparse bridge);
    # ``source`` (the positional SOURCE) and ``source_options`` (--source-option) by hand
    source: str = opt("solids", cli=False)
    out: str = opt("shards", "output folder (shards, _info.json, config, failures.jsonl)",
                   runtime=True, default_text="required")  # does not change the output bytes
    split: str = opt("train", "output split name; also selects the source's split when its "
                     "models carry splits")
    source_split: Optional[str] = opt("auto", "source split to draw from ('all' for every "
                                      "model)", default_text="default: auto, the output split "
                                      "when the models carry splits")
    source_options: Mapping[str, Any] = opt(default_factory=dict, cli=False)
    num_samples: Optional[int] = opt(None, "total samples (spread over the models)",
                                     exclusive="count")
    views_per_model: Optional[int] = opt(None, "views per model (default 10)",
                                         exclusive="count")
    max_models: Optional[int] = opt(None, "use only the first N models of the mix")
    seed: int = opt(0, "run seed")
    sample: SampleConfig = field(default_factory=SampleConfig, metadata=FLAT)
    samples_per_shard: int = opt(1000, "samples per shard")
    model_timeout_s: float = opt(600.0, "seconds per model and shard before it is recorded as "
                                 "failed (0: none)", flag="--model-timeout")
    name: str = opt("thickgen", "dataset name in _info.json")

    def __post_init__(self):
        check_field_types(self)
        if not isinstance(self.sample, SampleConfig):
            raise ValueError(f"sample: expected a SampleConfig, got {type(self.sample).__name__}")
        object.__setattr__(self, "source_options", dict(self.source_options or {}))
        if not isinstance(self.source, str) or not self.source:
            raise ValueError(f"source must be a non-empty spec string, got {self.source!r}")
        shard_name(self.split, 0)  # validates the split name
        if self.num_samples is not None and self.views_per_model is not None:
            raise ValueError("give either num_samples or views_per_model, not both")
        for name in ("num_samples", "views_per_model", "max_models"):
            v = getattr(self, name)
            if v is not None and (int(v) != v or v <= 0):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if int(self.samples_per_shard) != self.samples_per_shard or self.samples_per_shard <= 0:
            raise ValueError(f"samples_per_shard must be a positive integer, "
                             f"got {self.samples_per_shard!r}")
        if self.model_timeout_s < 0:
            raise ValueError(f"model_timeout_s must be >= 0, got {self.model_timeout_s}")

    # ------------------------------------------------------------------ derived
    @property
    def effective_views_per_model(self) -> Optional[int]:
        if self.num_samples is None and self.views_per_model is None:
            return 10
        return self.views_per_model

    def to_dict(self) -> Dict[str, Any]:
        """The flat on-disk form (:func:`shards.cli.flatten`: ``sample``'s fields at the top
        level, ``view`` a mapping)."""
        return flatten(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "GenerateConfig":
        """Build from the flat form (``ValueError`` naming an unknown or wrong key)."""
        known = set(flat_names(cls))
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown configuration keys {unknown}; known: {sorted(known)}")
        d = dict(d)
        return cls(sample=SampleConfig(**_pop_sample(d)), **d)

    def fingerprint_dict(self) -> Dict[str, Any]:
        """:meth:`to_dict` without the runtime fields (``out``), and without the keys added
        after output folders existed while they hold their default (:data:`_ADDED_KEYS`), so
        those folders' hashes, and their resumes, are unchanged."""
        fp = fingerprint(self)
        for key, default in _ADDED_KEYS.items():
            if fp.get(key) == default:
                del fp[key]
        if fp.get("antialias") == "auto":  # the rule's threshold shapes the bytes too
            fp["antialias_auto_faces_per_pixel"] = AUTO_SSAA2_FACES_PER_PIXEL
        return fp

    def fingerprint(self) -> str:
        """sha256 of everything that shapes the output bytes."""
        return _sha(self.fingerprint_dict())

    def with_(self, **changes) -> "GenerateConfig":
        """A copy with flat-form keys changed (``cfg.with_(out=..., rgb_size=64)``)."""
        sample = _pop_sample(changes)
        if sample:
            changes["sample"] = replace(self.sample, **sample)
        return replace(self, **changes)


_SAMPLE_KEYS = tuple(f.name for f in fields(SampleConfig))
#: flat keys added after shards were written with the configs that lacked them, with the
#: value (flat form) that reproduces those shards' bytes: a config holding it has the
#: fingerprint it had before the key existed, so those folders resume
_ADDED_KEYS: Dict[str, Any] = {"exposure": list(SampleConfig().exposure), "antialias": "msaa4"}


def saved_config_dict(d: Dict[str, Any]) -> Dict[str, Any]:
    """The flat form of a run's saved config (``config-{split}.json``, which has
    ``config_sha256``) with the keys it lacks because it was written before they existed set
    to what it was generated with (:data:`_ADDED_KEYS`; e.g. ``antialias='msaa4'``: the
    default became ``'auto'`` later). Other mappings are returned as they are."""
    d = dict(d)
    if "config_sha256" in d:
        for key, value in _ADDED_KEYS.items():
            d.setdefault(key, value)
    return d


def _pop_sample(d: Dict[str, Any]) -> Dict[str, Any]:
    """Take the :class:`SampleConfig` keys out of the flat mapping ``d`` (``view`` as a
    :class:`ViewConfig`)."""
    sample = {k: d.pop(k) for k in _SAMPLE_KEYS if k in d}
    if "view" in sample:
        sample["view"] = _view_config(sample["view"])
    return sample


def _view_config(v: Any) -> ViewConfig:
    """``view`` of a config mapping as a :class:`ViewConfig` (``ValueError`` naming the key)."""
    if isinstance(v, ViewConfig):
        return v
    if not isinstance(v, Mapping):
        raise ValueError(f"view: expected a mapping of view settings, got {v!r} "
                         f"({type(v).__name__})")
    try:
        return ViewConfig.from_dict(dict(v))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"view{_bad_view_key(dict(v))}: {exc}") from None


def _bad_view_key(d: Dict[str, Any]) -> str:
    """``'.KEY'`` of the first view setting that is wrong on its own ('' if none is)."""
    for k, v in d.items():
        try:
            ViewConfig.from_dict({k: v})
        except (TypeError, ValueError):
            return f".{k}"
    return ""


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":"),
                                     default=str).encode("utf-8")).hexdigest()


# ---------------------------------------------------------------------------- sources
def resolve_source(spec: str, **options):
    """Open a source from its spec.

    ``python:MODULE:FACTORY`` imports ``MODULE`` and calls ``FACTORY(**options)`` -- a plugin
    hook for custom sources (the object needs ``records(split=None)`` and ``load(record)``);
    every other spec goes to :func:`thickgen.sources.open_source`.
    """
    if spec.startswith("python:"):
        parts = spec.split(":")
        if len(parts) != 3 or not parts[1] or not parts[2]:
            raise ValueError(f"source spec {spec!r}: expected python:MODULE:FACTORY")
        try:
            mod = import_module(parts[1])
        except ImportError as exc:
            raise ValueError(f"source spec {spec!r}: cannot import {parts[1]} ({exc})") from exc
        factory = getattr(mod, parts[2], None)
        if not callable(factory):
            raise ValueError(f"source spec {spec!r}: {parts[1]} has no callable {parts[2]!r}")
        try:
            src = factory(**options)
        except TypeError as exc:  # wrong or missing options
            raise ValueError(f"source spec {spec!r}: {parts[2]}(**{sorted(options)}) failed: "
                             f"{exc}") from exc
        for meth in ("records", "load"):
            if not callable(getattr(src, meth, None)):
                raise ValueError(f"source spec {spec!r}: the factory's object has no {meth}()")
        return src
    from thickgen.sources import open_source

    return open_source(spec, **options)


def select_records(source, config: GenerateConfig) -> list:
    """The source's records for this config, sorted by (category, id), keys checked unique."""
    split = config.source_split
    if split == "auto":
        recs = list(source.records())
        if any(getattr(r, "split", None) for r in recs):
            recs = [r for r in recs if r.split == config.split]
    elif split is None:
        recs = list(source.records())
    else:
        recs = list(source.records(split=split))
    recs.sort(key=lambda r: (str(r.category), str(r.id)))
    seen: Dict[str, Any] = {}
    for r in recs:
        k = make_key(r.category, r.id, 0)
        if k in seen:
            raise ValueError(f"models {seen[k].id!r} ({seen[k].path}) and {r.id!r} ({r.path}) "
                             f"give the same sample key {k[:-4]!r}; rename one")
        seen[k] = r
    return recs


# ---------------------------------------------------------------------------- plan
@dataclass(frozen=True)
class PlanItem:
    """One planned sample."""

    record: Any  # MeshRecord
    view: int
    seed: int

    @property
    def key(self) -> str:
        return make_key(self.record.category, self.record.id, self.view)


@dataclass(frozen=True)
class ShardPlan:
    """One shard: its index, file name and items in write order."""

    split: str
    index: int
    items: Tuple[PlanItem, ...]
    fingerprint: str
    models: Tuple[str, ...] = ()  # model ids in processing (model-major plan) order
    reserve: Tuple[Any, ...] = ()  # candidate records (MeshRecord) for re-drawn views
    reserve_views: int = 1  # consecutive reserve slots per candidate
    reserve_slots: int = 0  # slots per shard (the most a shard may try)
    reserve_base: int = 0  # first reserve view index of any shard

    @property
    def name(self) -> str:
        return shard_name(self.split, self.index)

    def reserve_item(self, j: int, run_seed: int) -> PlanItem:
        """Reserve slot ``j`` (``0 <= j < reserve_slots``) as a plan item."""
        if not 0 <= j < self.reserve_slots or not self.reserve:
            raise IndexError(f"{self.name}: reserve slot {j} out of range")
        rec = self.reserve[(j // self.reserve_views) % len(self.reserve)]
        view = self.reserve_base + self.index * self.reserve_slots + j
        return PlanItem(rec, view, sample_seed(run_seed, rec.id, view))



def mix_models(records: Sequence, seed: int) -> list:
    """Seeded stratified mix: shuffle within each category, then interleave categories in
    proportion to their size (each category spread evenly through the list)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & (2**63 - 1), _PLAN_TAG]))
    by_cat: Dict[str, list] = {}
    for r in records:
        by_cat.setdefault(str(r.category), []).append(r)
    keyed = []
    for ci, cat in enumerate(sorted(by_cat)):
        rs = by_cat[cat]
        perm = rng.permutation(len(rs))
        offs = rng.uniform(size=len(rs))
        for rank, (j, u) in enumerate(zip(perm, offs)):
            keyed.append(((rank + u) / len(rs), ci, rs[j]))
    keyed.sort(key=lambda t: (t[0], t[1]))
    return [t[2] for t in keyed]


def plan_shards(config: GenerateConfig, records: Sequence) -> List[ShardPlan]:
    """The full, deterministic list of shards for ``config`` over ``records``."""
    if not records:
        raise ValueError(f"source {config.source!r} has no models"
                         + (f" in split {config.split!r}" if config.source_split else ""))
    models = mix_models(records, config.seed)
    if config.max_models is not None:
        models = models[: config.max_models]
    m = len(models)
    if config.num_samples is not None:
        n = int(config.num_samples)
        counts = [n // m + (1 if i < n % m else 0) for i in range(m)]
    else:
        counts = [int(config.effective_views_per_model)] * m
    flat = [PlanItem(r, v, sample_seed(config.seed, r.id, v))
            for r, c in zip(models, counts) for v in range(c)]
    cfg_fp = config.fingerprint()
    per = int(config.samples_per_shard)
    r_views = max(1, min(max(counts), 10))
    n_reserve = min(m, RESERVE_MODELS)
    r_slots = 2 * per + r_views * RESERVE_MODELS  # every sample twice, every candidate once
    r_base = max(counts)
    out = []
    for index, start in enumerate(range(0, len(flat), per)):
        chunk = flat[start:start + per]
        rng = np.random.default_rng(np.random.SeedSequence(
            [int(config.seed) & (2**63 - 1), _PLAN_TAG, 1, index]))
        order = rng.permutation(len(chunk))
        items = tuple(chunk[i] for i in order)
        reserve = tuple(models[i] for i in rng.permutation(m)[:n_reserve])
        fp = _sha({"config": cfg_fp, "index": index,
                   "items": [[it.record.id, it.view, it.seed] for it in items],
                   "reserve": [[r.id for r in reserve], r_views, r_slots, r_base]})
        ids = tuple(dict.fromkeys(it.record.id for it in chunk))
        out.append(ShardPlan(config.split, index, items, fp, ids, reserve, r_views, r_slots,
                             r_base))
    return out


def parse_shard_range(text: Optional[str], n_shards: int) -> Tuple[int, int]:
    """``'A:B'`` -> ``(A, B)`` half-open, clipped to ``[0, n_shards]``; ``A:`` and ``:B`` work;
    a single ``'A'`` means ``A:A+1``."""
    if text is None or text == "":
        return 0, n_shards
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            lo = int(a) if a.strip() else 0
            hi = int(b) if b.strip() else n_shards
        else:
            lo = int(text)
            hi = lo + 1
    except ValueError:
        raise ValueError(f"--shard-range {text!r}: expected A:B with integers") from None
    if lo < 0 or hi < lo:
        raise ValueError(f"--shard-range {text!r}: need 0 <= A <= B")
    return min(lo, n_shards), min(hi, n_shards)
