"""The draw module shades each distinct corner (vertex, UV, normal) once: an indexed vertex buffer."""
import bpy
import numpy as np

from helpers import require_gpu
from shlight_addon.blender import draw, offscreen, receiver_cache


def _distinct_corners(ob):
    """Distinct (vertex, uv, normal) of the cube's corners, counted with Python sets (the reference)."""
    me = ob.data
    uv = me.uv_layers.active.uv
    out = set()
    for lt in me.loop_triangles:
        for li in lt.loops:
            n = tuple(np.float32(x) for x in me.corner_normals[li].vector)
            out.add((me.loops[li].vertex_index, tuple(np.float32(x) for x in uv[li].vector), n))
    return len(out)


def _render(scene):
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, 16, 16)
    return offscreen.render_offscreen(dg, view, proj, 16, 16, draw.DrawSettings(4, "HDE", "SHADED", "SH"))


def test_corners_are_shared_per_vertex_uv_and_normal(blank):
    require_gpu()
    scene = blank
    bpy.ops.mesh.primitive_cube_add(size=2)
    cube = bpy.context.object
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (4, -4, 3)
    cam.rotation_euler = (np.radians(65), 0, np.radians(45))
    scene.collection.objects.link(cam)
    scene.camera = cam
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))   # lights by the normal
    sun.rotation_euler = (0.4, 0.3, 0.0)
    scene.collection.objects.link(sun)
    cube.data.calc_loop_triangles()
    draw.clear_caches()
    rgba, depth, report = _render(scene)
    assert report.objects == 1 and (depth < 1).any()
    entry = next(iter(receiver_cache.entries().values()))
    assert len(entry.rep) == _distinct_corners(cube) == 24          # flat: one per face corner
    assert entry.inv.size == 36                                       # 12 triangles
    flat = rgba.copy()
    bpy.ops.object.shade_smooth()
    cube.data.calc_loop_triangles()
    draw.clear_caches()
    rgba, depth, report = _render(scene)
    entry = next(iter(receiver_cache.entries().values()))
    assert len(entry.rep) == _distinct_corners(cube) == 14          # smooth: split only at UV seams
    assert np.abs(rgba - flat).max() > 0.01                           # the normals really changed
