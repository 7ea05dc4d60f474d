"""render_preview operator: colour management (PNG = view transform, EXR = linear), frames, bad input."""
import os

import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import draw, offscreen, prt_storage
from shlight_addon.shading import shader_source


def _plane_scene(scene, color=(0.2, 0.2, 0.2)):
    make_mesh_object("Wall", [(-5, -5, 0), (5, -5, 0), (5, 5, 0), (-5, 5, 0)], [(0, 1, 2, 3)])
    mat = bpy.data.materials.new("White")
    mat.use_nodes = True
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (1, 1, 1, 1)
    bpy.data.objects["Wall"].data.materials.append(mat)
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = tuple(color) + (1,)
    scene.world = world
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, 0, 3)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = 16, 12
    scene.render.resolution_percentage = 100


def _load(path):
    img = bpy.data.images.load(path, check_existing=False)
    w, h = img.size
    px = np.empty(w * h * img.channels, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    return px.reshape(h, w, -1)


def _srgb(x):
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def test_png_standard_is_srgb_and_exr_is_linear(blank, tmp_path):
    require_gpu()
    scene = blank
    _plane_scene(scene)
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0
    # uniform world C on a white plane: <C, H> = pi C exactly in SH, so the linear pixel is C
    out = str(tmp_path / "f_##")
    assert bpy.ops.shlight.render_preview(filepath=out, frame_start=2, frame_end=3, file_format="OPEN_EXR") == {"FINISHED"}
    exr = _load(str(tmp_path / "f_02.exr"))
    assert os.path.exists(str(tmp_path / "f_03.exr"))
    np.testing.assert_allclose(exr[..., :3], 0.2, atol=1e-5)
    assert bpy.ops.shlight.render_preview(filepath=out, frame_start=1, frame_end=1, file_format="PNG") == {"FINISHED"}
    png = _load(str(tmp_path / "f_01.png"))
    np.testing.assert_allclose(png[..., :3], np.round(_srgb(0.2) * 255) / 255, atol=1.01 / 255)
    # a different view transform really changes the PNG (it is applied, not ignored)
    scene.view_settings.exposure = 1.0
    bpy.ops.shlight.render_preview(filepath=out, frame_start=1, frame_end=1, file_format="PNG")
    png2 = _load(str(tmp_path / "f_01.png"))
    np.testing.assert_allclose(png2[..., :3], np.round(_srgb(0.4) * 255) / 255, atol=1.01 / 255)


def test_bad_input_reports(blank, tmp_path, monkeypatch):
    require_gpu()
    scene = blank
    _plane_scene(scene)
    with pytest.raises(RuntimeError, match="no camera"):
        scene.camera = None
        bpy.ops.shlight.render_preview(filepath=str(tmp_path / "x"))
    scene.camera = bpy.data.objects["Cam"]
    # a bake whose order is below the scene order: warned, shading goes on without it
    wall = bpy.data.objects["Wall"]
    vis = np.zeros((4, 4), np.float32); vis[:, 0] = np.sqrt(4 * np.pi)
    prt_storage.write_two_sided(wall.data, vis, vis, np.tile([0.0, 0.0, 1.0], (4, 1)),
                                {"order": 2, "rays": 1, "mode": "SCENE", "seconds": 0.0,
                                 "vertices": 4, "baked_at": "t", "geometry_hash": ""})
    draw.clear_caches()
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, 8, 8)
    _rgba, _d, report = offscreen.render_offscreen(dg, view, proj, 8, 8, draw.DrawSettings(4, "HDE", "SHADED"))
    assert any("bake order 2" in w and "scene order 4" in w for w in report.warnings)
    # a shader that does not compile: clear message, operator cancels, nothing written
    monkeypatch.setattr(shader_source, "fragment_source", lambda *a, **k: "void main() { frag_color = undefined_thing; }")
    draw.clear_caches()
    with pytest.raises(RuntimeError, match="failed to compile"):
        bpy.ops.shlight.render_preview(filepath=str(tmp_path / "bad_#"), file_format="PNG")
    assert not os.path.exists(str(tmp_path / "bad_1.png"))
    monkeypatch.undo()
    draw.clear_caches()
