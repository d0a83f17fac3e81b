"""Benchmark the Embree thickness renderer against trimesh and Open3D multi-hit casting.

Every method casts the same camera rays on one thread, and the baselines' hit lists are
turned into thickness with the same interval pairing (hits sorted along each ray, a
winding counter clamped at 0), so the times compare like with like. For each case it
prints ms per image, Mrays/s, Mhits/s, each method's time as a multiple of the ideal
(total hits / Embree first-hit rays per second, the first-hit rate measured by casting
the image's rays once with the same embreex scene), and the agreement with render.trace
(max abs thickness difference / mesh scale, and the share of pixels differing by more
than 1e-4 x scale).

Per model (``--models``): from a fresh ``trimesh.Trimesh`` of the same arrays,

* **setup**: ``Tracer(mesh)`` plus a one-ray ``trace_rays`` (prepare, convexity test,
  contact planes, Embree scene and BVH: what the first image builds that later ones do
  not), against
  trimesh's build: ``RayMeshIntersector(mesh)`` plus a one-ray multi-hit query, which
  builds its embreex BVH;
* **per model**: setup + 10 perspective views at 256^2 (``--model-views``,
  ``--model-px``) with default options, against trimesh's build + the same 10 views with
  the same interval pairing;

on bumpy spheres of 1k, 10k, 100k and 1M faces (``--model-sizes``), the benchmark's
meshes and bumpy spheres of 10k, 100k and 1M faces with a cap cut off (``--open-sizes``:
open, judged solid by the winding number and closed by fans, so the inside rule's
winding-number work is in their figures; most ShapeNet models are open). Both are timed
interleaved in one process, best of ``--repeats``; the setup and build figures best of more
interleaved pairs where they are quick (up to ``SETUP_BUDGET`` = 1 s of pairs, at most 30:
a best of 3 of a few milliseconds is noisy on a loaded machine); the summary gives the
closed and the open rows apart.

Examples
--------
    python scripts/bench_thickness.py --quick
    python scripts/bench_thickness.py --models-only --repeats 3 --core 0
    python scripts/bench_thickness.py --models-only --model-sizes --meshes cup --open-sizes 100000
    python scripts/bench_thickness.py --sizes 256 512 --meshes sphere torus --repeats 5
    python scripts/bench_thickness.py --json bench.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # one core: no BLAS/OpenMP helper threads

import numpy as np  # noqa: E402
import trimesh  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from render import Camera, look_at  # noqa: E402
from render.raycast import TraceOptions, Tracer  # noqa: E402

MESHES = ("sphere", "torus", "cup", "bumpy")


def make_mesh(name: str) -> trimesh.Trimesh:
    """The benchmark meshes (closed, centred at the origin, radius ~1)."""
    if name == "sphere":  # 81,920 faces
        return trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    if name == "torus":  # 65,536 faces
        return trimesh.creation.torus(major_radius=0.7, minor_radius=0.3, major_sections=256,
                                      minor_sections=128)
    if name == "cup":  # thin-walled cup (wall 2 % of the height), ~45k faces
        from thickgen.solids import make_solid

        s = make_solid("cup", np.random.default_rng(0), resolution=1024, radius=0.55,
                       thickness=0.03, bottom=0.06, height=1.5)
        m = trimesh.Trimesh(s.mesh.vertices, s.mesh.faces, process=False)
        m.apply_translation(-m.bounding_box.centroid)
        return m
    if name == "bumpy":  # ~520k faces
        return bumpy_sphere(521280)
    raise ValueError(f"unknown mesh {name!r}; expected one of {MESHES}")


def bumpy_sphere(faces: int) -> trimesh.Trimesh:
    """A closed, non-convex sphere with bumps of 6 % of the radius and about ``faces``
    faces (trimesh's UV sphere of c x c segments has 4 c (c - 2))."""
    c = max(4, int(round(1 + np.sqrt(1 + faces / 4))))
    m = trimesh.creation.uv_sphere(radius=1.0, count=[c, c])
    u = np.array(m.vertices)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = 1.0 + 0.06 * np.sin(9 * u[:, 0]) * np.sin(7 * u[:, 1]) * np.sin(8 * u[:, 2] + 1)
    return trimesh.Trimesh(u * r[:, None], m.faces, process=True)


def make_camera(mesh, projection: str, px: int) -> Camera:
    radius = float(np.linalg.norm(mesh.vertices, axis=1).max())
    v = np.array([0.35, 0.55, 0.76])
    v /= np.linalg.norm(v)
    if projection == "ortho":
        return Camera.orthographic(px, px, 1.1 * radius, 1.1 * radius,
                                   look_at(3 * radius * v, [0, 0, 0]))
    yfov = 0.6
    dist = 1.1 * radius / np.sin(yfov / 2)
    return Camera.perspective(px, px, yfov, look_at(dist * v, [0, 0, 0]))


def pair_intervals(n_rays, ray, t, enter):
    """Thickness from an unordered hit list with a winding counter clamped at 0.

    Parameters
    ----------
    ray : (k,) int, t : (k,) float, enter : (k,) bool

    Returns
    -------
    thickness : (n_rays,) float64
    hits : (n_rays,) int64
    """
    order = np.lexsort((t, ray))
    ray, t, enter = ray[order], t[order], enter[order]
    counts = np.bincount(ray, minlength=n_rays)
    starts = np.cumsum(counts) - counts
    rank = np.arange(len(ray)) - np.repeat(starts, counts)
    w = np.zeros(n_rays, np.int64)
    thick = np.zeros(n_rays)
    tprev = np.zeros(n_rays)
    by_rank = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[by_rank], np.arange(rank.max() + 2 if len(rank) else 1))
    for k in range(len(bounds) - 1):
        sel = by_rank[bounds[k]:bounds[k + 1]]
        r, tk = ray[sel], t[sel]
        inside = w[r] > 0
        thick[r] += np.where(inside, tk - tprev[r], 0.0)
        w[r] = np.maximum(w[r] + np.where(enter[sel], 1, -1), 0)
        tprev[r] = tk
    return thick, counts


def run_trimesh(intersector, mesh, o, d):
    loc, ray, tri = intersector.intersects_location(o, d, multiple_hits=True)
    dd = d[ray].astype(np.float64)
    t = np.einsum("ij,ij->i", loc - o[ray], dd)
    enter = np.einsum("ij,ij->i", mesh.face_normals[tri], dd) < 0
    return pair_intervals(len(o), ray, t, enter)


def run_open3d(o3d, scene, normals, rays_t, d):
    r = scene.list_intersections(rays_t)
    ray = r["ray_ids"].numpy().astype(np.int64)
    t = r["t_hit"].numpy().astype(np.float64)
    prim = r["primitive_ids"].numpy().astype(np.int64)
    enter = np.einsum("ij,ij->i", normals[prim], d[ray].astype(np.float64)) < 0
    return pair_intervals(len(d), ray, t, enter)


CLOCK = {"cpu": time.process_time, "wall": time.perf_counter}
_clock = time.process_time


def best_of(fn, repeats):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = _clock()
        out = fn()
        best = min(best, _clock() - t0)
    return best, out


def bench_case(name, mesh, tracer, intersector, o3d_scene, o3d, projection, px, repeats):
    cam = make_camera(mesh, projection, px)
    o, d = cam.rays()
    n = len(o)
    scene = tracer._get_scene()
    normals = np.asarray(mesh.face_normals)
    tracer.trace(cam)  # warm-up (scene built before)
    results = {}
    # interleave the methods (and the first-hit cast that defines the ideal) so that
    # machine load hits them alike; best of `repeats` each
    times = {"first": np.inf, "ours": np.inf, "trimesh": np.inf, "open3d": np.inf}
    rays_t = None
    if o3d_scene is not None:
        rays_t = o3d.core.Tensor(np.hstack([o, d]).astype(np.float32))
    for _ in range(repeats):
        t, _ = best_of(lambda: scene.run(o, d, output=1), 1)
        times["first"] = min(times["first"], t)
        t, layers = best_of(lambda: tracer.trace(cam), 1)
        times["ours"] = min(times["ours"], t)
        results["ours"] = layers
        t, res = best_of(lambda: run_trimesh(intersector, mesh, o, d), 1)
        times["trimesh"] = min(times["trimesh"], t)
        results["trimesh"] = res
        if o3d_scene is not None:
            t, res = best_of(lambda: run_open3d(o3d, o3d_scene, normals, rays_t, d), 1)
            times["open3d"] = min(times["open3d"], t)
            results["open3d"] = res
    t_first = times["first"]
    ours = results["ours"]
    total_hits = int(ours.hits.sum())
    ideal = total_hits * t_first / n
    scale = tracer.scale
    row = dict(mesh=name, faces=len(mesh.faces), projection=projection, px=px, rays=n,
               hits=total_hits, first_hit_ms=t_first * 1e3, ideal_ms=ideal * 1e3)
    for meth in ("ours", "trimesh", "open3d"):
        if meth not in results:
            continue
        t = times[meth]
        row[f"{meth}_ms"] = t * 1e3
        row[f"{meth}_mrays"] = n / t / 1e6
        row[f"{meth}_mhits"] = total_hits / t / 1e6
        row[f"{meth}_x_ideal"] = t / ideal if ideal > 0 else float("nan")
        if meth != "ours":
            thick, hits = results[meth]
            diff = np.abs(ours.thickness.ravel().astype(np.float64) - thick)
            row[f"{meth}_speedup"] = t / times["ours"]
            row[f"{meth}_maxdiff"] = float(diff.max() / scale)
            row[f"{meth}_share_off"] = float(np.mean(diff > 1e-4 * scale))
    row["unresolved"] = int(ours.unresolved.sum())
    return row


def model_cameras(mesh, n: int, px: int):
    """``n`` perspective views at distance 3 x the bounding radius from directions spread
    over the sphere (a Fibonacci spiral), as a generator takes per model."""
    c = mesh.bounds.mean(axis=0)
    r = float(np.linalg.norm(mesh.vertices - c, axis=1).max())
    out = []
    for i in range(n):
        z = 1 - 2 * (i + 0.5) / n
        a = i * np.pi * (3 - np.sqrt(5))
        v = np.array([np.sqrt(1 - z * z) * np.cos(a), z, np.sqrt(1 - z * z) * np.sin(a)])
        out.append(Camera.perspective(px, px, 2 * np.arcsin(1.1 / 3), look_at(c + 3 * r * v, c)))
    return out


# setup / build pairs per mesh: --repeats, then more up to this many seconds of them
SETUP_BUDGET = 1.0
SETUP_REPEATS = 30


def bench_model(name, mesh, views, px, repeats):
    """Setup and per-model cost from a fresh mesh, ours vs trimesh (interleaved)."""
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    V, F = np.array(mesh.vertices), np.array(mesh.faces)
    cams = model_cameras(mesh, views, px)
    rays = [c.rays() for c in cams]
    one_o, one_d = np.float64([[0, 0, 10]]), np.float64([[0, 0, -1]])
    t = {k: np.inf for k in ("setup", "view", "build", "ours", "trimesh")}

    def setup():  # (tracer, seconds): a fresh tracer's setup and Embree BVH build
        fresh = trimesh.Trimesh(V, F, process=False)
        t0 = _clock()
        tracer = Tracer(fresh)
        tracer.trace_rays(one_o, one_d)  # builds the Embree BVH, as the first image would
        return tracer, _clock() - t0

    def build():  # seconds: trimesh's intersector on a fresh mesh, its first ray
        fresh = trimesh.Trimesh(V, F, process=False)
        t0 = _clock()
        RayMeshIntersector(fresh).intersects_location(one_o, one_d, multiple_hits=True)
        return _clock() - t0

    for _ in range(repeats):
        tracer, s = setup()
        t1 = _clock()
        tracer.trace(cams[0])
        t["setup"], t["view"] = min(t["setup"], s), min(t["view"], _clock() - t1)
        t["build"] = min(t["build"], build())
        fresh = trimesh.Trimesh(V, F, process=False)
        t0 = _clock()
        tracer = Tracer(fresh)
        for c in cams:
            tracer.trace(c)
        t["ours"] = min(t["ours"], _clock() - t0)
        fresh = trimesh.Trimesh(V, F, process=False)
        t0 = _clock()
        inter = RayMeshIntersector(fresh)
        for o, d in rays:
            run_trimesh(inter, fresh, o, d)
        t["trimesh"] = min(t["trimesh"], _clock() - t0)
    # the setup figure takes milliseconds on small meshes, where a best of 3 on a loaded
    # machine is noisy: more interleaved setup / build pairs, up to SETUP_BUDGET seconds
    # (both sides alike; at most SETUP_REPEATS pairs in all)
    extra = min(SETUP_REPEATS, int(SETUP_BUDGET / (t["setup"] + t["build"]))) - repeats
    for _ in range(max(0, extra)):
        t["setup"] = min(t["setup"], setup()[1])
        t["build"] = min(t["build"], build())
    setup = t["setup"]
    return dict(mesh=name, faces=len(F), setup_ms=setup * 1e3, view_ms=t["view"] * 1e3,
                trimesh_build_ms=t["build"] * 1e3,
                setup_x_build=setup / t["build"], model_ms=t["ours"] * 1e3,
                trimesh_model_ms=t["trimesh"] * 1e3, model_speedup=t["trimesh"] / t["ours"],
                setup_share=setup / t["ours"], convex=int(tracer._convex),
                hull=int(tracer._hull_sign is not None))


def open_bumpy_sphere(faces: int) -> trimesh.Trimesh:
    """:func:`bumpy_sphere` with a cap cut off (faces whose centre is above z = 0.93): an
    open body that the winding number judges closed in intent (solid), as most ShapeNet
    meshes."""
    m = bumpy_sphere(faces)
    return trimesh.Trimesh(m.vertices, m.faces[m.triangles_center[:, 2] < 0.93],
                           process=False)


def run_models(args):
    cases = [(f"bumpy{n // 1000}k", lambda n=n: bumpy_sphere(n)) for n in args.model_sizes]
    cases += [(name, lambda name=name: make_mesh(name)) for name in args.meshes]
    cases += [(f"open{n // 1000}k", lambda n=n: open_bumpy_sphere(n))
              for n in args.open_sizes]
    # one-time costs (imports, the first Embree device, library lookups) out of the table
    bench_model("warm-up", trimesh.creation.icosphere(1), 1, 8, 1)
    print(f"\nper model: fresh trimesh.Trimesh -> setup + {args.model_views} perspective views "
          f"at {args.model_px}^2 (defaults), vs trimesh's RayMeshIntersector build + the same "
          f"views; ms")
    print(f"{'mesh':10s} {'faces':>8s} {'setup':>8s} {'tm build':>8s} {'x build':>7s} "
          f"{'view':>6s} {'model':>8s} {'tm model':>8s} {'speed-up':>8s} {'setup %':>7s}")
    rows = []
    for name, make in cases:
        r = bench_model(name, make(), args.model_views, args.model_px, args.repeats)
        rows.append(r)
        print(f"{name:10s} {r['faces']:8d} {r['setup_ms']:8.1f} {r['trimesh_build_ms']:8.1f} "
              f"{r['setup_x_build']:7.2f} {r['view_ms']:6.1f} {r['model_ms']:8.1f} "
              f"{r['trimesh_model_ms']:8.1f} {r['model_speedup']:8.2f} "
              f"{100 * r['setup_share']:6.1f}%", flush=True)
    print()
    for label, sel in (("all meshes", rows),
                       ("closed", [r for r in rows if not r["mesh"].startswith("open")]),
                       ("open", [r for r in rows if r["mesh"].startswith("open")])):
        if not sel:
            continue
        sx = np.array([r["setup_x_build"] for r in sel])
        ms = np.array([r["model_speedup"] for r in sel])
        print(f"{label} ({len(sel)}): setup / trimesh build max {sx.max():.2f} (target <= 2 "
              f"every size); per model vs trimesh median {np.median(ms):.2f}x, min "
              f"{ms.min():.2f}x (targets >= 1.5x median, >= 1x every case)")
    return rows


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__[__doc__.index("Examples"):],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", nargs="+", default=list(MESHES), choices=MESHES)
    parser.add_argument("--sizes", nargs="+", type=int, default=[128, 256, 512])
    parser.add_argument("--projections", nargs="+", default=["ortho", "persp"],
                        choices=["ortho", "persp"])
    parser.add_argument("--repeats", type=int, default=3, help="best of N (default 3)")
    parser.add_argument("--quick", action="store_true",
                        help="256 px only, 2 repeats, per-model sizes up to 100k faces "
                             "(a few minutes)")
    parser.add_argument("--clock", choices=sorted(CLOCK), default="cpu",
                        help="cpu: process CPU time (robust on a shared machine; every method "
                             "runs on one thread); wall: elapsed time (default cpu)")
    parser.add_argument("--core", type=int, default=None,
                        help="pin the process to this CPU core (Linux; like taskset -c)")
    parser.add_argument("--no-open3d", action="store_true")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    parser.add_argument("--model-sizes", nargs="*", type=int,
                        default=[1000, 10000, 100000, 1000000],
                        help="bumpy-sphere face counts for the per-model figures")
    parser.add_argument("--model-views", type=int, default=10)
    parser.add_argument("--model-px", type=int, default=256)
    parser.add_argument("--open-sizes", nargs="*", type=int, default=[10000, 100000, 1000000],
                        help="bumpy spheres with a cap cut off (open, solid by winding number, "
                             "closed by fans) of about these face counts in the per-model "
                             "figures (default 10k, 100k, 1M; none: --open-sizes alone)")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--models-only", action="store_true",
                       help="only the setup and per-model figures")
    group.add_argument("--no-models", action="store_true",
                       help="only the per-view figures")
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.quick:
        args.sizes, args.repeats = [256], 2
        args.model_sizes = [n for n in args.model_sizes if n <= 100000]
        args.open_sizes = [n for n in args.open_sizes if n <= 100000]
    global _clock
    _clock = CLOCK[args.clock]
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else "?"
    print(f"clock: {args.clock}; best of {args.repeats}; one thread; cores {cores}")
    model_rows = [] if args.no_models else run_models(args)
    if args.models_only:
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"models": model_rows}, f, indent=1)
        return 0

    rows = run_views(args)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"views": rows, "models": model_rows}, f, indent=1)
    return 0


def run_views(args):
    """The per-view figures: a long-lived tracer against trimesh (and Open3D) per image."""
    o3d = None
    if not args.no_open3d:
        try:
            import open3d as o3d  # noqa: F401
        except Exception as exc:  # open3d is optional (ImportError or a missing libusb)
            print(f"open3d unavailable ({exc}); skipping it")
            o3d = None

    rows = []
    head = (f"{'mesh':7s} {'faces':>7s} {'proj':5s} {'px':>4s} {'hits':>8s} {'ideal':>7s} "
            f"{'ours':>7s} {'xid':>5s} {'Mray/s':>6s} {'Mhit/s':>6s} {'trimesh':>8s} {'xid':>5s} "
            f"{'spd':>5s} {'open3d':>7s} {'xid':>5s} {'spd':>5s} {'maxdiff':>8s} {'unres':>5s}")
    print(head)
    for name in args.meshes:
        mesh = make_mesh(name)
        # per view: a long-lived tracer, hull faces included (built at once here; by
        # default after hull_exit_after rays per vertex)
        tracer = Tracer(mesh, TraceOptions(hull_exit_after=0))
        tracer._get_scene()
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        intersector = RayMeshIntersector(mesh)
        # build every method's acceleration structure before timing anything
        warm_o = np.tile(np.float32([0, 0, 5]), (4, 1))
        warm_d = np.tile(np.float32([0, 0, -1]), (4, 1))
        intersector.intersects_location(warm_o, warm_d, multiple_hits=True)
        tracer.trace_rays(warm_o, warm_d)
        o3d_scene = None
        if o3d is not None:
            o3d_scene = o3d.t.geometry.RaycastingScene(nthreads=1)
            o3d_scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, np.float32)),
                                    o3d.core.Tensor(np.asarray(mesh.faces, np.uint32)))
            o3d_scene.list_intersections(o3d.core.Tensor(np.hstack([warm_o, warm_d])))
        for px in args.sizes:
            for proj in args.projections:
                row = bench_case(name, mesh, tracer, intersector, o3d_scene, o3d, proj, px,
                                 args.repeats)
                rows.append(row)
                o3 = (f"{row['open3d_ms']:7.1f} {row['open3d_x_ideal']:5.2f} "
                      f"{row['open3d_speedup']:5.2f}" if "open3d_ms" in row else
                      f"{'-':>7s} {'-':>5s} {'-':>5s}")
                md = max(row["trimesh_maxdiff"], row.get("open3d_maxdiff", 0.0))
                print(f"{name:7s} {row['faces']:7d} {proj:5s} {px:4d} {row['hits']:8d} "
                      f"{row['ideal_ms']:7.1f} {row['ours_ms']:7.1f} {row['ours_x_ideal']:5.2f} "
                      f"{row['ours_mrays']:6.2f} {row['ours_mhits']:6.2f} "
                      f"{row['trimesh_ms']:8.1f} {row['trimesh_x_ideal']:5.2f} "
                      f"{row['trimesh_speedup']:5.2f} {o3} {md:8.1e} {row['unresolved']:5d}",
                      flush=True)
    sp = np.array([r["trimesh_speedup"] for r in rows])
    print(f"\nspeed-up vs trimesh: min {sp.min():.2f}x, median {np.median(sp):.2f}x "
          f"(target >= 1.5x every case, >= 1.8x median)")
    if rows and "open3d_speedup" in rows[0]:
        so = np.array([r["open3d_speedup"] for r in rows])
        print(f"speed-up vs open3d:  min {so.min():.2f}x, median {np.median(so):.2f}x "
              f"(target > 1x median)")
    xi = np.array([r["ours_x_ideal"] for r in rows])
    print(f"ours as a multiple of the ideal: median {np.median(xi):.2f}, max {xi.max():.2f} "
          f"(aim <= 2)")
    md = max(max(r["trimesh_maxdiff"], r.get("open3d_maxdiff", 0.0)) for r in rows)
    off = max(max(r["trimesh_share_off"], r.get("open3d_share_off", 0.0)) for r in rows)
    print(f"agreement: max abs difference {md:.2e} x scale; at most {off:.3%} of pixels "
          f"differ by more than 1e-4 x scale")
    return rows

if __name__ == "__main__":
    sys.exit(main())
