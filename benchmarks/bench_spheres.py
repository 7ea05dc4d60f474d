"""Sphere-proxy fitting benchmark: variational fit (Wang et al. 2006) vs the k-means baseline.

Per mesh (Stanford bunny with its bottom holes closed by fans, Utah teapot, CesiumMan in its rest pose)
and sphere count (8, 16, 32, 64): ``outside_volume`` (union of spheres outside the mesh / mesh volume),
``uncovered`` (fraction of the mesh volume outside every sphere), ``seconds`` (wall time of the fit,
voxelisation included; ``cpu_seconds`` = process CPU time, which a shared, loaded machine inflates less),
for the fit and for the baseline. Errors come from the independent Monte-Carlo
evaluator (random points, ray-parity inside test), not from the fit's own grid.
Reference (issue 6, same kind of evaluator): public C++ Wang implementation on the bunny
0.995 / 0.516 / 0.376 / 0.208 at 8 / 16 / 32 / 64 spheres (3-10 min per fit); its k-means baseline
1.72 / 1.26 / 0.87 / 0.48. Prints one JSON object as the last line.

Run: .venv/bin/python benchmarks/bench_spheres.py [--counts 8 16] [--meshes bunny]
"""
import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
ASSETS = os.environ.get("SHLIGHT_SHARED_ASSETS") or os.path.normpath(os.path.join(ROOT, "..", "shared", "assets"))

from shlight_addon.proxies.solid_sampling import close_holes, signed_volume, weld_vertices  # noqa: E402
from shlight_addon.proxies.sphere_fit import fit_spheres, kmeans_baseline  # noqa: E402
from shlight_addon.proxies.sphere_metrics import evaluate_spheres  # noqa: E402


def load(name):
    import trimesh
    if name == "bunny":
        m = trimesh.load(os.path.join(ASSETS, "meshes", "stanford-bunny.obj"), force="mesh", process=False)
        v, t = close_holes(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))
    elif name == "teapot":
        m = trimesh.load(os.path.join(ASSETS, "meshes", "teapot.obj"), force="mesh", process=False)
        v, t = weld_vertices(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))
    elif name == "cesiumman":
        m = trimesh.load(os.path.join(ASSETS, "characters", "CesiumMan.glb"), force="mesh", process=False)
        v, t = weld_vertices(np.asarray(m.vertices, float), np.asarray(m.faces, np.int64))
    else:
        raise ValueError(name)
    if signed_volume(v, t) < 0:
        t = t[:, ::-1].copy()
    return v, t


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--counts", type=int, nargs="*", default=[8, 16, 32, 64])
    ap.add_argument("--meshes", nargs="*", default=["bunny", "teapot", "cesiumman"])
    args = ap.parse_args()
    out = {"evaluator": "monte_carlo_parity, 200k points", "meshes": {}}
    beats = True
    for name in args.meshes:
        v, t = load(name)
        rows = {"vertices": int(len(v)), "triangles": int(len(t))}
        for n in args.counts:
            t0, c0 = time.perf_counter(), time.process_time()
            fit = fit_spheres(v, t, n, seed=0)
            t_fit, c_fit = time.perf_counter() - t0, time.process_time() - c0
            t0, c0 = time.perf_counter(), time.process_time()
            base = kmeans_baseline(v, t, n, seed=0)
            t_base, c_base = time.perf_counter() - t0, time.process_time() - c0
            ef = evaluate_spheres(v, t, fit.centers, fit.radii)
            eb = evaluate_spheres(v, t, base.centers, base.radii)
            rows[str(n)] = {
                "fit": {"outside_volume": round(ef["outside_volume"], 4), "uncovered": float("%.3g" % ef["uncovered"]),
                        "surface_uncovered": float("%.3g" % ef["surface_uncovered"]),
                        "mean_protrusion": float("%.4g" % ef["mean_protrusion"]),
                        "max_protrusion": float("%.4g" % ef["max_protrusion"]),
                        "seconds": round(t_fit, 2), "cpu_seconds": round(c_fit, 2),
                        "solid_method": fit.errors["solid_method"]},
                "kmeans": {"outside_volume": round(eb["outside_volume"], 4), "uncovered": float("%.3g" % eb["uncovered"]),
                           "seconds": round(t_base, 2), "cpu_seconds": round(c_base, 2)},
                "ratio_outside_fit_over_kmeans": round(ef["outside_volume"] / eb["outside_volume"], 3),
            }
            beats &= ef["outside_volume"] < eb["outside_volume"]
            print(name, n, json.dumps(rows[str(n)]), flush=True)
        out["meshes"][name] = rows
    out["fit_beats_kmeans_everywhere"] = bool(beats)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
