"""Bad or mismatched bakes in the draw module: clear warnings, and the pixels show exactly what is used.

A white plane under a uniform world C = 0.2 seen from above: unshadowed, every pixel is C (SH is exact for a
constant world); a constant visibility v (PRT or volume) gives v * C under the SH light model (the cap
model sharpens visibility towards 0 or 1, see test_shading_sun.py, so these cases use 'SH'). So each case
checks both the message and that the data was used or ignored as the message says.
"""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from shlight_addon.bake.probe_volume import ProbeGrid
from shlight_addon.blender import draw, offscreen, prt_storage, volume_storage
from shlight_addon.shading.shader_source import ShaderBuildError
from test_shading_render import _plane_scene as _render_plane_scene

C = 0.2


def _plane_scene(scene, color):
    _render_plane_scene(scene, color)
    scene.shlight.light_model = "SH"
SQ = np.sqrt(4 * np.pi)


def _render(scene, clear=True, **kw):
    if clear:
        draw.clear_caches()
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, 8, 8)
    kw.setdefault("light_model", scene.shlight.light_model)
    rgba, depth, report = offscreen.render_offscreen(dg, view, proj, 8, 8, draw.DrawSettings(**kw))
    assert (depth < 1).all(), (report.objects, report.warnings, depth.min())
    return rgba[..., :3], report


def _const_prt(ob, v, order, mode="SCENE"):
    n = len(ob.data.vertices)
    vis = np.zeros((n, order * order), np.float32)
    vis[:, 0] = v * SQ
    normals = np.array([vv.normal[:] for vv in ob.data.vertices], np.float32)
    prt_storage.write_two_sided(ob.data, vis, vis, normals, {"order": order, "rays": 1, "mode": mode, "seconds": 0.0,
                                                             "vertices": n, "baked_at": "t%d%s%s" % (order, mode, v),
                                                             "geometry_hash": ""})


def _const_volume(scene, v, order=4):
    e = bpy.data.objects.new("SH Volume", None)
    e.empty_display_type = "CUBE"
    e.scale = (6.0, 6.0, 1.0)
    e.shlight.kind = "VOLUME"
    e.shlight.role = "IGNORE"
    scene.collection.objects.link(e)
    bpy.context.view_layer.update()
    res = (3, 3, 2)
    coeffs = np.zeros(res + (order * order,), np.float32)
    coeffs[..., 0] = v * SQ
    volume_storage.write_grid(e, ProbeGrid(np.array(e.matrix_world), np.array(res), order, coeffs,
                                           np.ones(res, bool), name=e.name), rays=0, seed=0)
    return e


def _has(report, *words):
    return any(all(w in msg for w in words) for msg in report.warnings)


def test_prt_bake_problems_are_reported_and_ignored(blank):
    require_gpu()
    scene = blank
    _plane_scene(scene, (C, C, C))
    wall = bpy.data.objects["Wall"]
    wall.shlight.role = "STATIC"
    px, rep = _render(scene)
    assert _has(rep, "Wall", "no visibility bake")
    np.testing.assert_allclose(px, C, atol=1e-5)
    # an order-5 bake in an order-4 scene: used (truncated), reported
    _const_prt(wall, 0.5, 5)
    px, rep = _render(scene)
    assert _has(rep, "bake order 5", "truncated")
    np.testing.assert_allclose(px, 0.5 * C, atol=1e-5)
    # a modifier that changes the vertex count: the per-vertex bake cannot be mapped, ignored
    mod = wall.modifiers.new("Sub", "SUBSURF")
    mod.subdivision_type = "SIMPLE"
    px, rep = _render(scene)
    assert _has(rep, "Wall", "vertex count")
    np.testing.assert_allclose(px, C, atol=1e-5)
    wall.modifiers.remove(mod)
    # re-baking is picked up by the cached (non-deforming) batch
    px, rep = _render(scene, clear=False)
    _const_prt(wall, 0.25, 4)
    px, rep = _render(scene, clear=False)
    np.testing.assert_allclose(px, 0.25 * C, atol=1e-5)
    assert not rep.warnings, rep.warnings


def test_static_moving_bake_modes_and_shear(blank):
    require_gpu()
    scene = blank
    _plane_scene(scene, (C, C, C))
    wall = bpy.data.objects["Wall"]
    wall.shlight.role = "STATIC_MOVING"
    _px, rep = _render(scene)
    assert _has(rep, "no self visibility bake")
    _const_prt(wall, 0.5, 4, "SCENE")
    px, rep = _render(scene)
    assert _has(rep, "Scene mode")
    np.testing.assert_allclose(px, 0.5 * C, atol=1e-5)
    # a self bake under a sheared parent cannot be rotated: ignored, reported
    _const_prt(wall, 0.5, 4, "SELF")
    parent = bpy.data.objects.new("Squash", None)
    scene.collection.objects.link(parent)
    parent.scale = (1.0, 2.5, 1.0)
    wall.parent = parent
    wall.rotation_euler = (0.0, 0.0, 0.6)
    px, rep = _render(scene)
    assert _has(rep, "shear or mirror")
    np.testing.assert_allclose(px, C, atol=1e-5)
    parent.scale = (1.0, 1.0, 1.0)  # a plain rotation: the (constant) self bake is used
    px, rep = _render(scene)
    assert not _has(rep, "shear")
    np.testing.assert_allclose(px, 0.5 * C, atol=1e-5)


def test_volume_problems_are_reported_and_ignored(blank):
    require_gpu()
    scene = blank
    _plane_scene(scene, (C, C, C))
    wall = bpy.data.objects["Wall"]
    wall.shlight.role = "DYNAMIC"
    e = _const_volume(scene, 0.5)
    px, rep = _render(scene)
    np.testing.assert_allclose(px, 0.5 * C, atol=1e-5)   # sampled at the pixel
    assert not rep.warnings, rep.warnings
    wall.shlight.role = "STATIC"  # Static receivers do not read volumes
    px, rep = _render(scene)
    np.testing.assert_allclose(px, C, atol=1e-5)
    wall.shlight.role = "DYNAMIC"
    e.location = (0.5, 0.0, 0.0)  # moved since the bake: stale
    px, rep = _render(scene)
    assert _has(rep, "SH Volume", "stale")
    np.testing.assert_allclose(px, C, atol=1e-5)
    bpy.data.objects.remove(e)
    _const_volume(scene, 0.5, order=2)  # below the scene order
    px, rep = _render(scene)
    assert _has(rep, "order 2", "order 4 needed")
    np.testing.assert_allclose(px, C, atol=1e-5)


def test_unknown_shader_settings_raise(blank):
    require_gpu()
    scene = blank
    _plane_scene(scene, (C, C, C))
    with pytest.raises(ShaderBuildError, match="display mode"):
        _render(scene, order=4, exp_method="HDE", display_mode="XRAY")
    e = bpy.data.objects.new("B", None)
    e.shlight.kind = "BLOCKER"
    e.location = (0, 0, 1)
    scene.collection.objects.link(e)
    with pytest.raises(ShaderBuildError, match="exponentiation"):
        _render(scene, order=4, exp_method="TAYLOR", display_mode="SHADED")
