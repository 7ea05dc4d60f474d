"""The walker in the room (docs/examples/demo_scene.py) against Cycles, direct light only.

Pipeline (all through the add-on's operators, as a user would): build the demo scene, bake the room's
PRT (``bake_visibility``), add + bake an SH volume around the walker's path (``add_volume`` /
``bake_volume``), fit 24 spheres to the walker (``fit_spheres``). For the comparison every mesh gets one
white Diffuse BSDF (albedo 0.8), Cycles renders with max bounces 0 (same courtyard world, 20 degree
sun, warm point lamp), the spheres as real UV-sphere meshes hidden from the camera
(``visible_camera = False``) and the walker mesh not casting (``visible_shadow = False``); the
"end-to-end" variant swaps these (the real walker casts, no spheres). Metric: mean absolute error over
pixels both cover, relative to Cycles' mean pixel (``test_shading_cycles.compare``).
"""
import os
import sys

import bpy
import numpy as np

from helpers import require_gpu
from shlight_addon.bake.ray_engine import embree_status
from test_shading_cycles import compare, render_cycles

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FRAME = 24                                      # mid-walk
PATH_BOX = ((1.85, -0.65, 0.0), (4.45, 0.65, 1.95))  # world box around the walker's path (m)


def _demo_module():
    path = os.path.join(REPO, "docs", "examples")
    if path not in sys.path:
        sys.path.insert(0, path)
    import demo_scene
    return demo_scene


def _select(objects):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    for o in objects:
        o.select_set(True)
    bpy.context.view_layer.objects.active = objects[0]


def prepare_demo(spheres=24, prt_rays=256, volume_spacing=0.15, volume_rays=256, frame=FRAME):
    """Build and bake the demo scene in the open session; returns the ``build_demo_scene`` dict."""
    info = _demo_module().build_demo_scene(progress=None)
    scene = bpy.context.scene
    room = bpy.data.objects[info["room"]]
    walker = bpy.data.objects[info["walker"]]
    _select([room])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=prt_rays) == {"FINISHED"}
    _select([walker])
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    vol = bpy.context.view_layer.objects.active
    lo, hi = np.array(PATH_BOX[0]), np.array(PATH_BOX[1])
    vol.location, vol.scale = tuple((lo + hi) / 2), tuple((hi - lo) / 2)
    vol.shlight.volume_use_spacing = True
    vol.shlight.volume_spacing = volume_spacing
    bpy.context.view_layer.update()
    _select([vol])
    assert bpy.ops.shlight.bake_volume(order=4, rays=volume_rays) == {"FINISHED"}
    scene.frame_set(frame)
    _select([walker])
    assert bpy.ops.shlight.fit_spheres(count=spheres) == {"FINISHED"}
    scene.frame_set(frame)
    info["volume"] = vol.name
    return info


def white_diffuse(albedo=0.8):
    mat = bpy.data.materials.new("CompareWhite")
    mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.type != "OUTPUT_MATERIAL":
            nt.nodes.remove(n)
    dif = nt.nodes.new("ShaderNodeBsdfDiffuse")
    dif.inputs["Color"].default_value = (albedo, albedo, albedo, 1)
    nt.links.new(dif.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    return mat


def setup_comparison(info, width=160, height=90):
    """One white diffuse material everywhere, sphere meshes at the blockers (hidden from the camera),
    the walker not casting in Cycles. Returns the list of sphere mesh objects."""
    from shlight_addon.blender.ops_spheres import read_blockers
    scene = bpy.context.scene
    white = white_diffuse()
    for ob in scene.objects:
        if ob.type == "MESH":
            ob.data.materials.clear()
            ob.data.materials.append(white)
    blockers = read_blockers(scene)
    meshes = []
    for i, (c, r) in enumerate(zip(blockers.centers, blockers.radii)):
        bpy.ops.mesh.primitive_uv_sphere_add(radius=float(r), location=tuple(c), segments=24, ring_count=12)
        m = bpy.context.object
        m.name = "CyclesSphere%d" % i
        m.shlight.role = "IGNORE"
        m.visible_camera = False
        m.data.materials.append(white)
        meshes.append(m)
    bpy.data.objects[info["walker"]].visible_shadow = False
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    return meshes


def real_walker_casts(info, meshes, on=True):
    """End-to-end variant: the walker mesh casts in Cycles and the sphere meshes do not (``on``)."""
    bpy.data.objects[info["walker"]].visible_shadow = on
    for m in meshes:
        m.visible_shadow = not on


def test_demo_scene_matches_cycles_order4(blank, tmp_path):
    require_gpu()
    ok, why = embree_status()
    assert ok, why
    info = prepare_demo()
    meshes = setup_comparison(info)
    scene = bpy.context.scene
    assert len(meshes) == 24
    cyc = render_cycles(scene, str(tmp_path / "demo.exr"), samples=48, seed=0)
    mae, mean, n = compare(scene, cyc, 4)
    assert n > 0.5 * 160 * 90 and mean > 0.02, (n, mean)
    assert mae < 0.05, (mae, mean)
