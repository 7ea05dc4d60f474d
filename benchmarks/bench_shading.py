"""SH shading benchmark (llvmpipe offscreen GL; Cycles on the CPU).

1. Frame time at 512x512 of the floor + ball scene with 16 / 64 / 256 sphere blockers: the unified SH pass
   against a *plain diffuse pass* of the same scene (``DrawSettings(display_mode='PLAIN')``: albedo x
   (ambient + n.l), same geometry and depth pre-pass), measured side by side; also the SH pass with no
   spheres.
2. Cycles (direct light only) mean absolute error relative to the mean pixel, ``cycles_mae_rel[scene][order]``
   with the default cap model of the distant light (``Scene.shlight.light_model = 'CAPS'``) and
   ``[scene]["order<n>_sh"]`` with the SH model:
   the floor + ball scene (sun 20 / 60 / 5 degrees) and the walker in the room (demo scene: PRT, volume,
   24 fitted spheres; spheres as hidden meshes in Cycles; walker pixels excluded, see
   ``test_shading_demo_cycles.walker_pixels``), the same with a sharper (5 deg) and a softer (45 deg) sun,
   and the end-to-end error with the real walker mesh casting in Cycles instead of its spheres (all pixels).
   ``cycles_noise_floor`` = MAE between two Cycles seeds at the same sample count; the walker room is also
   compared with a 4x-sample Cycles render (``..._vs_1024spp``), closer to the converged image.

Prints ONE JSON object as the last line of stdout (Cycles output on fd 1 is redirected to stderr).
"""
import json
import math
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
import test_shading_demo_cycles as demo  # noqa: E402
from shlight_addon.blender import draw, offscreen  # noqa: E402

DEMO_SAMPLES = 256
DEMO_SIZE = (160, 90)


def frame_times(n_spheres, size=512, repeats=3):
    """{mode: ms} of one offscreen frame of the floor + ball scene with ``n_spheres`` blockers: PLAIN,
    SHADED (cap model, the default) and SHADED_SH (SH light model)."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    scenes.build_scene(scene, n_spheres=n_spheres, width=size, height=size)
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, size, size)
    out = {}
    for mode in ("PLAIN", "SHADED", "SHADED_SH"):
        st = (draw.DrawSettings(4, "HDE", "SHADED", "SH") if mode == "SHADED_SH"
              else draw.DrawSettings(4, "HDE", mode, "CAPS"))
        offscreen.render_offscreen(dg, view, proj, size, size, st)  # warm-up: compile + caches
        t = time.perf_counter()
        for _ in range(repeats):
            offscreen.render_offscreen(dg, view, proj, size, size, st)
        out[mode] = (time.perf_counter() - t) / repeats * 1000.0
    return out


def floor_ball_errors(tmp):
    mae = {}
    for label, ns, ang in (("floor_ball_unoccluded_sun20", 0, 20.0), ("floor_ball_12sph_sun20", 12, 20.0),
                           ("floor_ball_12sph_sun60", 12, 60.0), ("floor_ball_12sph_sun5", 12, 5.0)):
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        scenes.build_scene(scene, n_spheres=ns, sun_angle_deg=ang, width=320, height=180)
        cyc = scenes.render_cycles(scene, os.path.join(tmp, "c.exr"), samples=64)
        mae[label] = {"order%d" % o: round(scenes.compare(scene, cyc, o, light_model="CAPS")[0], 4) for o in (2, 3, 4)}
        mae[label].update({"order%d_sh" % o: round(scenes.compare(scene, cyc, o, light_model="SH")[0], 4)
                           for o in (2, 4)})
    return mae


def demo_errors(tmp):
    """Walker-in-the-room figures: (mae dict, noise floor, info)."""
    t0 = time.perf_counter()
    info = demo.prepare_demo()
    meshes = demo.setup_comparison(info, *DEMO_SIZE)
    prep_s = time.perf_counter() - t0
    scene = bpy.context.scene
    own = demo.walker_pixels(info, *DEMO_SIZE)
    path = os.path.join(tmp, "d.exr")

    def orders(cyc, exclude):
        out = {"order%d" % o: round(demo.mae_rel(scene, cyc, o, exclude, light_model="CAPS")[0], 4)
               for o in (2, 3, 4)}
        out.update({"order%d_sh" % o: round(demo.mae_rel(scene, cyc, o, exclude, light_model="SH")[0], 4)
                    for o in (2, 4)})
        return out

    mae = {}
    c0 = scenes.render_cycles(scene, path, samples=DEMO_SAMPLES, seed=0)
    c1 = scenes.render_cycles(scene, path, samples=DEMO_SAMPLES, seed=1)
    noise = round(demo.noise_floor(c0, c1), 4)
    mae["demo_walker_room_sun20"] = orders(c0, own)
    # the same against a 4x less noisy Cycles reference (its own noise adds to the MAE above)
    mae["demo_walker_room_sun20_vs_%dspp" % (4 * DEMO_SAMPLES)] = orders(
        scenes.render_cycles(scene, path, samples=4 * DEMO_SAMPLES, seed=2), own)
    mae["demo_walker_room_sun20_all_pixels"] = orders(c0, None)
    demo.real_walker_casts(info, meshes, True)
    mae["demo_walker_room_sun20_real_walker_end_to_end"] = orders(
        scenes.render_cycles(scene, path, samples=DEMO_SAMPLES, seed=0), None)
    demo.real_walker_casts(info, meshes, False)
    sun = bpy.data.objects[info["sun"]].data
    for deg in (5.0, 45.0):
        sun.angle = math.radians(deg)
        mae["demo_walker_room_sun%d" % deg] = orders(scenes.render_cycles(scene, path, samples=DEMO_SAMPLES, seed=0),
                                                     own)
    facts = {"room_vertices_refined": info["room_vertices"], "spheres": len(meshes), "prepare_s": round(prep_s, 1),
             "size": list(DEMO_SIZE), "samples": DEMO_SAMPLES, "walker_pixels_excluded": int(own.sum())}
    return mae, noise, facts


def main():
    _init_gpu()
    saved = os.dup(1)
    os.dup2(2, 1)
    t_start = time.perf_counter()
    try:
        base = frame_times(0)
        timing = {str(n): frame_times(n) for n in (16, 64, 256)}
        with tempfile.TemporaryDirectory() as tmp:
            mae = floor_ball_errors(tmp)
            demo_mae, noise, facts = demo_errors(tmp)
            mae.update(demo_mae)
    finally:
        os.dup2(saved, 1)
    print(json.dumps({
        "device": "llvmpipe (CPU GL), Cycles CPU",
        "frame_ms_512": {"sh_0_spheres": round(base["SHADED"], 1), "plain_0_spheres": round(base["PLAIN"], 1),
                         "sh_model_0_spheres": round(base["SHADED_SH"], 1),
                         **{"sh_%s_spheres" % k: round(v["SHADED"], 1) for k, v in timing.items()},
                         **{"sh_model_%s_spheres" % k: round(v["SHADED_SH"], 1) for k, v in timing.items()},
                         **{"plain_%s_spheres" % k: round(v["PLAIN"], 1) for k, v in timing.items()}},
        "frame_ratio_vs_plain_diffuse": {k: round(v["SHADED"] / v["PLAIN"], 2) for k, v in timing.items()},
        "frame_ratio_vs_plain_diffuse_sh_model": {k: round(v["SHADED_SH"] / v["PLAIN"], 2)
                                                  for k, v in timing.items()},
        "frame_ratio_vs_sh_no_spheres": {k: round(v["SHADED"] / base["SHADED"], 2) for k, v in timing.items()},
        "cycles_mae_rel": mae,
        "cycles_noise_floor": {"demo_walker_room_%dspp" % DEMO_SAMPLES: noise},
        "demo": facts,
        "target": "MAE < 5% of the mean pixel at order 4",
        "seconds": round(time.perf_counter() - t_start, 1),
    }))


if __name__ == "__main__":
    main()
