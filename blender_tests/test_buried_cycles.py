"""Buried vertices against Cycles (direct light): a floor with a box pushed into it.

The floor's vertices under the box start their upper rays inside the box (they first hit its back faces):
the bake marks those sides invalid and re-bakes them at the visible surface point nearest them (the foot of
the box's wall along their edges to valid neighbours; deeper ones take their neighbours' values,
``bake/two_sided.py``). Without that they bake as fully blocked and every floor triangle reaching under the
box darkens its visible part. Metric: the floor's pixels within 10 cm of the box against the floor's pixels
elsewhere, each as mean |ours - Cycles| over the region's mean Cycles pixel; near may exceed far by at most
2 percentage points.
"""
import os
import sys

import bpy
import numpy as np
import pytest

from helpers import ROOT, require_gpu, select_only
from scene_fixtures_twosided import box_mesh, grey_material, grid_mesh, look_at_camera, uniform_world
from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.blender import draw, offscreen, prt_storage

sys.path.insert(0, os.path.join(ROOT, "docs", "examples"))
from demo_reference import camera_rays, render_cycles  # noqa: E402

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")
W, H = 128, 96
BOX = ((-0.33, -0.27, -0.15), (0.31, 0.37, 0.45))


def build(scene):
    uniform_world(scene, 1.0)
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 2.0
    sun.data.angle = np.radians(20)
    sun.rotation_euler = (np.radians(35), 0, np.radians(-50))
    scene.collection.objects.link(sun)
    floor = grid_mesh("Floor", 31, 3.0)          # 10 cm spacing
    box = box_mesh("Box", *BOX)
    for o in (floor, box):
        o.shlight.role = "STATIC"
        grey_material(o, 0.8)
    look_at_camera(scene, (1.2, -1.5, 1.4), (0.0, 0.0, 0.05), lens=30.0)
    scene.render.resolution_x, scene.render.resolution_y = W, H
    scene.render.resolution_percentage = 100
    return floor, box


def floor_regions(scene, floor, box):
    """``(near, far)`` (H, W) bool masks, rows bottom-up: pixels whose first hit is the floor, within 10 cm of
    the box's footprint or farther (but at least 30 cm from the floor's edge)."""
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    o, d = camera_rays(view, proj, W, H)
    verts, tris, owner = [], [], []
    base = 0
    for k, ob in enumerate((floor, box)):
        m = ob.data
        m.calc_loop_triangles()
        co = np.array([v.co[:] for v in m.vertices])
        t = np.array([lt.vertices[:] for lt in m.loop_triangles])
        verts.append(co)
        tris.append(t + base)
        owner.append(np.full(len(t), k))
        base += len(co)
    rs = RayScene(np.concatenate(verts), np.concatenate(tris))
    prim, t, _ = rs.intersect(o, d)
    own = np.concatenate(owner)
    on_floor = (prim >= 0) & (own[np.maximum(prim, 0)] == 0)
    p = o + d * np.where(np.isfinite(t), t, 0.0)[:, None]
    lo, hi = np.array(BOX[0][:2]), np.array(BOX[1][:2])
    gap = np.linalg.norm(np.maximum(np.maximum(lo - p[:, :2], p[:, :2] - hi), 0.0), axis=1)
    inside = np.all(np.abs(p[:, :2]) < 1.2, axis=1)
    near = on_floor & (gap < 0.10)
    far = on_floor & (gap >= 0.10) & inside
    return near.reshape(H, W), far.reshape(H, W)


def region_errors(scene, cycles, near, far):
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    draw.clear_caches()
    ours, _depth, _ = offscreen.render_offscreen(dg, view, proj, W, H, draw.DrawSettings(4, "HDE", "SHADED", "CAPS"))
    out = []
    for mask in (near, far):
        diff = np.abs(ours[..., :3] - cycles[..., :3])[mask]
        out.append(float(diff.mean() / cycles[..., :3][mask].mean()))
    return out


@pytest.mark.xfail(strict=True, reason="not reached: near 4.4% vs far 1.4% of the region's mean (3.1 points over; "
                   "8.6% with the neighbour fill, 11.0% untreated): the contact shadow at the box's foot is finer "
                   "than the floor's 10 cm vertices (docs/decisions.md, Two-sided visibility)")
def test_floor_around_a_box_pushed_into_it_matches_cycles(blank, tmp_path):
    require_gpu()
    scene = blank
    floor, box = build(scene)
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256) == {"FINISHED"}
    meta = prt_storage.read_meta(floor.data)
    assert meta["filled_sides"] >= 30          # the floor vertices under the box (7 x 7 of them)
    near, far = floor_regions(scene, floor, box)
    assert near.sum() > 150 and far.sum() > 1000
    cycles = render_cycles(scene, str(tmp_path / "c.exr"), samples=64)
    err_near, err_far = region_errors(scene, cycles, near, far)
    assert err_near <= err_far + 0.02, (err_near, err_far)
