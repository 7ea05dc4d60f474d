"""Interface costs: what a panel redraw spends on bake stale checks, and what Shadow Strength below 1 costs.

Prints one JSON object on the last line:
* ``hash_ms_<n>``: ``prt_storage.geometry_hash`` of a baked grid of ``n`` vertices (what every redraw of the
  Visibility Bake panel and of the viewport's status lines paid per receiver before ``bake_cache``);
  ``cached_ms_<n>``: ``bake_cache.bake_status`` on the same mesh once cached (a redraw now); medians of
  ``--repeats`` calls.
* ``frame_ms_strength_1`` / ``frame_ms_strength_0.5``: ``offscreen.render_offscreen`` at 512 x 512 of the GPU test
  scene (PRT floor, volume ball, 21 spheres, sun, lamp, world; Sharp sun and sky), strengths 1 and 0.5 drawn
  alternately ``--rounds`` times, medians; ``strength_cost`` their ratio. On llvmpipe (the GPU emulated on
  the CPU) unless a real GPU is present.
"""
import argparse
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "blender_tests"))

import bpy  # noqa: E402
import numpy as np  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)

import shlight_addon  # noqa: E402

shlight_addon.register()

from shlight_addon.blender import bake_cache, draw, offscreen, prt_storage  # noqa: E402


def _median_ms(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000.0)
    return float(np.median(times))


def stale_checks(n_side, repeats):
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=n_side - 1, y_subdivisions=n_side - 1, size=10.0)
    obj = bpy.context.object
    n = len(obj.data.vertices)
    meta = {"order": 2, "rays": 1, "mode": "SCENE", "seconds": 0.0, "vertices": n, "baked_at": "bench",
            "geometry_hash": prt_storage.geometry_hash(obj, "SCENE")}
    zeros = np.zeros((n, 4), np.float32)
    prt_storage.write_two_sided(obj.data, zeros, zeros, np.tile([0.0, 0.0, 1.0], (n, 1)), meta)
    bake_cache.clear()
    assert bake_cache.bake_status(obj, 2)[0]
    return n, _median_ms(lambda: prt_storage.geometry_hash(obj, "SCENE"), repeats), \
        _median_ms(lambda: bake_cache.bake_status(obj, 2), repeats)


def strength_frames(rounds, size=512):
    from test_shading_gpu import _build_scene
    bpy.ops.wm.read_homefile(use_empty=True)
    from helpers import require_gpu
    require_gpu()       # a GPU context outside a render (llvmpipe through EGL here)
    scene = bpy.context.scene
    _build_scene(scene)
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, size, size)
    times = {1.0: [], 0.5: []}
    for s in times:                                       # warm-up: shaders compiled
        offscreen.render_offscreen(dg, view, proj, size, size, draw.DrawSettings(4, "HDE", "SHADED", "CAPS", s))
    for _ in range(rounds):
        for s in times:
            t0 = time.perf_counter()
            offscreen.render_offscreen(dg, view, proj, size, size, draw.DrawSettings(4, "HDE", "SHADED", "CAPS", s))
            times[s].append((time.perf_counter() - t0) * 1000.0)
    return {s: float(np.median(t)) for s, t in times.items()}


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--sides", type=int, nargs="+", default=[100, 1000])
    args = p.parse_args(argv)
    out = {}
    for side in args.sides:
        n, hashed, cached = stale_checks(side, args.repeats)
        out["hash_ms_%d" % n] = round(hashed, 3)
        out["cached_ms_%d" % n] = round(cached, 4)
    frames = strength_frames(args.rounds)
    out["frame_ms_strength_1"] = round(frames[1.0], 1)
    out["frame_ms_strength_0.5"] = round(frames[0.5], 1)
    out["strength_cost"] = round(frames[0.5] / frames[1.0], 3)
    out["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:])
