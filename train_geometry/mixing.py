"""Training on a mix of shard folders: ``--data A --data B:0.3``.

A *source* is one shard folder (``_info.json`` + shards), written ``PATH`` or ``PATH:P``.

Probabilities (:func:`mix_probabilities`): every training sample is drawn from source ``i``
with probability ``p_i``, independently of the other draws:

* no source has a ``P``: ``p_i = N_i / sum(N)`` (``N_i`` = training samples of source ``i``),
  so every sample of every source is equally likely, as with one merged manifest;
* some have one: those get ``p_i = P_i`` (a probability, ``sum P < 1``) and the others share
  ``1 - sum P`` in proportion to their ``N_i``;
* all have one: the ``P_i`` are relative weights, ``p_i = P_i / sum(P)`` (``A:2 B:1`` draws
  two thirds from ``A``).

Within a source, samples come as from a single folder (:func:`train_geometry.data.make_train_loader`):
shards drawn with replacement (or cycled), a shuffle buffer over the mixed stream. A sample of
source ``i`` therefore appears with probability about ``p_i / N_i`` per draw.

Epoch: unless ``steps_per_epoch`` is given, an epoch is ``sum(N) // (world * batch)`` steps,
i.e. as many draws as the sources have samples together; source ``i`` contributes
``p_i * sum(N)`` of them in expectation, ``p_i * sum(N) / N_i`` passes over its data
(``passes_per_epoch`` in ``config.yaml``).

Determinism (the stream is :func:`train_geometry.data.train_loader`'s): the source of each
draw comes from ``np.random.default_rng`` seeded by ``(seed, start_step, rank, worker)``, each
source's shard stream from a seed derived from ``(seed, source index)``; the same seed, start
step and worker layout give the same batches. A single source uses exactly the single-folder
stream (same batches as before).
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from . import data as _data

__all__ = ["DataSource", "Mix", "parse_source", "parse_sources", "source_paths",
           "mix_probabilities", "resolve_mix", "make_train_loader", "measure_framing"]

log = logging.getLogger(__name__)

DataSpec = Union[str, os.PathLike, Sequence[Union[str, os.PathLike]]]


@dataclass(frozen=True)
class DataSource:
    """One shard folder and its optional mixing weight (see the module docstring)."""

    path: str
    weight: Optional[float] = None

    def spec(self) -> str:
        return self.path if self.weight is None else f"{self.path}:{self.weight:g}"


def parse_source(spec: Union[str, os.PathLike]) -> DataSource:
    """``"PATH"`` or ``"PATH:P"`` -> :class:`DataSource` (a ``:`` followed by something that is
    not a number belongs to the path)."""
    s = os.fspath(spec)
    if not isinstance(s, str) or not s:
        raise ValueError(f"data source must be a non-empty 'PATH' or 'PATH:WEIGHT', got {spec!r}")
    path, weight = s, None
    head, sep, tail = s.rpartition(":")
    if sep and head:
        try:
            weight = float(tail)
        except ValueError:
            weight = None
        else:
            path = head
            if not math.isfinite(weight) or weight <= 0:
                raise ValueError(f"data source {s!r}: weight must be a positive number, "
                                 f"got {tail!r} (leave a source out instead of weighting it 0)")
    return DataSource(os.path.expanduser(path), weight)


def parse_sources(data: DataSpec) -> Tuple[DataSource, ...]:
    """Sources of a ``data_dir`` (one spec or a sequence of specs); the same folder twice is an
    error."""
    specs = [data] if isinstance(data, (str, os.PathLike)) else list(data)
    if not specs:
        raise ValueError("no data source given")
    out = tuple(parse_source(s) for s in specs)
    seen: Dict[str, str] = {}
    for src in out:
        real = os.path.realpath(src.path)
        if real in seen:
            raise ValueError(f"data sources {seen[real]!r} and {src.path!r} are the same folder")
        seen[real] = src.path
    return out


def source_paths(data: DataSpec) -> List[str]:
    """The folders of a ``data_dir`` (weights dropped)."""
    return [s.path for s in parse_sources(data)]


def mix_probabilities(weights: Sequence[Optional[float]], counts: Sequence[int]) -> np.ndarray:
    """Per-draw probability of each source (rules in the module docstring).

    Parameters
    ----------
    weights : (k,) float or None each; counts : (k,) int, training samples per source.

    Returns
    -------
    (k,) float64, summing to 1.
    """
    if len(weights) != len(counts) or not weights:
        raise ValueError("mix_probabilities: weights and counts must be non-empty and match")
    n = np.asarray(counts, dtype=np.float64)
    if np.any(n <= 0):
        raise ValueError(f"mix_probabilities: every source needs samples, got counts {list(counts)}")
    given = np.array([w is not None for w in weights])
    w = np.array([0.0 if x is None else float(x) for x in weights])
    if given.all():
        return w / w.sum()
    fixed = w[given].sum()
    if fixed >= 1:
        raise ValueError(f"weights of the weighted sources sum to {fixed:g}, leaving nothing for "
                         "the unweighted ones: weights mixed with unweighted sources are "
                         "probabilities (sum < 1); weight every source for relative weights")
    p = np.where(given, w, (1 - fixed) * n / n[~given].sum())
    return p / p.sum()


@dataclass(frozen=True)
class Mix:
    """Resolved sources of one split: their :class:`~train_geometry.data.SplitInfo` and
    per-draw probabilities."""

    sources: Tuple[DataSource, ...]
    infos: Tuple[_data.SplitInfo, ...]
    probabilities: Tuple[float, ...]

    @property
    def num_samples(self) -> int:
        return int(sum(i.num_samples for i in self.infos))

    @property
    def paths(self) -> List[str]:
        return [s.path for s in self.sources]

    @property
    def single(self) -> bool:
        """One source (its weight, if any, changes nothing): the single-folder stream."""
        return len(self.sources) == 1

    @property
    def grid(self) -> Optional[int]:
        """The generators' grid, when the manifests record one (they must agree)."""
        grids = {i.grid for i in self.infos if i.grid}
        if len(grids) > 1:
            raise ValueError("data sources record different grids: "
                             + ", ".join(f"{s.path}: {i.grid}" for s, i in zip(self.sources,
                                                                              self.infos)))
        return grids.pop() if grids else None

    def describe(self, samples_per_epoch: Optional[int] = None) -> List[Dict[str, Any]]:
        """One dict per source for ``config.yaml``: ``path``, ``weight`` (as given),
        ``probability``, ``samples`` and, with ``samples_per_epoch``, ``passes_per_epoch``."""
        out = []
        for s, i, p in zip(self.sources, self.infos, self.probabilities):
            d = {"path": os.path.abspath(s.path), "weight": s.weight, "probability": float(p),
                 "samples": int(i.num_samples)}
            if samples_per_epoch is not None:
                d["passes_per_epoch"] = float(p * samples_per_epoch / max(i.num_samples, 1))
            out.append(d)
        return out


def resolve_mix(data: DataSpec, split: str) -> Mix:
    """Read the manifests of every source for ``split`` and work out the probabilities."""
    sources = parse_sources(data)
    infos = tuple(_data.split_info(s.path, split) for s in sources)
    for s, i in zip(sources, infos):
        if i.num_samples <= 0:
            raise ValueError(f"{s.path}: split {split!r} has no samples")
    p = mix_probabilities([s.weight for s in sources], [i.num_samples for i in infos])
    return Mix(sources, infos, tuple(float(x) for x in p))


def make_train_loader(mix: Mix, split: str, cfg: _data.LoaderConfig, *, rank: int = 0,
                      world: int = 1, start_step: int = 0):
    """Infinite training loader over a :class:`Mix` (:func:`train_geometry.data.train_loader`
    of its folders; batches as in :mod:`train_geometry.data`). A single source gives exactly
    :func:`train_geometry.data.make_train_loader`'s stream. ``split`` names the split the
    mix was resolved for."""
    if any(info.name != split for info in mix.infos):
        raise ValueError(f"make_train_loader: the mix was resolved for split "
                         f"{mix.infos[0].name!r}, not {split!r}")
    return _data.train_loader(mix.paths, mix.infos, None if mix.single else mix.probabilities,
                              cfg, rank=rank, world=world, start_step=start_step)


def measure_framing(mix: Mix, split: str = "train", max_samples: int = 256) -> Dict[str, Any]:
    """:func:`train_geometry.data.measure_framing` of a mix: ``fill`` is the
    probability-weighted mean of the sources' median fills, ``fill_p10``/``fill_p90`` the
    smallest/largest of theirs, ``samples`` the total measured."""
    parts = [_data.measure_framing(p, split, max_samples=max_samples) for p in mix.paths]
    if len(parts) == 1:
        return parts[0]
    w = np.asarray(mix.probabilities)
    return {"fill": float(np.dot(w, [f["fill"] for f in parts])),
            "threshold": int(parts[0]["threshold"]),
            "samples": int(sum(f["samples"] for f in parts)),
            "fill_p10": float(min(f["fill_p10"] for f in parts)),
            "fill_p90": float(max(f["fill_p90"] for f in parts))}
