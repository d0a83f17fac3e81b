"""Checks of the stress corpus (tests/corpus.py) against ``render.Tracer``.

For every mesh: ``n_ortho`` orthographic and ``n_persp`` perspective views in random
directions from outside the bounding sphere. Every view must trace without an exception and
give finite, non-negative thickness no larger than the bounding diameter. Orthographic
views also give the volume identity V = sum(thickness) x pixel area:

* ``expect="solid"``: |V / known volume - 1| <= :data:`tests.corpus.REL_TOL` (2 %); meshes
  with holes beyond the stated size (:func:`beyond_stated_size`: the class ``holes_r10``,
  an actual hole radius above ``MAX_HOLE_RADIUS``, holes that cut the part apart or
  through a cross-section, holes that took more than ``MAX_BULGE`` of the volume beyond
  their loops) are held
  to the stated bound instead (:func:`stated_bound_failures`, :func:`held_failures`);
* ``expect="shell"``: no flood, V <= 1.05 x surface area x shell thickness (every crossing
  counts one shell; the sum of the crossings over the image is at most the area), and on
  every view and pixel thickness <= extent + hits x shell;
* ``expect="any"`` with a volume (a single-surface vase whose neck is so narrow that the
  winding number calls its inside closed): V <= that volume (the capped vase) + 2 %.

:func:`summarize` folds the results into the per-class table of docs/thickness.md.
"""

from __future__ import annotations

import time
import traceback
import zlib
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np

from render import Camera, look_at
from render.raycast import TraceOptions, Tracer

from tests.corpus import ANY, REL_TOL, SHELL, SOLID, Case

INFO_KEYS = ("solid_bodies", "shell_bodies", "uncertain_bodies")


@dataclass
class ViewResult:
    """One traced view: ``volume`` (orthographic only), its relative error (solid cases),
    the share of hit pixels flagged unresolved, and the hit pixels."""

    kind: str
    volume: Optional[float]
    error: Optional[float]
    unresolved: float
    hit: int


@dataclass
class CaseResult:
    name: str
    cls: str
    expect: str
    faces: int
    views: List[ViewResult] = field(default_factory=list)
    info: Dict[str, int] = field(default_factory=dict)
    failures: List[str] = field(default_factory=list)
    seconds: float = 0.0
    beyond: List[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failures

    @property
    def max_error(self) -> Optional[float]:
        errs = [abs(v.error) for v in self.views if v.error is not None]
        return max(errs) if errs else None


def view_rng(seed: int, name: str) -> np.random.Generator:
    """The random views of one mesh: ``default_rng([seed, crc32(name)])`` (the same views
    in a subset as in the full corpus)."""
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def bounding_sphere(mesh):
    """``(centre (3,) float64, radius)``: the bounding box's centre and the largest vertex
    distance from it (the sphere the random views stay outside of)."""
    v = np.asarray(mesh.vertices, np.float64)
    centre = 0.5 * (v.min(0) + v.max(0))
    return centre, float(np.sqrt(((v - centre) ** 2).sum(1).max()))


def add_corpus_arguments(ap, classes_help: str) -> None:
    """The corpus draw's options shared by the scripts that run it (``--seed``,
    ``--view-seed``, ``--classes``) on the ``argparse.ArgumentParser`` ``ap``."""
    from tests.corpus import CLASSES

    ap.add_argument("--seed", type=int, default=0, help="corpus seed (default 0)")
    ap.add_argument("--view-seed", type=int, default=1, help="seed of the views (default 1)")
    ap.add_argument("--classes", nargs="+", choices=list(CLASSES), metavar="CLASS",
                    help=classes_help)


def random_views(centre, radius, rng, px=256, n_ortho=4, n_persp=1):
    """``[(kind, Camera)]``: orthographic cameras 3 radii away framing the bounding sphere
    (half-extent 1.01 radius) and perspective ones 1.1-3 radii away (all outside the
    sphere), in uniformly random directions with random up vectors."""
    out = []
    for i in range(n_ortho + n_persp):
        d = _unit(rng)
        up = _unit(rng)
        while abs(up @ d) > 0.9:
            up = _unit(rng)
        if i < n_ortho:
            pose = look_at(centre + 3.0 * radius * d, centre, up)
            out.append(("ortho", Camera.orthographic(px, px, 1.01 * radius, 1.01 * radius,
                                                     pose)))
        else:
            dist = float(rng.uniform(1.1, 3.0)) * radius
            yfov = min(2.0 * np.arcsin(radius / dist) * 1.05, 2.6)
            out.append(("persp", Camera.perspective(px, px, yfov,
                                                    look_at(centre + dist * d, centre, up))))
    return out


def check_case(case: Case, rng: np.random.Generator, px: int = 256, n_ortho: int = 4,
               n_persp: int = 1, options: Optional[TraceOptions] = None) -> CaseResult:
    """Trace ``case`` from random views and check it (see the module docstring)."""
    t0 = time.perf_counter()
    res = CaseResult(case.name, case.cls, case.expect, int(len(case.mesh.faces)),
                     beyond=beyond_stated_size(case))
    mesh = case.mesh
    centre, radius = bounding_sphere(mesh)
    diameter = 2.0 * radius
    try:
        tracer = Tracer(mesh, options)
        res.info = {k: int(x) for k, x in tracer.info.items() if isinstance(x, (int, np.integer))}
        shell = tracer.options.shell_thickness * tracer.scale
        area = float(mesh.area)
    except Exception as exc:  # noqa: BLE001 - every failure is recorded, none is fatal
        res.failures.append(f"Tracer: {type(exc).__name__}: {exc}")
        res.seconds = time.perf_counter() - t0
        return res
    for kind, cam in random_views(centre, radius, rng, px, n_ortho, n_persp):
        try:
            layers = tracer.trace(cam)
        except Exception as exc:  # noqa: BLE001
            msg = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            res.failures.append(f"{kind} view from {np.round(cam.position, 4).tolist()}: {msg}")
            continue
        t = layers.thickness
        hit = int(layers.mask.sum())
        bad = []
        if not np.isfinite(t).all():
            bad.append(f"{int((~np.isfinite(t)).sum())} non-finite")
        elif (t < 0).any():
            bad.append(f"{int((t < 0).sum())} negative")
        elif t.max() > diameter * (1 + 1e-5):
            bad.append(f"max {t.max():.4g} > bounding diameter {diameter:.4g}")
        if case.expect == SHELL and np.isfinite(t).all():
            # no flood: material only between crossings, plus one shell per crossing (a
            # solid with holes may count material where a hole's missing face would be)
            excess = t - (layers.extent + layers.hits * shell * (1 + 1e-5)
                          + 1e-5 * tracer.scale)
            if (excess > 0).any():
                bad.append(f"{int((excess > 0).sum())} pixels thicker than extent + hits x "
                           "shell")
        vol = err = None
        if kind == "ortho":
            vol = float(t.astype(np.float64).sum()) * cam.pixel_area_at()
            if case.expect == SOLID:
                err = vol / case.volume - 1.0
                if abs(err) > REL_TOL:
                    bad.append(f"volume {vol:.5g} vs {case.volume:.5g} ({err:+.1%})")
            elif case.expect == SHELL:
                cap = (1.05 * area + 4 * cam.pixel_area_at()) * shell
                if vol > cap:
                    bad.append(f"flood: volume {vol:.4g} > area x shell {cap:.4g}")
            elif case.volume is not None:  # ambiguous: filled or thin, never more than full
                over = vol / case.volume - 1.0
                if over > REL_TOL:
                    bad.append(f"volume {vol:.5g} over the filled {case.volume:.5g} "
                               f"({over:+.1%})")
        res.views.append(ViewResult(kind, vol, err,
                                    float(layers.unresolved.sum()) / max(hit, 1), hit))
        if bad:
            res.failures.append(f"{kind} view: " + "; ".join(bad))
    res.seconds = time.perf_counter() - t0
    return res


# beyond the stated hole size (docs/thickness.md, "Limits of the inside rule"): the class
# holes_r10 (radius 10 % of the diagonal, as wide as the object is thick: it cuts a slice
# out of a thin cone, drill handle or channel that no fan across the boundary restores),
# and in any class a hole whose actual radius (tests.corpus.hole_radius: a coarse mesh's
# long faces reach far beyond the cut's radius) is above MAX_HOLE_RADIUS x the diagonal,
# or holes that cut a body of the closed original apart or through a whole cross-section
# (tests.corpus.cut_apart, cut_through: a chain link or a handle cut open; the material in
# the cut lies between separate pieces or ends, which the fans close each on its own),
# or holes that took more than MAX_BULGE x the volume beyond their loops (tests.corpus.
# hole_bulge: a part's end, a stretch of a convex edge beyond its chords: what no fill of
# the loops alone can know).
# What is guaranteed there instead: no exception, finite thickness no larger than the
# bounding diameter, never more volume than the closed original's + OVERFILL_BEYOND, and,
# where the mesh is one body judged solid (not uncertain or a shell), at most
# UNDERFILL_SOLID short of it (measured: -20.8 % at most on seeds 0, 1, 2, 6-9)
BEYOND_LIMIT = {"holes_r10"}
MAX_HOLE_RADIUS = 0.1
MAX_BULGE = 0.01
OVERFILL_BEYOND = 0.03
UNDERFILL_SOLID = 0.25


def beyond_stated_size(case: Case) -> List[str]:
    """Why ``case`` is beyond the stated hole size (empty: within it, held to 2 %)."""
    out = []
    if case.cls in BEYOND_LIMIT:
        out.append(f"class {case.cls}")
    if case.reach is not None and case.reach > MAX_HOLE_RADIUS:
        out.append(f"hole radius {case.reach:.3f} x diagonal > {MAX_HOLE_RADIUS:g}")
    if case.split or case.through:
        out.append("holes cut the part apart" if case.split else "holes cut through the part")
    if case.bulge is not None and case.bulge > MAX_BULGE:
        out.append(f"holes took {100 * case.bulge:.2f} % of the volume beyond their loops "
                   f"> {100 * MAX_BULGE:g} %")
    return out


def stated_bound_failures(r: "CaseResult") -> List[str]:
    """What breaks the guarantee beyond the stated hole size for one result (empty: kept)."""
    out = [f for f in r.failures if "volume" not in f or "flood" in f]
    errs = [v.error for v in r.views if v.error is not None]
    if not errs:
        out.append("no volume measured")
    elif max(errs) > OVERFILL_BEYOND:
        out.append(f"volume +{100 * max(errs):.1f} % over the closed original's (bound "
                   f"+{100 * OVERFILL_BEYOND:.0f} %)")
    elif r.info["bodies"] == 1 and r.info["solid_bodies"] == 1 and min(errs) < -UNDERFILL_SOLID:
        out.append(f"one solid body {100 * min(errs):.1f} % short (bound "
                   f"-{100 * UNDERFILL_SOLID:.0f} %)")
    return out


def held_failures(results: Sequence[CaseResult]) -> List[CaseResult]:
    """The results that fail what is stated for them: the 2 % check (and every other)
    within the stated hole size, :func:`stated_bound_failures` beyond it."""
    return [r for r in results if not r.ok and (not r.beyond or stated_bound_failures(r))]


@dataclass
class ClassRow:
    """One row of the per-class table."""

    cls: str
    expect: str
    meshes: int = 0
    failed: int = 0
    views: int = 0
    errors: List[float] = field(default_factory=list)
    unresolved: List[float] = field(default_factory=list)
    bodies: Dict[str, int] = field(default_factory=lambda: {k: 0 for k in INFO_KEYS})
    has_uncertain: bool = False
    faces: int = 0
    seconds: float = 0.0
    hole: float = 0.0

    @property
    def mean_error(self) -> Optional[float]:
        return float(np.mean(self.errors)) if self.errors else None

    @property
    def max_error(self) -> Optional[float]:
        return float(np.max(self.errors)) if self.errors else None


def summarize(results: Sequence[CaseResult], cases: Optional[Dict[str, Case]] = None
              ) -> Dict[str, ClassRow]:
    """Per-class rows (in order of first appearance)."""
    rows: Dict[str, ClassRow] = {}
    for r in results:
        row = rows.setdefault(r.cls, ClassRow(r.cls, r.expect))
        row.meshes += 1
        row.failed += not r.ok
        row.views += len(r.views)
        row.faces = max(row.faces, r.faces)
        row.seconds += r.seconds
        row.errors += [abs(v.error) for v in r.views if v.error is not None]
        row.unresolved += [v.unresolved for v in r.views]
        for k in INFO_KEYS:
            row.bodies[k] += r.info.get(k, 0)
        row.has_uncertain |= "uncertain_bodies" in r.info
        if cases is not None and cases.get(r.name) is not None and cases[r.name].hole:
            row.hole = max(row.hole, cases[r.name].hole)
    return rows


def _pct(x: Optional[float]) -> str:
    return "—" if x is None else f"{100 * x:.2f} %"


def table(rows: Dict[str, ClassRow]) -> str:
    """The per-class table as Markdown."""
    lines = ["| class | expect | meshes | failed | views | mean \\|vol err\\| | max \\|vol err\\| "
             "| unresolved rays | bodies solid / shell / uncertain | max faces | largest hole "
             "| s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|"]
    for r in rows.values():
        b = r.bodies
        unc = str(b["uncertain_bodies"]) if r.has_uncertain else "n/a"
        lines.append(
            f"| {r.cls} | {r.expect} | {r.meshes} | {r.failed} | {r.views} | "
            f"{_pct(r.mean_error)} | {_pct(r.max_error)} | "
            f"{_pct(float(np.mean(r.unresolved)) if r.unresolved else None)} | "
            f"{b['solid_bodies']} / {b['shell_bodies']} / {unc} | {r.faces} | "
            f"{(f'{r.hole:.3f}' if r.hole else '—')} | {r.seconds:.1f} |")
    return "\n".join(lines)


__all__ = ["ViewResult", "CaseResult", "ClassRow", "view_rng", "random_views", "check_case",
           "beyond_stated_size", "stated_bound_failures", "held_failures", "summarize",
           "table", "SOLID", "SHELL", "ANY"]
