"""SH shading against Cycles (direct light only) on a floor + ball scene with sphere blockers.

Cycles sees the blockers as real sphere meshes hidden from the camera (``visible_camera = False``), the
same world colour and a 20 degree sun (low-frequency light, as SH suits), white Diffuse BSDF everywhere, max bounces 0.
The metric is the mean absolute error over pixels both cover, relative to Cycles' mean pixel value.
"""
import os
import sys

import bpy
import numpy as np

from helpers import ROOT, require_gpu
from shlight_addon.blender import draw, offscreen

sys.path.insert(0, os.path.join(ROOT, "docs", "examples"))
from demo_reference import render_cycles  # noqa: E402  (one definition for tests, benchmarks and the demo)


def build_scene(scene, n_spheres=12, sun_angle_deg=20.0, seed=3, width=160, height=90, point_light=False):
    """Floor (Static), ball (Dynamic), ``n_spheres`` opaque blockers (empties + hidden Cycles meshes)."""
    rng = np.random.default_rng(seed)
    white = bpy.data.materials.new("WhiteDiffuse")
    white.use_nodes = True
    nt = white.node_tree
    nt.nodes.remove(nt.nodes["Principled BSDF"])
    dif = nt.nodes.new("ShaderNodeBsdfDiffuse")
    dif.inputs["Color"].default_value = (0.8, 0.8, 0.8, 1)
    nt.links.new(dif.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    bpy.ops.mesh.primitive_plane_add(size=8.0)
    floor = bpy.context.object
    floor.name = "Floor"
    floor.shlight.role = "STATIC"
    floor.data.materials.append(white)
    bpy.ops.mesh.primitive_uv_sphere_add(radius=0.5, location=(-0.6, 0.3, 0.5), segments=48, ring_count=24)
    ball = bpy.context.object
    ball.name = "Ball"
    ball.shlight.role = "DYNAMIC"
    bpy.ops.object.shade_smooth()
    ball.data.materials.append(white)
    for i in range(n_spheres):
        r = float(rng.uniform(0.15, 0.35))
        loc = (float(rng.uniform(-1.8, 1.8)), float(rng.uniform(-1.2, 1.8)), float(rng.uniform(0.6, 1.6)))
        e = bpy.data.objects.new("Blocker%d" % i, None)
        e.empty_display_type = "SPHERE"
        e.empty_display_size = r
        e.location = loc
        e.shlight.kind = "BLOCKER"
        scene.collection.objects.link(e)
        bpy.ops.mesh.primitive_uv_sphere_add(radius=r, location=loc, segments=24, ring_count=12)
        m = bpy.context.object
        m.name = "BlockerMesh%d" % i
        m.shlight.role = "IGNORE"   # not a receiver for shlight; Cycles sees it only through shadows
        m.visible_camera = False
        m.data.materials.append(white)
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.25, 0.3, 0.35, 1)
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 2.5
    sun.data.angle = np.radians(sun_angle_deg)
    sun.rotation_euler = (0.55, 0.25, 0.0)
    scene.collection.objects.link(sun)
    if point_light:  # a local light (sharper than SH order 4 suits): reported by the benchmark only
        lamp = bpy.data.objects.new("Lamp", bpy.data.lights.new("Lamp", "POINT"))
        lamp.data.energy = 150.0
        lamp.data.shadow_soft_size = 0.4
        lamp.location = (1.8, -1.5, 2.2)
        scene.collection.objects.link(lamp)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0.0, -6.5, 4.0)
    cam.rotation_euler = (np.radians(60), 0, 0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    return floor, ball


def compare(scene, cycles_rgba, order=4, exp_method="HDE", light_model=None):
    """(mae_rel, mean Cycles pixel, pixel count) of our linear render against Cycles (``light_model``
    default: the scene's)."""
    dg = bpy.context.evaluated_depsgraph_get()
    w, h = scene.render.resolution_x, scene.render.resolution_y
    view, proj = offscreen.camera_matrices(scene, dg, w, h)
    st = draw.DrawSettings(order, exp_method, "SHADED", light_model or scene.shlight.light_model)
    ours, depth, _report = offscreen.render_offscreen(dg, view, proj, w, h, st)
    mask = (depth < 1.0) & (cycles_rgba[..., 3] > 0.999)
    diff = np.abs(ours[..., :3] - cycles_rgba[..., :3])[mask]
    mean = float(cycles_rgba[..., :3][mask].mean())
    return float(diff.mean() / mean), mean, int(mask.sum())


def test_units_and_soft_shadows_match_cycles(blank, tmp_path):
    require_gpu()
    scene = blank
    # no blockers, 20 degree sun: brightness units (world, sun, albedo) against Cycles
    build_scene(scene, n_spheres=0, sun_angle_deg=20.0)
    mae, mean, n = compare(scene, render_cycles(scene, str(tmp_path / "c0.exr"), samples=32), 4)
    assert n > 0.5 * 160 * 90 and mean > 0.05
    assert mae < 0.05, (mae, mean)
    # 12 blockers under a 60, a 20 and a sharp 5 degree sun: the cap model (default) stays within 5%
    # (measured 3.2% / 2.7% / 2.6% at 32 samples); the SH light model blurs the sun and its sphere
    # shadows (3.8% / 6.4% / 7.5%): it must stay clearly worse under the sharp suns, or the caps do nothing
    for k, angle in enumerate((60.0, 20.0, 5.0)):
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        build_scene(scene, n_spheres=12, sun_angle_deg=angle)
        cyc = render_cycles(scene, str(tmp_path / ("c%d.exr" % (k + 1))), samples=32)
        caps = compare(scene, cyc, 4, light_model="CAPS")[0]
        assert caps < 0.05, (angle, caps)
        if angle < 30.0:
            sh = compare(scene, cyc, 4, light_model="SH")[0]
            assert caps < 0.6 * sh, (angle, caps, sh)


def test_local_light_units_match_cycles(blank, tmp_path):
    """Point, spot (lit as a point) and area lights over a white plane, head-on and at 60 degrees: ours vs
    Cycles within 3%. Local lights use the exact cap irradiance (order-4 SH of the cosine alone would be
    17/16 high head-on and 8% low at 60 degrees); a wrong unit convention, e.g. an area light's
    P / (4 pi A) instead of P / (pi A), is off by 4x.
    """
    require_gpu()
    scene = blank
    white = bpy.data.materials.new("W1")  # Diffuse BSDF: Principled adds a specular layer in Cycles
    white.use_nodes = True
    nt = white.node_tree
    nt.nodes.remove(nt.nodes["Principled BSDF"])
    dif = nt.nodes.new("ShaderNodeBsdfDiffuse")
    dif.inputs["Color"].default_value = (1, 1, 1, 1)
    nt.links.new(dif.outputs[0], nt.nodes["Material Output"].inputs["Surface"])
    bpy.ops.mesh.primitive_plane_add(size=20)
    bpy.context.object.data.materials.append(white)
    world = bpy.data.worlds.new("Black")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0, 0, 0, 1)
    scene.world = world
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.data.type = "ORTHO"
    cam.data.ortho_scale = 0.05
    cam.location = (0, 0, 1.0)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x = scene.render.resolution_y = 8
    scene.render.resolution_percentage = 100
    for kind, size, angle in (("POINT", 0.01, 0), ("POINT", 0.2, 60), ("SPOT", 0.01, 0), ("AREA", 0.2, 0)):
        for ob in [o for o in scene.objects if o.type == "LIGHT"]:
            bpy.data.objects.remove(ob)
        lamp = bpy.data.objects.new("L", bpy.data.lights.new("L", kind))
        lamp.data.energy = 100.0
        if kind == "AREA":
            lamp.data.size = size
        else:
            lamp.data.shadow_soft_size = size
        if kind == "SPOT":
            lamp.data.spot_size = np.radians(120)
        lamp.location = (2.0 * np.sin(np.radians(angle)), 0, 2.0 * np.cos(np.radians(angle)))
        scene.collection.objects.link(lamp)
        cyc = render_cycles(scene, str(tmp_path / ("%s.exr" % kind)), samples=128)
        dg = bpy.context.evaluated_depsgraph_get()
        view, proj = offscreen.camera_matrices(scene, dg, 8, 8)
        ours, _d, _r = offscreen.render_offscreen(dg, view, proj, 8, 8, draw.DrawSettings(4, "HDE", "SHADED"))
        ratio = float(ours[..., 0].mean() / cyc[..., 0].mean())
        assert abs(ratio - 1) < 0.03, (kind, angle, ratio)
