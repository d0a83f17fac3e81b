"""Embree (embreex) thickness renderer.

Thickness at a pixel is the total length of the pixel's ray inside the material, front
to back, in world units. embreex returns the first hit of each ray and has no ``tnear``,
so all crossings are found by re-casting the live rays from just past each hit
(a step of ``TraceOptions.step`` x the mesh scale).

Inside rule (see docs/thickness.md):

* faces of **solid** bodies (closed, consistently oriented, repaired when possible; or
  open but judged closed in intent by their generalised winding number, see
  :mod:`render._prepare` and :mod:`render._inside`) drive a winding counter: +1 when the
  ray enters (the face normal points against the ray), -1 when it leaves, clamped at 0.
  The ray is inside the material while the counter is positive, so overlapping solids
  count their union once and spurious exits of grazing rays cannot produce negative or
  bogus intervals. Rays through a hole of a body solid by winding number (unmatched
  crossings, or none at all but through the fans closing its openings) get their
  intervals decided by the winding number.
* closed parts touching face to face: a ray is returned only one of two coincident faces,
  so a crossing of a *contact face* (:func:`render._intervals.contact_faces`) with a
  coincident one of the other orientation (one short cast) is an exit and an entry at once;
  rays with a clamped exit are decided by the winding number of all solid faces (1 inside
  either part; exact, from checked Embree lines, see :class:`_SolidWinding`).
* every crossing of an **open shell** (a sheet, a zero-thickness-wall mug, a lamp shade)
  adds ``shell_thickness`` x scale, unless the ray is already inside a solid. A shell
  never makes the ray "inside", so a container's cavity stays air and no ray can flood
  through the object.
* a ray is **unresolved** when its crossings cannot be made consistent: the counter
  ends above 0, an exit was clamped, it crossed open shells an odd number of times, it
  started inside a solid, or it reached ``max_hits``.

Mesh checking, cleaning and classification live in :mod:`render._prepare`, the re-cast
loops in :mod:`render._intervals`.
"""

from __future__ import annotations

import logging
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields
from typing import Optional

import numpy as np

from ._intervals import (CLAMPED, FIRST_EXIT, _camera_rays, _cast,
                         _cast_convex, _is_convex_solid, _paired, _ray_box, contact_faces,
                         contact_scenes, hull_signs, plane_keys)
from ._embree import embree_scene
from .cleaning import radius_about
from ._inside import CappedWinding, WindingField, fans, resolve_rays, unbalanced_edges
from ._prepare import SHELL, WSOLID, Prepared, prepare
from ._stacked import coincident_count, stacked_faces
from .camera import Camera

log = logging.getLogger(__name__)

__all__ = ["TraceOptions", "Tracer", "Layers", "RayLayers", "trace", "cached_tracer",
           "to_image_width_units"]

_BIG = np.float32(3.0e38)
# rays per call whose thickness is decided by the winding number (the rest keep the
# counter's value, flagged)
_MAX_RESOLVE = 65536


@dataclass(frozen=True)
class TraceOptions:
    """Options of the thickness tracer.

    Attributes
    ----------
    step : float
        Re-cast offset past each hit, relative to the mesh scale (bounding-box
        diagonal). 1e-5 skips real thin air gaps, 1e-7 gets stuck in float32.
    shell_thickness : float
        Nominal material thickness counted per crossing of an open surface, relative
        to the mesh scale.
    fill_holes : float
        Boundary loops shorter than this fraction of their body's size are filled
        before classification (0 disables), so small holes do not turn a solid into a
        shell.
    max_hits : int
        Crossings followed per ray; rays with more are cut there and marked unresolved.
    robust : bool
        Embree's robust (watertight) intersection mode. Keep it on.
    threads : int
        Threads casting ray chunks in parallel (Embree releases the GIL). 1 = serial.
    inside_tolerance : float
        A camera whose rays start inside a solid for more than this fraction of the rays
        that hit is rejected with a ValueError.
    convex_shortcut : bool
        When the whole mesh is one closed convex solid, find each ray's exit with one cast
        backwards from beyond the mesh instead of re-casting from the entry (a line meets
        a convex body's boundary at most twice); rays whose two hits do not form an
        entry/exit pair fall back to the general loop.
    hull_exit : bool
        A ray that leaves through a face on the mesh's convex hull cannot hit anything
        more: finish it there instead of casting once more to see it miss.
    hull_exit_after : float
        The hull faces cost one qhull call (up to ~10 us per hull vertex) and save about
        a tenth of a view's casts on meshes with large hull faces, so they are found only
        once the tracer has cast this many rays per mesh vertex (0: before the first
        cast). The default keeps them out of a 10-view model's setup; a long-lived tracer
        gets them. Not used for a convex solid (its shortcut needs no hull).
    """

    step: float = 1e-6
    shell_thickness: float = 0.01
    fill_holes: float = 0.25
    max_hits: int = 256
    robust: bool = True
    threads: int = 1
    inside_tolerance: float = 0.01
    convex_shortcut: bool = True
    hull_exit: bool = True
    hull_exit_after: float = 128.0

    def __post_init__(self):
        if not (0 < self.step < 1e-2):
            raise ValueError(f"TraceOptions.step must be in (0, 0.01), got {self.step}")
        if not (0 <= self.shell_thickness < 1):
            raise ValueError(f"TraceOptions.shell_thickness must be in [0, 1), got "
                             f"{self.shell_thickness}")
        if not (0 <= self.fill_holes):
            raise ValueError(f"TraceOptions.fill_holes must be >= 0, got {self.fill_holes}")
        if int(self.max_hits) != self.max_hits or self.max_hits < 1:
            raise ValueError(f"TraceOptions.max_hits must be a positive integer, got "
                             f"{self.max_hits}")
        if int(self.threads) != self.threads or self.threads < 1:
            raise ValueError(f"TraceOptions.threads must be a positive integer, got "
                             f"{self.threads}")
        if not (self.hull_exit_after >= 0):
            raise ValueError(f"TraceOptions.hull_exit_after must be >= 0, got "
                             f"{self.hull_exit_after}")


@dataclass(frozen=True, eq=False)
class RayLayers:
    """Per-ray results of :meth:`Tracer.trace_rays` (all (n,) arrays).

    Attributes
    ----------
    thickness : (n,) float32
        Path length inside the material (world units).
    extent : (n,) float32
        Last crossing minus first crossing (0 when nothing is hit).
    distance : (n,) float32
        Distance from the origin to the first crossing (0 when nothing is hit).
    hits : (n,) int32
        Surface crossings.
    unresolved : (n,) bool
        Rays whose inside/outside state could not be made consistent.
    origin_inside : (n,) bool
        Rays that started inside a solid (more exits than entries).
    """

    thickness: np.ndarray
    extent: np.ndarray
    distance: np.ndarray
    hits: np.ndarray
    unresolved: np.ndarray
    origin_inside: np.ndarray


@dataclass(frozen=True, eq=False)
class Layers:
    """Thickness image of one camera (all (H, W) arrays, row 0 at the top).

    Attributes
    ----------
    thickness : (H, W) float32
        Total path length inside the material, world units.
    extent : (H, W) float32
        Last exit minus first entry (front-to-back extent, hollows included).
    depth : (H, W) float32
        Camera-space depth (-z_cam, as pyrender's depth) of the first hit; 0 = no hit.
    hits : (H, W) int32
        Surface crossings.
    unresolved : (H, W) bool
        Rays whose inside/outside state could not be made consistent.
    camera : Camera
    """

    thickness: np.ndarray
    extent: np.ndarray
    depth: np.ndarray
    hits: np.ndarray
    unresolved: np.ndarray
    camera: Camera = field(repr=False)

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool: pixels whose ray hit the mesh."""
        return self.hits > 0

    @property
    def num_unresolved(self) -> int:
        return int(self.unresolved.sum())


class Tracer:
    """Thickness tracer for one mesh; the Embree scene is built lazily, once.

    A Tracer pickles by its mesh and options only (Embree scenes are not picklable), so
    it can be sent to worker processes, where the scene is rebuilt on first use.

    Parameters
    ----------
    mesh : trimesh.Trimesh
        Any triangle mesh (duplicated or flipped faces, open boundaries, several bodies
        and UV-seam-split vertices are handled; see :mod:`render._prepare`).
    options : TraceOptions, optional
    """

    def __init__(self, mesh, options: Optional[TraceOptions] = None):
        self.mesh = mesh
        self.options = options if options is not None else TraceOptions()
        self._prepared: Optional[Prepared] = None
        self._scene = None
        self._lock = threading.Lock()
        self._kind = None
        self._convex = False
        self._hull_sign = None
        self._hull_done = False
        self._rays_cast = 0
        self._solid_face = None
        self._sphere = None
        self._wfield = None
        self._has_wsolid = False  # bodies solid by winding number (open, closed in intent)
        self._any_solid = False  # solid faces (closed bodies may touch face to face)
        self._contact = None  # solid faces where parts touch face to face
        self._stacked = None  # coincident solid faces of one orientation (overlapping parts)
        self._sfield = None  # winding number of all solid faces (built on first need)
        self._wkind = None  # face kinds with every solid face WSOLID (with _sfield)
        self._caps = None  # Embree scene of the fans closing their openings
        # check the mesh at entry (clear ValueErrors before any casting)
        self._prepare()

    def __getstate__(self):
        return {"mesh": self.mesh, "options": self.options}

    def __setstate__(self, state):
        self.__init__(state["mesh"], state["options"])

    def _prepare(self) -> Prepared:
        if self._prepared is None:
            self._prepared = prepare(self.mesh, fill_holes=self.options.fill_holes)
            self._kind = self._prepared.kind
            self._convex = self.options.convex_shortcut and _is_convex_solid(self._prepared)
            self._prepared.info["convex"] = int(self._convex)
            if (self._kind == WSOLID).any():
                self._has_wsolid = True
                caps = fans(self._prepared.vertices, self._prepared.openings)
                if len(caps):
                    self._caps = embree_scene(caps.reshape(-1, 3),
                                              np.arange(3 * len(caps)).reshape(-1, 3),
                                              self.options.robust)
            solid = self._kind != SHELL
            self._solid_face = None if solid.all() else solid
            self._any_solid = bool(solid.any())
            # the planes of the solid faces: parts touching face to face (contact faces)
            # and overlapping parts sharing a face plane (stacked faces)
            keys = None if self._convex else plane_keys(
                self._prepared.vertices, self._prepared.faces, solid)
            csign = None if keys is None else contact_faces(
                self._prepared.vertices, self._prepared.faces, solid, keys=keys)
            if csign is not None:
                self._contact = contact_scenes(self._prepared.vertices,
                                               self._prepared.faces, csign,
                                               self.options.robust)
            self._prepared.info["contact_faces"] = int(
                0 if csign is None else np.count_nonzero(csign))
            self._stacked = stacked_faces(self._prepared.vertices, self._prepared.faces, keys)
            self._prepared.info["stacked_faces"] = int(
                0 if self._stacked is None else len(self._stacked.members))
            # bounding sphere (about the box centre) for culling rays that cannot hit
            centre = self._prepared.bounds.mean(axis=0)
            self._sphere = (centre, radius_about(self._prepared.vertices, centre))
        return self._prepared

    @property
    def info(self) -> dict:
        """What mesh preparation found: bodies, solids, shells, repairs, dropped faces."""
        return dict(self._prepare().info)

    @property
    def scale(self) -> float:
        """Bounding-box diagonal of the mesh (world units)."""
        return self._prepare().scale

    def _get_scene(self):
        with self._lock:
            if self._scene is None:
                p = self._prepare()
                self._scene = _shared_scene(p, self.options.robust)
                if self._scene is None:
                    self._scene = embree_scene(p.vertices, p.faces, self.options.robust)
            return self._scene

    def _hull(self, n_rays: int):
        """The hull-face signs to use for a cast of ``n_rays`` rays (None: no hull exit).

        Found once, when the rays cast so far (this cast included) reach
        ``hull_exit_after`` per vertex; fixed for the whole of one cast, so threads and
        chunks see the same state."""
        o = self.options
        with self._lock:
            self._rays_cast += n_rays
            if not self._hull_done and o.hull_exit and not self._convex and \
                    self._rays_cast >= o.hull_exit_after * len(self._prepare().vertices):
                self._hull_sign = hull_signs(self._prepare())
                self._hull_done = True
            return self._hull_sign

    # ------------------------------------------------------------------ casting
    def trace_rays(self, origins, directions) -> RayLayers:
        """Trace arbitrary rays.

        Parameters
        ----------
        origins : (n, 3) float
        directions : (n, 3) or (1, 3) float
            Need not be unit length (they are normalised; distances are world units).

        Returns
        -------
        RayLayers
        """
        origins = np.asarray(origins, dtype=np.float64)
        directions = np.asarray(directions, dtype=np.float64)
        if origins.ndim != 2 or origins.shape[1] != 3 or len(origins) == 0:
            raise ValueError(f"origins must be a non-empty (n, 3) array, got {origins.shape}")
        if directions.ndim != 2 or directions.shape[1] != 3 or \
                len(directions) not in (1, len(origins)):
            raise ValueError(f"directions must be (n, 3) or (1, 3), got {directions.shape}")
        if not (np.isfinite(origins).all() and np.isfinite(directions).all()):
            raise ValueError("ray origins and directions must be finite")
        norm = np.linalg.norm(directions, axis=1, keepdims=True)
        if (norm <= 0).any():
            raise ValueError("ray directions must be non-zero")
        directions = directions / norm
        n = len(origins)
        p = self._prepare()
        pad = 1e-4 * p.scale
        t_enter, t_exit = _ray_box(origins, directions, p.bounds[0] - pad, p.bounds[1] + pad)
        live = np.flatnonzero(t_enter <= t_exit)
        t0 = np.maximum(t_enter[live] - pad, 0.0)
        dirs = directions if len(directions) == 1 else directions[live]
        start = origins[live] + dirs * t0[:, None]
        res = self._run(n, live, start, dirs, t0)
        full = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.int32),
                np.zeros(n, bool), np.zeros(n, bool))
        for arr, val in zip(full, res):
            arr[live] = val
        return _ray_layers(*full)

    def _run(self, n, ids, start, dirs, t0):
        """Cast rays ``ids`` (of n) from ``start`` (k, 3) along unit ``dirs`` ((k, 3) or
        (1, 3)); ``t0`` (k,) or scalar is the parameter of ``start`` on each ray.

        Returns the six (k,) result arrays of :func:`render._intervals._cast`, in the order
        of ``ids`` (compact: the caller scatters them into its image or ray arrays)."""
        p = self._prepare()
        o = self.options
        k = len(ids)
        if not k:
            return (np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0, np.int32),
                    np.zeros(0, bool), np.zeros(0, bool))
        scene = self._get_scene()
        hull_sign = self._hull(k)
        solid_face = self._solid_face
        # the casts advance their origins in place: cast from a copy, so that the caller's
        # starts (the inside check) and the winding-number decisions see the ray origins
        start0 = np.ascontiguousarray(start, dtype=np.float32)
        start = start0.copy()
        dirs = np.ascontiguousarray(dirs, dtype=np.float32)
        t0 = np.broadcast_to(np.asarray(t0, dtype=np.float64), (k,))
        shared = len(dirs) == 1
        step, shell = o.step * p.scale, o.shell_thickness * p.scale

        def work(sel):
            org, tsel = start[sel], t0[sel]
            dsel = dirs if shared else dirs[sel]
            if not self._convex:
                return _cast(scene, solid_face, org, dsel, tsel, step, shell,
                             int(o.max_hits), hull_sign, self._contact, self._stacked)
            res, redo = _cast_convex(scene, org, dsel, tsel, step, 1.01 * p.scale)
            if len(redo):
                sub = _cast(scene, solid_face, np.take(org, redo, axis=0),
                            dsel if shared else np.take(dsel, redo, axis=0),
                            tsel[redo], step, shell, int(o.max_hits), hull_sign,
                            self._contact, self._stacked)
                for arr, val in zip(res, sub):
                    arr[redo] = val
            return res

        if o.threads == 1 or k < 4096:
            return self._resolve(work(slice(0, k)), start0, dirs)
        out = (np.zeros(k), np.zeros(k), np.zeros(k), np.zeros(k, np.int32),
               np.zeros(k, np.int8), np.zeros(k, bool))
        bounds = np.linspace(0, k, o.threads * 4 + 1).astype(np.int64)
        pieces = [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]

        def work_into(sel):
            for arr, val in zip(out, work(sel)):
                arr[sel] = val

        with ThreadPoolExecutor(o.threads) as ex:
            list(ex.map(work_into, pieces))
        return self._resolve(out, start0, dirs)

    def _winding_field(self, all_solid: bool = False):
        """libigl's winding number of the faces solid by winding number, built on first
        need (a ray through one of their holes): about 1 us per face, once per model; with
        ``all_solid``, the winding number of all solid faces (:class:`_SolidWinding`: from
        lines cast into the tracer's scene, on a clamped exit)."""
        if all_solid:
            scene = self._get_scene()
        with self._lock:
            p = self._prepare()
            if all_solid:
                if self._sfield is None:
                    self._sfield = _SolidWinding(p, scene, self.options, self._contact,
                                                 self._stacked)
                    # decided by w alone: every solid face as solid by winding number
                    self._wkind = np.where(p.kind == SHELL, SHELL, WSOLID).astype(np.int8)
                return self._sfield
            if self._wfield is None:
                self._wfield = WindingField(p.vertices, p.faces[p.kind == WSOLID])
            return self._wfield

    def _resolve(self, res, start, dirs):
        """Re-decide rays whose crossings do not match by the winding number
        (:func:`render._inside.resolve_rays`), at most ``_MAX_RESOLVE`` rays per call:

        * on a mesh with bodies solid by winding number (open, closed in intent), the
          unresolved rays and those through the fans closing their openings, by ``w`` of
          those bodies;
        * the rays with a clamped exit of a solid, not at their first crossing (closed
          parts touching face to face where the contact faces were not paired, see
          :func:`render._intervals.contact_faces`: the ray hit one of two coincident
          faces and missed the second part's entry; a closing fan folded onto itself),
          by ``w`` of all solid faces (1 inside either part, :class:`_SolidWinding`:
          exact from lines cast into the scene, libigl's field only where no line is
          consistent). It is set up on the first such ray.

        Returns ``res`` with its unresolved code turned into a bool."""
        p = self._prepare()
        res = list(res)
        code = res[4]
        res[4] = (code & 1) != 0
        if not (self._has_wsolid or self._any_solid):
            return res
        bad = res[4] if self._has_wsolid else np.zeros(len(code), bool)
        if self._has_wsolid:
            # rays that hit nothing may still pass through two holes of such a body:
            # those cross the fans that close its openings
            miss = np.flatnonzero(res[3] == 0)
            if len(miss) and self._caps is not None:
                d = dirs if len(dirs) == 1 else np.take(dirs, miss, axis=0)
                through = self._caps.run(np.take(start, miss, axis=0), d) >= 0
                if through.any():
                    bad = bad.copy()
                    bad[miss[through]] = True
        # (not those whose first crossing is an exit: they may start inside, and keep
        # the counter's value, as documented)
        clamped = ((code & CLAMPED) != 0) & ((code & FIRST_EXIT) == 0)
        todo = np.flatnonzero(bad | clamped)[:_MAX_RESOLVE]
        if not len(todo):
            return res
        o = self.options
        pad = 1e-4 * p.scale
        for sel in (todo[~clamped[todo]], todo[clamped[todo]]):
            if not len(sel):
                continue
            org = np.take(start, sel, axis=0)
            d = dirs if len(dirs) == 1 else np.take(dirs, sel, axis=0)
            t_end = _ray_box(org.astype(np.float64), d.astype(np.float64),
                             p.bounds[0] - pad, p.bounds[1] + pad)[1]
            by_w = bool(clamped[sel[0]])
            field = self._winding_field(all_solid=by_w)
            kind = self._wkind if by_w else p.kind
            res[0][sel] = resolve_rays(self._get_scene(), kind, field, org, d, t_end,
                                       o.step * p.scale, o.shell_thickness * p.scale,
                                       int(o.max_hits))
        return res

    def _really_inside(self, camera, start, inside) -> bool:
        """Whether rays that met more exits than entries really start inside the material:
        never for a camera outside the bounding box (perspective) or with the whole box in
        front of its image plane (orthographic); otherwise when the winding number of the
        solid faces exceeds 1/2 at most of (up to 64 of) their origins. Rays through a hole
        or an inside-out part from an outside camera are only flagged unresolved."""
        p = self._prepare()
        if _outside_box(camera, p.bounds, 1e-4 * p.scale):
            return False
        idx = np.flatnonzero(inside)
        idx = idx[np.linspace(0, len(idx) - 1, min(64, len(idx))).astype(np.int64)]
        pts = start if len(start) == 1 else np.take(start, idx, axis=0)
        w = self._winding_field(all_solid=True)(pts)
        return bool(np.mean(w > 0.5) > 0.5)

    def trace(self, camera: Camera) -> Layers:
        """Thickness image of ``camera``.

        Raises
        ------
        ValueError
            If the image is empty or the camera (its rays' origins) is inside a solid
            part of the mesh; never for a camera outside the bounding box (see
            :meth:`_really_inside`).
        """
        if not isinstance(camera, Camera):
            raise TypeError(f"expected a render.Camera, got {type(camera).__name__}")
        h, w = int(camera.height), int(camera.width)
        if h <= 0 or w <= 0:
            raise ValueError(f"camera image size must be positive, got {w} x {h}")
        p = self._prepare()
        ids, start, dirs, t0, cos = _camera_rays(camera, p.bounds, 1e-4 * p.scale,
                                                 self._sphere)
        thick, first, last, hits, unresolved, inside = self._run(h * w, ids, start, dirs, t0)
        n_hit = int(np.count_nonzero(hits))
        n_in = int(np.count_nonzero(inside))
        if n_in > max(1, self.options.inside_tolerance * n_hit) and \
                self._really_inside(camera, start, inside):
            raise ValueError(
                f"camera at {np.round(camera.position, 4).tolist()} is inside the mesh: "
                f"{n_in} of {n_hit} rays that hit start inside a closed part "
                f"({_describe(self.mesh)})")
        # compact results -> images (float64 -> float32 on assignment)
        n = h * w
        img_thick, img_extent, img_depth = (np.zeros(n, np.float32), np.zeros(n, np.float32),
                                            np.zeros(n, np.float32))
        img_hits, img_bad = np.zeros(n, np.int32), np.zeros(n, bool)
        img_thick[ids] = thick
        img_extent[ids] = last - first  # both 0 where nothing was hit
        img_depth[ids] = first * cos
        img_hits[ids] = hits
        img_bad[ids] = unresolved
        return Layers(thickness=img_thick.reshape(h, w), extent=img_extent.reshape(h, w),
                      depth=img_depth.reshape(h, w), hits=img_hits.reshape(h, w),
                      unresolved=img_bad.reshape(h, w), camera=camera)


class _SolidWinding:
    """Generalised winding number of the solid faces (``kind != SHELL``) of a prepared
    mesh, exact where it can be checked: from whole lines cast into the tracer's scene
    (:meth:`render._inside.CappedWinding.on_lines`; the closed solids need no caps, the
    bodies solid by winding number are capped), libigl's fast winding number (its
    hierarchy built on first need, ~1 us per face) at the points none of whose lines summed
    to 0 (a coincident face of two parts touching face to face on every line tried).

    Parameters
    ----------
    p : Prepared
    scene : embreex EmbreeScene or ExtendableScene
        The tracer's scene of ``p.faces``.
    options : TraceOptions
    contact : tuple, optional
        The tracer's contact scenes (:func:`render._intervals.contact_scenes`): a line
        crossing a contact face that has a coincident face of the other orientation is
        not taken (the line may have missed that face).
    stacked : render._stacked.Stacked, optional
        The tracer's stacked faces: a line crossing coincident faces of one orientation
        is not taken either (it counted one of them).
    """

    def __init__(self, p: Prepared, scene, options: TraceOptions, contact=None,
                 stacked=None):
        solid = p.kind != SHELL
        self._contact, self._e = contact, 8 * options.step * p.scale
        self._stacked, self._step = stacked, options.step * p.scale
        self._v, self._f = p.vertices, p.faces[solid]
        self._lines = CappedWinding(
            p.vertices, self._f, scene=scene, counted=None if solid.all() else solid,
            step=options.step * p.scale, max_hits=int(options.max_hits),
            cap_edges=unbalanced_edges(p.faces[p.kind == WSOLID], len(p.vertices)))
        self._field = None
        self._lock = threading.Lock()

    def __call__(self, points) -> np.ndarray:
        """(k,) float64 winding numbers at (k, 3) ``points``."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        w, ok = self._lines.on_lines(points, reject=None if self._contact is None and
                                     self._stacked is None else self._coincident)
        if not ok.all():
            with self._lock:
                if self._field is None:
                    self._field = WindingField(self._v, self._f)
            w[~ok] = self._field(points[~ok])
        return w

    def _coincident(self, org, dirs, t, prim) -> np.ndarray:
        """Which crossings (lines from ``org`` along ``dirs`` at ``t``, faces ``prim``) are
        of a contact face with a coincident one of the other orientation, or of coincident
        faces of one orientation."""
        out = np.zeros(len(prim), bool)
        if self._contact is not None:
            cs = self._contact[0][prim]
            ci = np.flatnonzero(cs)
            if len(ci):
                out[ci] = _paired(self._contact, cs[ci], org[ci], dirs[ci], t[ci], self._e)
        if self._stacked is not None:
            k = coincident_count(self._stacked, prim, org, dirs, t, self._step)
            if k is not None:
                out |= k > 1
        return out


def _shared_scene(p: Prepared, robust: bool):
    """The inside judgement's scene (``p.judged``, taken from ``p`` once) when it holds all
    the faces of ``p``, else None.

    Where closing fans were added after the judgement, ``prepare`` has extended the
    judgement's scene by them (``ExtendableScene.extend``): the hits of one scene of all
    the faces except at ties (a ray through an edge shared by a fan and a wall may report
    the other face in a two-level BVH), see docs/thickness.md, "One scene for the
    judgement and the tracer"."""
    scene, p.judged = p.judged, None
    if scene is None or scene.robust != robust or scene.num_faces != len(p.faces):
        return None
    return scene


def _outside_box(camera: Camera, bounds, pad) -> bool:
    """Whether no ray of ``camera`` can start inside the (padded) bounding box: the
    perspective centre lies outside it, or the whole box is in front of an orthographic
    camera's image plane."""
    lo, hi = bounds[0] - pad, bounds[1] + pad
    if camera.is_orthographic:
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                            for z in (lo[2], hi[2])])
        return bool(camera.project(corners)[1].min() > 0)
    pos = np.asarray(camera.position, dtype=np.float64)
    return bool((pos < lo).any() or (pos > hi).any())


def _ray_layers(thick, first, last, hits, unresolved, inside) -> RayLayers:
    hit = hits > 0
    return RayLayers(thickness=thick.astype(np.float32),
                     extent=np.where(hit, last - first, 0.0).astype(np.float32),
                     distance=np.where(hit, first, 0.0).astype(np.float32), hits=hits,
                     unresolved=unresolved, origin_inside=inside)


def _describe(mesh) -> str:
    meta = getattr(mesh, "metadata", None) or {}
    return str(meta.get("file_path") or meta.get("file_name") or f"{len(mesh.faces)} faces")


_CACHE_KEY = "render_tracers"


class _TracerCache:
    """The tracers of one mesh by :class:`TraceOptions`, kept in the mesh's trimesh cache.

    Pickles (and so deep-copies) empty: a tracer is rebuilt from its mesh anyway, and
    restoring one while its mesh is still being unpickled cannot work."""

    def __init__(self):
        self.by_options = {}

    def __getstate__(self):
        return {}

    def __setstate__(self, state):
        self.by_options = {}


def cached_tracer(mesh, options: Optional[TraceOptions] = None) -> "Tracer":
    """The :class:`Tracer` of ``mesh`` for ``options``, built once and cached on the mesh.

    Like trimesh's ``mesh.ray``, the tracer lives in ``mesh._cache``, which trimesh clears
    whenever the geometry changes (it checks a hash of the vertex and face arrays on
    every access), so a changed mesh gets a new tracer. Objects without a trimesh cache
    get a new tracer each time.
    """
    options = options if options is not None else TraceOptions()
    cache = getattr(mesh, "_cache", None)
    if cache is None or not callable(getattr(cache, "verify", None)):
        return Tracer(mesh, options)
    holder = cache[_CACHE_KEY]  # verifies the geometry hash first
    if not isinstance(holder, _TracerCache):
        holder = _TracerCache()
        cache[_CACHE_KEY] = holder
    tracer = holder.by_options.get(options)
    if tracer is None:
        tracer = holder.by_options[options] = Tracer(mesh, options)
    return tracer


def trace(mesh, camera: Camera, **options) -> Layers:
    """One-shot thickness image: ``Tracer(mesh, TraceOptions(**options)).trace(camera)``.

    The tracer is cached on the mesh (see :func:`cached_tracer`): a loop of one-shot
    calls on one mesh prepares it and builds its Embree scene once, like a reused
    :class:`Tracer`, and a change of the mesh's vertices or faces starts afresh.

    Parameters
    ----------
    mesh : trimesh.Trimesh
    camera : Camera
    **options
        Fields of :class:`TraceOptions`.
    """
    names = {f.name for f in fields(TraceOptions)}
    unknown = set(options) - names
    if unknown:
        raise ValueError(f"unknown trace options {sorted(unknown)}; expected {sorted(names)}")
    return cached_tracer(mesh, TraceOptions(**options)).trace(camera)


def to_image_width_units(thickness, camera: Camera, depth: float):
    """Thickness in image-width units (1 = the image's full width at ``depth``).

    Parameters
    ----------
    thickness : array_like
        World-unit thickness.
    camera : Camera
    depth : float
        Camera-space depth of the object (e.g. of its centre); ignored for
        orthographic cameras.
    """
    if not camera.is_orthographic and not (np.isfinite(depth) and depth > 0):
        raise ValueError(f"depth must be positive for a perspective camera, got {depth}")
    return np.asarray(thickness) / camera.image_width_at(depth)
