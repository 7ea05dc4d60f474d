"""The demo scene (docs/examples/demo_scene.py) against independent references: the OBJ file's own
coordinates, ray casts through the room, camera projection, the evaluated walker mesh."""
import os
import sys

import bpy
import numpy as np
import pytest

from helpers import ROOT, require_gpu

sys.path.insert(0, os.path.join(ROOT, "docs", "examples"))
import demo_scene  # noqa: E402


@pytest.fixture(scope="module")
def demo():
    return demo_scene.build_demo_scene(progress=None)


def _world_vertices(obj, frame):
    bpy.context.scene.frame_set(frame)
    ev = obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
    me = ev.to_mesh()
    try:
        v = np.empty(len(me.vertices) * 3)
        me.vertices.foreach_get("co", v)
        m = np.array(ev.matrix_world)
    finally:
        ev.to_mesh_clear()
    return v.reshape(-1, 3) @ m[:3, :3].T + m[:3, 3]


def _obj_file_bounds():
    """Bounds of the OBJ's own ``v`` lines, converted as documented: cm -> m, Y-up -> Z-up (x, -z, y)."""
    with open(os.path.join(ROOT, "assets", "holodeck", "holodeck.obj")) as fh:
        v = np.array([line.split()[1:4] for line in fh if line.startswith("v ")], float)
    v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1) * 0.01
    return v.min(axis=0), v.max(axis=0)


def test_objects_and_roles(demo):
    room, walker = bpy.data.objects[demo["room"]], bpy.data.objects[demo["walker"]]
    assert room.type == "MESH" and room.shlight.role == "STATIC"
    assert walker.type == "MESH" and walker.shlight.role == "DYNAMIC"
    assert any(m.type == "ARMATURE" for m in walker.modifiers)
    assert "glTF_not_exported" not in bpy.data.collections
    assert not any(o.name.startswith("Icosphere") for o in bpy.data.objects)
    scene = bpy.context.scene
    assert (scene.frame_start, scene.frame_end, scene.render.fps) == (0, 48, 24)
    assert (demo["frame_start"], demo["frame_end"], demo["fps"]) == (0, 48, 24)


def test_room_is_in_metres_with_scale_applied(demo):
    room = bpy.data.objects[demo["room"]]
    assert np.allclose(np.array(room.matrix_world), np.eye(4))
    v = _world_vertices(room, 0)
    lo, hi = _obj_file_bounds()
    assert np.allclose(v.min(axis=0), lo, atol=1e-4) and np.allclose(v.max(axis=0), hi, atol=1e-4)
    assert 7.0 < hi[0] - lo[0] < 9.0 and 2.5 < hi[2] - lo[2] < 3.5  # an 8 m x 3 m room, not 800 m


def test_walker_walks_on_the_floor_inside_the_room(demo):
    room, walker = bpy.data.objects[demo["room"]], bpy.data.objects[demo["walker"]]
    rv = _world_vertices(room, 0)
    lo, hi = rv.min(axis=0), rv.max(axis=0)
    centres = []
    for frame in (demo["frame_start"], demo["frame_end"]):
        w = _world_vertices(walker, frame)
        assert np.all(w.min(axis=0)[:2] > lo[:2] + 0.3) and np.all(w.max(axis=0) < hi - 0.3), frame
        assert abs(w[:, 2].min() - lo[2]) < 0.05, "feet not on the floor at frame %d" % frame
        centres.append(w.mean(axis=0))
    travel = centres[1] - centres[0]
    assert travel[0] > 1.0 and abs(travel[1]) < 0.2, travel  # walks along +X


def test_walk_is_cyclic_and_feet_do_not_slide(demo):
    walker = bpy.data.objects[demo["walker"]]
    a, b = _world_vertices(walker, 12), _world_vertices(walker, 12 + 48)
    assert np.abs((a - a.mean(0)) - (b - b.mean(0))).max() < 1e-4  # same pose one period later
    prev, slide = _world_vertices(walker, 0), []
    for frame in range(1, 49):
        cur = _world_vertices(walker, frame)
        planted = (cur[:, 2] < 0.03) & (prev[:, 2] < 0.03)
        if planted.sum() > 10:
            slide.append(np.median(cur[planted, 0] - prev[planted, 0]))
        prev = cur
    root_speed = demo_scene.WALK_DISTANCE / 48.0
    assert len(slide) > 20 and abs(np.median(slide)) < 0.15 * root_speed, (np.median(slide), root_speed)


def test_camera_sees_the_walker_and_the_floor(demo):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.blender.scene_arrays import mesh_arrays_from_mesh
    scene, cam = bpy.context.scene, bpy.data.objects[demo["camera"]]
    assert scene.camera == cam
    room = bpy.data.objects[demo["room"]]
    arrays = mesh_arrays_from_mesh(room.data, np.array(room.matrix_world))
    rays = RayScene(arrays.vertices, arrays.triangles)
    walker = bpy.data.objects[demo["walker"]]
    for frame in (0, 24, 48):
        w = _world_vertices(walker, frame)
        centre = 0.5 * (w.min(axis=0) + w.max(axis=0))
        feet = np.array([centre[0], centre[1], w[:, 2].min()])
        for point in (centre, feet):
            x, y, z = world_to_camera_view(scene, cam, Vector(point))
            assert 0.05 < x < 0.95 and 0.05 < y < 0.95 and z > 0, (frame, tuple(point), (x, y, z))
        # no wall between the camera and the walker
        origin = np.array(cam.matrix_world.translation)
        d = centre - origin
        prim, t, _ = rays.intersect(origin[None], (d / np.linalg.norm(d))[None])
        assert prim[0] < 0 or t[0] > np.linalg.norm(d), frame


def test_room_is_open_above_and_lit_inside(demo):
    from shlight_addon.bake.ray_engine import RayScene
    from shlight_addon.blender.scene_arrays import mesh_arrays_from_mesh
    from shlight_addon.sh.sampling import fibonacci_sphere
    room = bpy.data.objects[demo["room"]]
    arrays = mesh_arrays_from_mesh(room.data, np.array(room.matrix_world))
    rays = RayScene(arrays.vertices, arrays.triangles)
    dirs = fibonacci_sphere(4000)
    for point in ((3.5, 0.0, 1.5), (1.0, 0.0, 1.0), (6.5, 1.5, 2.5), (3.5, -2.0, 0.3)):
        prim, _, _ = rays.intersect(np.tile(point, (len(dirs), 1)), dirs)
        # sideways and downwards everything hits a wall or the floor (the walls are intact) ...
        assert np.all(prim[dirs[:, 2] < 0.0] >= 0), point
        # ... straight up the sky is open (the ceiling panels are gone)
        assert np.all(prim[dirs[:, 2] > 0.99] < 0), point
        # and the opening seen from inside is the ceiling rectangle's solid angle, well below 2 pi
        assert 0.05 < np.mean(prim < 0) < 0.5, point
    assert demo["room_closed"] is False
    lamp = bpy.data.objects[demo["lamp"]]
    lo, hi = arrays.vertices.min(axis=0), arrays.vertices.max(axis=0)
    assert lamp.data.type == "POINT" and np.all(np.array(lamp.location) > lo) and np.all(np.array(lamp.location) < hi)
    assert lamp.data.color[0] > lamp.data.color[2]  # warm
    sun = bpy.data.objects[demo["sun"]]
    assert sun.data.type == "SUN" and np.degrees(sun.data.angle) >= 15.0


def test_world_is_courtyard_strength_one(demo):
    world = bpy.context.scene.world
    assert world is not None and world.name == demo["world"]
    out = next(n for n in world.node_tree.nodes if n.type == "OUTPUT_WORLD")
    bg = out.inputs["Surface"].links[0].from_node
    assert bg.type == "BACKGROUND" and bg.inputs["Strength"].default_value == pytest.approx(1.0)
    env = bg.inputs["Color"].links[0].from_node
    assert env.type == "TEX_ENVIRONMENT"
    assert os.path.basename(env.image.filepath) == "courtyard.exr"
    assert env.image.packed_file is not None  # the .blend does not depend on the bpy install path
    bundled = [s.path for s in bpy.context.preferences.studio_lights if s.name == "courtyard.exr"]
    assert bundled and os.path.samefile(demo["world_image"], bundled[0])
    assert env.image.size[0] > 0


def test_demo_driver_writes_blend_and_render(tmp_path):
    require_gpu()
    import demo
    from test_demo_main import FAST  # low settings: the full-size pipeline belongs to `make demo`
    # the room's own black-and-orange look, so the walker's light suit stands out in the Workbench picture
    args = FAST + ["--size", "480", "270", "--room-look", "holodeck"]
    assert demo.main(["demo.py", "--out", str(tmp_path)] + args) == 0
    blend, png = tmp_path / "demo.blend", tmp_path / "demo_scene.png"
    assert blend.exists() and png.exists()
    # the walker is in the picture where the camera projection puts it: its light-grey suit, not the
    # black-and-orange room
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector
    scene = bpy.context.scene
    walker = bpy.data.objects["Cesium_Man"]
    w = _world_vertices(walker, 24)
    img = bpy.data.images.load(str(png))
    try:
        width, height = img.size
        assert (width, height) == (480, 270)
        px = np.array(img.pixels[:]).reshape(height, width, 4)
    finally:
        bpy.data.images.remove(img)
    chest = np.array([w[:, 0].mean(), w[:, 1].mean(), w[:, 2].min() + 0.7 * np.ptp(w[:, 2])])
    x, y, _ = world_to_camera_view(scene, scene.camera, Vector(chest))
    patch = px[int(y * height) - 2:int(y * height) + 3, int(x * width) - 2:int(x * width) + 3, :3]
    colour = np.median(patch.reshape(-1, 3), axis=0)
    assert colour.min() > 0.3 and colour.max() - colour.min() < 0.25, colour
    # and the room is visible around it (not a blank background)
    assert px[..., :3].std() > 0.05
    # the saved file reloads with the scene in it
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    assert {"Holodeck", "Cesium_Man", "Walker", "Camera"} <= set(bpy.data.objects.keys())
    assert bpy.data.objects["Cesium_Man"].shlight.role == "DYNAMIC"
