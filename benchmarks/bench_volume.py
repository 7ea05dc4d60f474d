"""Probe-volume bake throughput on the conference room, against raw threaded embreex on the same rays.

Prints one JSON object on the last line: ``probes_per_s``, ``bake_rays_per_s`` (full bake: ray set,
Embree first-hit queries with back-face flags, SH projection, validity), ``embree_raw_rays_per_s`` (the
same rays, the same ``run(..., output=1)`` intersection query, the same batches and thread pool, nothing
else), ``ratio`` = bake / raw rays per second (bar: >= 0.85), the median of the per-repetition ratios; the two
are measured interleaved in one run, alternating order; times are medians. ``ratio_one_thread``: the same
ratio with both on a single worker thread (a quarter of the probes).

Usage: ``.venv/bin/python benchmarks/bench_volume.py [--res 24 16 12] [--rays 256] [--reps 11]``
"""
import argparse
import json
import os
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from shlight_addon.bake import probe_volume  # noqa: E402
from shlight_addon.bake.probe_volume import bake_probes, probe_directions, probe_positions  # noqa: E402
from shlight_addon.bake.ray_engine import RayScene, thread_count, thread_pool  # noqa: E402

CONFERENCE = os.path.join(os.environ.get("SHLIGHT_SHARED_ASSETS") or os.path.join(ROOT, "..", "shared", "assets"),
                          "scenes", "conference_room", "conference.obj")


def load_conference(path=CONFERENCE, scale=0.003):
    """Conference room as Blender would import it: Y-up OBJ to Z-up, file units x 0.003 -> metres."""
    import trimesh
    mesh = trimesh.load(path, force="mesh", process=False)
    v = np.asarray(mesh.vertices, dtype=np.float64) * scale
    v = np.column_stack([v[:, 0], -v[:, 2], v[:, 1]])
    return v, np.asarray(mesh.faces, dtype=np.int64)


def raw_embree(scene, positions, dirs, pool=None):
    """The bake's rays through embreex alone: same batches (probes x rays), same pool, intersect query."""
    n_rays = dirs.shape[0]
    per_task = max(1, scene.batch // n_rays)
    pos32 = positions.astype(np.float32)
    d_tiled = np.ascontiguousarray(np.tile(dirs.astype(np.float32), (per_task, 1)))
    origins = [np.repeat(pos32[s:s + per_task], n_rays, axis=0) for s in range(0, len(pos32), per_task)]
    embree = scene._scene

    def task(o):
        embree.run(o, d_tiled[:len(o)], output=1)

    t0 = time.perf_counter()
    list((pool or thread_pool()).map(task, origins))
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--res", type=int, nargs=3, default=(24, 16, 12))
    ap.add_argument("--rays", type=int, default=256)
    ap.add_argument("--order", type=int, default=4)
    ap.add_argument("--reps", type=int, default=11)
    args = ap.parse_args()
    t = time.perf_counter()
    v, f = load_conference()
    load_s = time.perf_counter() - t
    t = time.perf_counter()
    scene = RayScene(v, f)
    build_s = time.perf_counter() - t
    lo, hi = scene.bounds
    m = np.eye(4)
    m[:3, :3] = np.diag((hi - lo) * 0.5 * 0.98)
    m[:3, 3] = (lo + hi) * 0.5
    positions = probe_positions(m, args.res).reshape(-1, 3)
    dirs = probe_directions(args.rays, 0)
    n_rays = len(positions) * args.rays
    bake_probes(scene, positions[:64], args.order, args.rays)  # warm-up (threads, caches)
    raw_embree(scene, positions[:64], dirs)
    bake_t, raw_t = [], []
    for rep in range(args.reps):  # interleaved, alternating which goes first (shared, noisy machines)
        if rep % 2:
            raw_t.append(raw_embree(scene, positions, dirs))
        t = time.perf_counter()
        coeffs, valid, back = bake_probes(scene, positions, args.order, args.rays)
        bake_t.append(time.perf_counter() - t)
        if not rep % 2:
            raw_t.append(raw_embree(scene, positions, dirs))
    bake_s, raw_s = float(np.median(bake_t)), float(np.median(raw_t))
    # the same comparison on one worker thread (less exposed to other processes on a shared machine)
    one = ThreadPoolExecutor(max_workers=1)
    saved = probe_volume.thread_pool, probe_volume.thread_count
    probe_volume.thread_pool, probe_volume.thread_count = (lambda: one), (lambda: 1)
    sub = positions[: max(1, len(positions) // 4)]
    one_ratio = []
    try:
        for rep in range(args.reps):
            t = time.perf_counter()
            bake_probes(scene, sub, args.order, args.rays)
            b = time.perf_counter() - t
            one_ratio.append(raw_embree(scene, sub, dirs, pool=one) / b)
    finally:
        probe_volume.thread_pool, probe_volume.thread_count = saved
        one.shutdown()
    result = {
        "scene": "conference_room", "triangles": scene.n_triangles, "probes": len(positions),
        "resolution": list(args.res), "rays_per_probe": args.rays, "order": args.order,
        "threads": thread_count(), "reps": args.reps, "load_s": round(load_s, 2), "build_s": round(build_s, 3),
        "bake_s": round(bake_s, 4), "raw_s": round(raw_s, 4),
        "invalid_probes": int((~valid).sum()), "mean_dc": round(float(coeffs[valid, 0].mean()), 4),
        "probes_per_s": round(len(positions) / bake_s, 1),
        "bake_rays_per_s": round(n_rays / bake_s, 0),
        "embree_raw_rays_per_s": round(n_rays / raw_s, 0),
        "ratio": round(float(np.median(np.array(raw_t) / np.array(bake_t))), 4),
        "ratio_all_reps": [round(r / b, 3) for b, r in zip(bake_t, raw_t)],
        "ratio_one_thread": round(float(np.median(one_ratio)), 4),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
