"""Buried vertices against Cycles (direct light): a floor with a box pushed into it.

The floor's vertices under the box start their upper rays inside the box (they first hit its back faces):
the bake marks those sides invalid and gives them the value whose interpolation along their edges to valid
neighbours best matches the visibility baked on those edges' visible parts (FIT; deeper ones take their
neighbours' values, ``bake/two_sided.py``). Without that they bake as fully blocked and every floor triangle
reaching under the box darkens its visible part. Metric: the floor's pixels within 10 cm of the box against the
floor's pixels elsewhere, each as mean |ours - Cycles| over the region's mean Cycles pixel; near may exceed far
by at most 2 percentage points. The same rule for the demo room's wall around its door (contact sides: a trim
plate 7 mm in front of the wall's vertices, the wall's bottom edge 1 mm under the floor).
"""
import os
import sys

import bpy
import numpy as np
import pytest

from helpers import ROOT, require_gpu, select_only
from scene_fixtures_twosided import box_mesh, grey_material, grid_mesh, look_at_camera, uniform_world
from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.blender import draw, offscreen, prt_refined, prt_storage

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


def test_floor_around_a_box_pushed_into_it_matches_cycles(blank, tmp_path):
    """The default settings (Refine Large Faces with Contacts): neither mesh has an edge over Max Edge, so both are
    baked per vertex first; the floor's vertices under and against the box are contact vertices, so the floor is
    baked again on a refined copy split from their edges where the shadows vary (down to Min Edge Fraction 0.3 of
    its cells' diagonal): the contact shadow and the box's sun-shadow edge near it get vertices. Per vertex
    (Contacts off) the near pixels were 4.2% against 1.35% elsewhere (2.9 points over)."""
    floor = _floor_and_box_against_cycles(blank, tmp_path)
    copy = prt_refined.drawn_copy(floor)
    assert copy is not None and int(prt_storage.read_meta(copy)["levels"]) >= 1
    assert len(copy.vertices) > len(floor.data.vertices)


def test_floor_around_a_box_per_vertex_is_worse_than_the_limit(blank, tmp_path):
    """Control (the criterion is needed): with Contacts off the floor is baked per vertex and its pixels near the
    box miss Cycles by more than the limit (the test above would fail)."""
    blank.shl_refine.contacts = False
    floor = _floor_and_box_against_cycles(blank, tmp_path, limit=None)
    assert prt_refined.drawn_copy(floor) is None


def test_floor_around_a_box_with_all_meshes_refined_matches_cycles(blank, tmp_path):
    """Refine All Meshes (``Scene.shl_refine.all_meshes``, Min Edge Fraction 0.3): the 10 cm floor is refined
    where its visibility varies, down to 0.3 of its cells' diagonal (about 3.5 cm: the contact shadow and the
    sun-shadow edge get vertices), and the box too (its 0.6 m faces): near 3.0% against far 1.3%."""
    blank.shl_refine.all_meshes = True
    floor = _floor_and_box_against_cycles(blank, tmp_path)
    copy = prt_refined.drawn_copy(floor)
    assert copy is not None and len(copy.vertices) > 2 * len(floor.data.vertices)


def _floor_and_box_against_cycles(scene, tmp_path, limit=0.02):
    """Bake (defaults but what ``scene.shl_refine`` was given), render, compare; ``limit`` None: assert the near
    pixels miss by more than 0.02 over far (a control)."""
    require_gpu()
    floor, box = build(scene)
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256) == {"FINISHED"}
    meta = prt_storage.read_meta(prt_refined.drawn_copy(floor) or floor.data)
    assert meta["filled_sides"] >= 30          # the floor vertices under the box (7 x 7 of them)
    near, far = floor_regions(scene, floor, box)
    assert near.sum() > 150 and far.sum() > 1000
    cycles = render_cycles(scene, str(tmp_path / "c.exr"), samples=64)
    err_near, err_far = region_errors(scene, cycles, near, far)
    print("floor + box: near %.4f far %.4f (%+.2f points)" % (err_near, err_far, 100 * (err_near - err_far)))
    if limit is None:
        assert err_near > err_far + 0.02, (err_near, err_far)
    else:
        assert err_near <= err_far + limit, (err_near, err_far)
    return floor


#: the door test's view: inside the demo room, looking at the door in its -x end wall (x = 0.5 m)
DOOR_W, DOOR_H = 128, 96
DOOR_EYE, DOOR_TARGET, DOOR_LENS = (3.2, -0.9, 1.3), (-0.5, 0.0, 0.9), 20.0
#: the holodeck's materials of the door and its recess (trim plate, frame, leaves, inset, screens)
DOOR_PARTS = ("doorframe", "door", "doorinset", "holdeck_material", "screens")
WALL_MATERIAL = "holodeckwirefrane"


def door_regions(room, view, proj):
    """``(near, far)`` (H, W) bool masks, rows bottom-up, from the room's own geometry (Embree first hits): the
    end wall's pixels (wall material, normal along x, x < 0.6 m) within 10 cm of the door parts' extent in the
    wall plane (y, z), and its pixels farther away."""
    m = room.data
    m.calc_loop_triangles()
    names = [s.name if s else "" for s in m.materials]
    co = np.array([v.co[:] for v in m.vertices])
    t = np.array([lt.vertices[:] for lt in m.loop_triangles])
    mat = np.array([names[lt.material_index] for lt in m.loop_triangles])
    normal_x = np.array([abs(lt.normal[0]) for lt in m.loop_triangles])
    part = np.isin(mat, DOOR_PARTS)
    lo, hi = co[t[part]].reshape(-1, 3).min(0), co[t[part]].reshape(-1, 3).max(0)
    o, d = camera_rays(view, proj, DOOR_W, DOOR_H)
    prim, dist, _ = RayScene(co, t).intersect(o, d)
    hit = prim >= 0
    k = np.maximum(prim, 0)
    p = o + d * np.where(hit, dist, 0.0)[:, None]
    wall = hit & (mat[k] == WALL_MATERIAL) & (normal_x[k] > 0.9) & (p[:, 0] < 0.6)
    gap = np.linalg.norm(np.maximum(np.maximum(lo[1:] - p[:, 1:], p[:, 1:] - hi[1:]), 0.0), axis=1)
    return (wall & (gap < 0.10)).reshape(DOOR_H, DOOR_W), (wall & (gap >= 0.10)).reshape(DOOR_H, DOOR_W)


def test_demo_room_wall_around_the_door_matches_cycles(blank, tmp_path):
    """The demo room's door (its trim plate stands 7 mm proud of the wall, over the wall's hole edge; the
    wall's bottom edge runs 1 mm under the floor): the end wall's pixels within 10 cm of the door differ from
    Cycles (direct light: the demo's courtyard world, sun and lamp; white diffuse) by no more than 2 points
    more than the wall's other pixels. The room is baked as the demo bakes it (Scene mode, Refine Large Faces,
    256 rays). The wall vertices at the plate's edge and under the floor are contact sides (half their rays
    hit geometry a few millimetres away): their point value is refitted to their edges' visible parts, and the
    refined copy's new points there take their ends' mean; without that the wall around the door showed a
    dark halo (18.0% near against 5.2% elsewhere, 160 x 120, 128 spp) and the floor-wall junction a dark line."""
    require_gpu()
    from scene_fixtures_invariance import demo_room
    from demo_reference import white_diffuse
    room, _ = demo_room(crates=())
    scene = bpy.context.scene
    look_at_camera(scene, DOOR_EYE, DOOR_TARGET, lens=DOOR_LENS)
    scene.render.resolution_x, scene.render.resolution_y = DOOR_W, DOOR_H
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, DOOR_W, DOOR_H)
    near, far = door_regions(room, view, proj)
    assert near.sum() > 300 and far.sum() > 2000, (near.sum(), far.sum())
    room.data.materials.clear()
    room.data.materials.append(white_diffuse())
    select_only([room])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256, mode="SCENE", refine=True) == {"FINISHED"}
    assert room.data.shl_refined is not None             # baked on a refined copy, as the demo's room is
    draw.clear_caches()
    ours, _depth, _ = offscreen.render_offscreen(bpy.context.evaluated_depsgraph_get(), view, proj, DOOR_W, DOOR_H,
                                            draw.DrawSettings(4, "HDE", "SHADED", "CAPS"))
    cycles = render_cycles(scene, str(tmp_path / "door.exr"), samples=64)
    err = []
    for mask in (near, far):
        err.append(float(np.abs(ours[..., :3] - cycles[..., :3])[mask].mean() / cycles[..., :3][mask].mean()))
    print("door: wall within 10 cm %.4f, elsewhere %.4f" % tuple(err))
    assert err[0] <= err[1] + 0.02, err
