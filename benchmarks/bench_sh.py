"""SH engine benchmark: Gaunt sparsity, numpy throughput of the log-blocker pipeline, and shading error of
SH exponentiation against a quadrature ("ray-traced") ground truth, for orders 2..6.

Scenes: a receiver at the origin with normal +z; random opaque spheres whose centres lie above 10 degrees
elevation (angular radius 5-35 degrees for up to 16 spheres, 3-12 degrees for 32 and 64); lighting
``L = 1 + 4 max(0, w.s)^4`` (uniform sky plus a sun lobe at 30-80 degrees elevation).
Ground truth ``E = int L V max(0, z) dw`` with the exact binary visibility V on a 200 x 400
Gauss-Legendre x uniform-phi grid. Shading at order n is ``dot(P_n(L max(0,z)), V_n)`` where V_n is:
* floor: the exact V projected at order n (the truncation floor),
* product: sphere caps (closed form) multiplied one by one with triple products,
* exact_exp / hde / ol: sum of table log vectors, then exp_exact / exp_hde / exp_ol.
Errors are |E_n - E| / E_unoccluded, averaged over scenes. Prints one JSON object last.
"""
import json
import os
import sys
import time
from math import pi

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from shlight_addon.sh import basis, logexp, products, tables, zonal  # noqa: E402

ORDERS = (2, 3, 4, 5, 6)
COUNTS = (1, 2, 4, 8, 16, 32, 64)
MAIN_COUNT = 16
MAIN_SCENES = 24
SWEEP_SCENES = 8
THROUGHPUT_POINTS = 20000
THROUGHPUT_BLOCKERS = 16


def grid(nt=200, nphi=400):
    t, wt = np.polynomial.legendre.leggauss(nt)
    phi = 2 * pi * (np.arange(nphi) + 0.5) / nphi
    st = np.sqrt(1 - t * t)
    d = np.stack(np.broadcast_arrays(st[:, None] * np.cos(phi), st[:, None] * np.sin(phi), t[:, None]), -1)
    return d.reshape(-1, 3), np.repeat(wt, nphi) * 2 * pi / nphi


def above(rng, n, lo_deg):
    z = rng.uniform(np.sin(np.radians(lo_deg)), 1, n)
    p = rng.uniform(0, 2 * pi, n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(p), r * np.sin(p), z], 1)


def make_scene(rng, count):
    lo, hi = (5.0, 35.0) if count <= 16 else (3.0, 12.0)
    sun = above(rng, 1, 30.0)[0]
    while sun[2] > np.sin(np.radians(80.0)):
        sun = above(rng, 1, 30.0)[0]
    return dict(centres=above(rng, count, 10.0), alpha=np.radians(rng.uniform(lo, hi, count)), sun=sun)


def ground_truth(scene, dirs, w):
    cos_a = np.cos(scene["alpha"])
    vis = np.all((dirs @ scene["centres"].T) < cos_a[None, :], axis=1).astype(np.float64)
    light_cos = (1 + 4 * np.maximum(0, dirs @ scene["sun"]) ** 4) * np.maximum(0, dirs[:, 2])
    return vis, light_cos, float(np.sum(w * light_cos * vis)), float(np.sum(w * light_cos))


def shading_errors(order, scenes, truths, y_grid, w):
    k = order * order
    table = tables.blocker_log_table(order)
    errs = {key: [] for key in ("floor", "product", "exact_exp", "hde", "ol")}
    squarings = []
    for scene, (vis, light_cos, e_ref, e_unocc) in zip(scenes, truths):
        yk = y_grid[:, :k]
        lh = yk.T @ (w * light_cos)
        shade = lambda v: abs(float(lh @ v) - e_ref) / e_unocc  # noqa: E731
        errs["floor"].append(shade(yk.T @ (w * vis)))
        caps = zonal.rotate_zonal(zonal.sphere_visibility_zonal(scene["alpha"], order), scene["centres"])
        prod = caps[0]
        for c in caps[1:]:
            prod = products.triple_product(prod, c)
        errs["product"].append(shade(prod))
        f = zonal.rotate_zonal(table.lookup(scene["alpha"]), scene["centres"]).sum(axis=0)
        errs["exact_exp"].append(shade(logexp.exp_exact(f)))
        errs["hde"].append(shade(logexp.exp_hde(f)))
        errs["ol"].append(shade(logexp.exp_ol(f)))
        squarings.append(int(logexp.hde_squarings(np.linalg.norm(f[1:]))))
    return {key: float(np.mean(v)) for key, v in errs.items()}, {key: float(np.max(v)) for key, v in errs.items()}, \
        float(np.mean(squarings))


def throughput(order, rng, method):
    """Points per second: log-sum of 16 table blockers + exp + triple product with a visibility vector."""
    table = tables.blocker_log_table(order)
    n, b = THROUGHPUT_POINTS, THROUGHPUT_BLOCKERS
    centres = above(rng, n * b, 10.0)
    alpha = np.radians(rng.uniform(5, 35, n * b))
    baked = rng.normal(size=(n, order * order)) * 0.1
    baked[:, 0] += np.sqrt(4 * pi)
    t0 = time.perf_counter()
    logs = zonal.rotate_zonal(table.lookup(alpha), centres).reshape(n, b, -1).sum(axis=1)
    g = method(logs)
    products.triple_product(g, baked)
    return n / (time.perf_counter() - t0)


def main():
    t_start = time.perf_counter()
    rng = np.random.default_rng(2006)
    dirs, w = grid()
    y_grid = basis.eval_basis(dirs, max(ORDERS))
    main_scenes = [make_scene(rng, MAIN_COUNT) for _ in range(MAIN_SCENES)]
    main_truth = [ground_truth(s, dirs, w) for s in main_scenes]
    sweep = {c: [make_scene(rng, c) for _ in range(SWEEP_SCENES)] for c in COUNTS}
    sweep_truth = {c: [ground_truth(s, dirs, w) for s in sweep[c]] for c in COUNTS}
    records = []
    for order in ORDERS:
        t0 = time.perf_counter()
        tables.blocker_log_table(order)
        tables.ol_table(order)
        build_s = time.perf_counter() - t0
        mean, worst, sq = shading_errors(order, main_scenes, main_truth, y_grid, w)
        per_count = []
        for c in COUNTS:
            m, _, s = shading_errors(order, sweep[c], sweep_truth[c], y_grid, w)
            per_count.append({"blockers": c, "ol_error": round(m["ol"], 5), "hde_error": round(m["hde"], 5),
                              "product_error": round(m["product"], 5), "floor_error": round(m["floor"], 5),
                              "mean_squarings": round(s, 2)})
        gt = products.gaunt_tensor(order)
        records.append({
            "order": order,
            "gaunt_nonzeros": gt.nnz,
            "gaunt_square_terms": gt.sq_nnz,
            "points_per_s": round(throughput(order, rng, logexp.exp_hde)),
            "points_per_s_ol": round(throughput(order, rng, logexp.exp_ol)),
            "ol_error": round(mean["ol"], 5),
            "hde_error": round(mean["hde"], 5),
            "exact_exp_error": round(mean["exact_exp"], 5),
            "product_error": round(mean["product"], 5),
            "floor_error": round(mean["floor"], 5),
            "max_errors": {k: round(v, 5) for k, v in worst.items()},
            "hde_mean_squarings": round(sq, 2),
            "table_build_s": round(build_s, 2),
            "ol_vs_hde_by_blockers": per_count,
        })
        print("order %d: floor %.4f product %.4f exact_exp %.4f hde %.4f ol %.4f  %d pts/s" % (
            order, mean["floor"], mean["product"], mean["exact_exp"], mean["hde"], mean["ol"],
            records[-1]["points_per_s"]), flush=True)
    print(json.dumps({"benchmark": "sh", "main_scene": "%d spheres of 5-35 deg, %d scenes" % (MAIN_COUNT, MAIN_SCENES),
                      "sweep_scenes_per_count": SWEEP_SCENES, "throughput_points": THROUGHPUT_POINTS,
                      "throughput_blockers": THROUGHPUT_BLOCKERS, "cpu_count": os.cpu_count(),
                      "seconds": round(time.perf_counter() - t_start, 1), "orders": records}))


if __name__ == "__main__":
    main()
