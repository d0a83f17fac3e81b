"""Benchmark the Embree thickness renderer against trimesh and Open3D multi-hit casting.

Every method casts the same camera rays on one thread, and the baselines' hit lists are
turned into thickness with the same interval pairing (hits sorted along each ray, a
winding counter clamped at 0), so the times compare like with like. For each case it
prints ms per image, Mrays/s, Mhits/s, each method's time as a multiple of the ideal
(total hits / Embree first-hit rays per second, the first-hit rate measured by casting
the image's rays once with the same embreex scene), and the agreement with render.trace
(max abs thickness difference / mesh scale, and the share of pixels differing by more
than 1e-4 x scale).

Examples
--------
    python scripts/bench_thickness.py --quick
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
from render.raycast import Tracer  # noqa: E402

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
        m = trimesh.creation.uv_sphere(radius=1.0, count=[362, 362])
        v = np.array(m.vertices)
        u = v / np.linalg.norm(v, axis=1, keepdims=True)
        r = 1.0 + 0.06 * np.sin(9 * u[:, 0]) * np.sin(7 * u[:, 1]) * np.sin(8 * u[:, 2] + 1)
        return trimesh.Trimesh(u * r[:, None], m.faces, process=True)
    raise ValueError(f"unknown mesh {name!r}; expected one of {MESHES}")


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__[__doc__.index("Examples"):],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", nargs="+", default=list(MESHES), choices=MESHES)
    parser.add_argument("--sizes", nargs="+", type=int, default=[128, 256, 512])
    parser.add_argument("--projections", nargs="+", default=["ortho", "persp"],
                        choices=["ortho", "persp"])
    parser.add_argument("--repeats", type=int, default=3, help="best of N (default 3)")
    parser.add_argument("--quick", action="store_true",
                        help="256 px only, 2 repeats (about a minute)")
    parser.add_argument("--clock", choices=sorted(CLOCK), default="cpu",
                        help="cpu: process CPU time (robust on a shared machine; every method "
                             "runs on one thread); wall: elapsed time (default cpu)")
    parser.add_argument("--no-open3d", action="store_true")
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.repeats = [256], 2
    global _clock
    _clock = CLOCK[args.clock]
    print(f"clock: {args.clock}; best of {args.repeats}; one thread")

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
        tracer = Tracer(mesh)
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
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
