"""SH shading benchmark: offscreen frame ms at 512x512 for 16/64/256 spheres vs the same scene with no
spheres (plain SH-diffuse pass), and Cycles mean-absolute-error ratios per order and sun angle.

Prints ONE JSON object as the last line of stdout (Cycles output on fd 1 is redirected to stderr).
"""
import json
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "blender_tests")]

import bpy  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon  # noqa: E402

shlight_addon.register()
from helpers import _init_gpu  # noqa: E402
import test_shading_cycles as scenes  # noqa: E402
from shlight_addon.blender import draw  # noqa: E402


def frame_ms(n_spheres, size=512, repeats=3):
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scenes.build_scene(scene, n_spheres=n_spheres, width=size, height=size)
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = draw.camera_matrices(scene, dg, size, size)
    st = draw.DrawSettings(4, "HDE", "SHADED")
    draw.render_offscreen(dg, view, proj, size, size, st)  # warm-up: compile + caches
    t = time.perf_counter()
    for _ in range(repeats):
        draw.render_offscreen(dg, view, proj, size, size, st)
    return (time.perf_counter() - t) / repeats * 1000.0


def main():
    _init_gpu()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        base = frame_ms(0)
        timing = {str(n): frame_ms(n) for n in (16, 64, 256)}
        mae = {}
        with tempfile.TemporaryDirectory() as tmp:
            for label, ns, ang in (("floor_ball_unoccluded_sun20", 0, 20.0), ("floor_ball_12sph_sun20", 12, 20.0),
                                   ("floor_ball_12sph_sun60", 12, 60.0), ("floor_ball_12sph_sun5", 12, 5.0)):
                bpy.ops.wm.read_homefile(use_empty=True)
                scene = bpy.context.scene
                scenes.build_scene(scene, n_spheres=ns, sun_angle_deg=ang, width=320, height=180)
                cyc = scenes.render_cycles(scene, os.path.join(tmp, "c.exr"), samples=64)
                mae[label] = {"order%d" % o: round(scenes.compare(scene, cyc, o)[0], 4) for o in (2, 3, 4)}
    finally:
        os.dup2(saved, 1)
    print(json.dumps({"device": "llvmpipe (CPU GL)", "frame_ms_512": {"0_spheres_baseline": round(base, 1),
                      **{k: round(v, 1) for k, v in timing.items()}},
                      "frame_ratio_vs_no_spheres": {k: round(v / base, 2) for k, v in timing.items()},
                      "cycles_mae_rel": mae}))


if __name__ == "__main__":
    main()
