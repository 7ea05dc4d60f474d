"""The demo room with its floor, or a wall, flipped against Cycles (direct light, as bench_shading): no worse than
the room as built + 0.5 percentage points (the one-sided bake left a flipped floor black: ~100% error).

Lighter than test_shading_demo_cycles (no volume, no spheres: the walker does not cast in Cycles and its
pixels are left out; 64 rays per side, 120 x 68, 32 samples): both sides of the comparison share the noise.
"""
import os
import sys
import tempfile

import bmesh
import bpy
import numpy as np
import pytest

from helpers import ROOT, require_gpu, select_only

from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.blender import draw, offscreen

sys.path.insert(0, os.path.join(ROOT, "docs", "examples"))
pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")
W, H = 120, 68


def _flip(room, pick):
    bm = bmesh.new()
    bm.from_mesh(room.data)
    faces = [f for f in bm.faces if pick(f)]
    bmesh.ops.reverse_faces(bm, faces=faces)
    bm.to_mesh(room.data)
    bm.free()
    room.data.update()
    return len(faces)


def _explain_if_not_finite(scene, name, err, count):
    """Fail saying what went wrong when an error is not finite (a blank or non-finite frame): the pixels
    compared, a second render's non-finite and covered pixels, and its warnings."""
    if np.isfinite(err):
        return
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    ours, depth, report = offscreen.render_offscreen(dg, view, proj, W, H, draw.DrawSettings(4, "HDE", "SHADED", "CAPS"))
    pytest.fail("%s: %d pixels compared, %d non-finite, %d covered in a second render; warnings %s"
                % (name, count, int((~np.isfinite(ours)).sum()), int((depth < 1).sum()), report.warnings))


def test_demo_room_with_floor_or_wall_flipped_matches_cycles(blank):
    require_gpu()
    import demo_scene
    from demo_reference import refine_mesh, render_cycles, setup_comparison
    from test_shading_demo_cycles import mae_rel, walker_pixels
    info = demo_scene.build_demo_scene(progress=None)
    scene = bpy.context.scene
    room = bpy.data.objects[info["room"]]
    refine_mesh(room, 0.25)
    scene.frame_set(24)
    setup_comparison(info["walker"], W, H)
    select_only([room])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
    cyc = render_cycles(scene, os.path.join(tempfile.mkdtemp(), "c.exr"), samples=32)
    own = walker_pixels(info, W, H)
    base, _mean, count = mae_rel(scene, cyc, 4, own, light_model="CAPS")
    _explain_if_not_finite(scene, "as built", base, count)
    zmin = min(v.co.z for v in room.data.vertices)
    xmax = max(v.co.x for v in room.data.vertices)
    results = {}
    for name, pick in (("floor", lambda f: f.normal.z > 0.99 and f.calc_center_median().z < zmin + 0.02),
                       ("wall", lambda f: abs(f.normal.x) > 0.99 and f.calc_center_median().x > xmax - 0.3)):
        n = _flip(room, pick)
        assert n > 50, (name, n)
        select_only([room])
        assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
        results[name], _mean, count = mae_rel(scene, cyc, 4, own, light_model="CAPS")
        _explain_if_not_finite(scene, name, results[name], count)
        _flip(room, pick)                        # back as built for the next case
    print("demo vs Cycles: as built %.4f, %s" % (base, results))
    assert base < 0.12
    for name, err in results.items():
        assert err <= base + 0.005, (name, err, base)
