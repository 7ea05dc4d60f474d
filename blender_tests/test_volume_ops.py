"""SH volume operators end to end: add (fit), bake (closed form under a ceiling), storage, stale, bad input, cancel."""
import os
from math import pi, sqrt

import bpy
import numpy as np
import pytest

from helpers import make_mesh_object
from shlight_addon.bake.probe_volume import sample_volumes
from shlight_addon.blender import jobs, ops_volume
from shlight_addon.blender.volume_storage import grid_status, read_grid, scene_grids


def plane(name, z, half, up=True):
    v = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    f = np.array([[0, 1, 2], [0, 2, 3]] if up else [[0, 2, 1], [0, 3, 2]])
    return make_mesh_object(name, v, f)


def add_volume_around(obj_names):
    bpy.ops.object.select_all(action="DESELECT")
    for n in obj_names:
        bpy.data.objects[n].select_set(True)
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    return bpy.context.view_layer.objects.active


def test_add_volume_fits_selection_with_margin(blank):
    cube_v = np.array([[x, y, z] for x in (0, 2) for y in (1, 4) for z in (-1, 0)], float)
    make_mesh_object("Box", cube_v, [[0, 1, 3], [0, 3, 2]])
    plane("Far", 50.0, 1.0)
    vol = add_volume_around(["Box"])
    assert vol.shlight.kind == "VOLUME" and vol.empty_display_type == "CUBE"
    np.testing.assert_allclose(vol.location, (1.0, 2.5, -0.5), atol=1e-6)
    pad = 0.02 * 3.0
    np.testing.assert_allclose(vol.scale, (1.0 + pad, 1.5 + pad, 0.5 + pad), atol=1e-6)
    # no selection: the whole static scene (both objects)
    bpy.ops.object.select_all(action="DESELECT")
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    vol2 = bpy.context.view_layer.objects.active
    assert vol2 != vol and vol2.location.z > 20.0


def test_add_volume_bad_input_creates_nothing(blank):
    n0 = len(bpy.data.objects)
    with pytest.raises(RuntimeError, match="Nothing to fit"):
        bpy.ops.shlight.add_volume()
    make_mesh_object("Dot", np.zeros((3, 3)), [[0, 1, 2]])  # zero-size bounds
    bpy.ops.object.select_all(action="DESELECT")
    bpy.data.objects["Dot"].select_set(True)
    with pytest.raises(RuntimeError, match="zero size"):
        bpy.ops.shlight.add_volume()
    assert len(bpy.data.objects) == n0 + 1


def ceiling_scene():
    plane("Ceiling", 1.0, 200.0)  # normal +z: seen from below it is a back face, but not "most" rays
    vol = add_volume_around(["Ceiling"])
    vol.location = (0.0, 0.0, 0.0)
    vol.scale = (2.0, 1.5, 0.5)   # box z in [-0.5, 0.5], under the ceiling
    vol.shlight.volume_resolution = (4, 3, 2)
    bpy.context.view_layer.update()
    return vol


def test_bake_under_ceiling_matches_hemisphere_and_survives_reload(blank, tmp_path, capfd):
    vol = ceiling_scene()
    ok, msg = grid_status(vol)
    assert not ok and "not baked" in msg
    assert bpy.ops.shlight.bake_volume(order=3, rays=2048) == {"FINISHED"}
    out = capfd.readouterr().out
    assert "shlight: SH volume bake 100%" in out and "shlight: SH volume bake   0%" in out
    grid = read_grid(vol)
    assert grid.coeffs.shape == (4, 3, 2, 9) and grid.valid.all()
    # every probe sees the lower hemisphere (the ceiling is 200 m wide, 0.5..1.5 m above)
    np.testing.assert_allclose(grid.coeffs[..., 0], sqrt(pi), rtol=1e-2)
    np.testing.assert_allclose(grid.coeffs[..., 2], -sqrt(3 * pi) / 2, rtol=1e-2)
    ok, msg = grid_status(vol)
    assert ok, msg
    # sampling between probes and outside the box
    c, inside = sample_volumes(scene_grids(bpy.context.scene), np.array([[0.3, 0.2, 0.1], [9.0, 0, 0]]))
    assert inside.tolist() == [True, False]
    np.testing.assert_allclose(c[0, 0], sqrt(pi), rtol=1e-2)
    np.testing.assert_allclose(c[1, 0], sqrt(4 * pi), rtol=1e-6)
    # save and reload
    path = os.path.join(str(tmp_path), "vol.blend")
    bpy.ops.wm.save_as_mainfile(filepath=path)
    bpy.ops.wm.open_mainfile(filepath=path)
    vol2 = bpy.data.objects["SH Volume"]
    grid2 = read_grid(vol2)
    np.testing.assert_array_equal(grid2.coeffs, grid.coeffs)
    np.testing.assert_array_equal(grid2.valid, grid.valid)
    np.testing.assert_allclose(grid2.matrix, grid.matrix)
    assert grid_status(vol2)[0]
    # moving (or scaling) the empty makes the bake stale; stale grids are not used
    vol2.location.x += 0.25
    bpy.context.view_layer.update()
    ok, msg = grid_status(vol2)
    assert not ok and "stale" in msg
    assert scene_grids(bpy.context.scene) == []
    vol2.location.x -= 0.25
    vol2.scale.z *= 1.5
    bpy.context.view_layer.update()
    assert not grid_status(vol2)[0]
    # order check for the shader
    vol2.scale.z /= 1.5
    bpy.context.view_layer.update()
    assert grid_status(vol2, order=3)[0] and not grid_status(vol2, order=4)[0]


def test_bake_probe_inside_closed_object_is_invalid(blank):
    # a closed cube (outward normals) inside the volume: probes inside it are marked invalid
    v = np.array([[x, y, z] for x in (-0.6, 0.6) for y in (-0.6, 0.6) for z in (-0.6, 0.6)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    f = np.where((np.einsum("ij,ij->i", n, v[f].mean(axis=1)) > 0)[:, None], f, f[:, ::-1])
    make_mesh_object("Cube", v, f)
    vol = add_volume_around(["Cube"])
    vol.scale = (1.0, 1.0, 1.0)
    vol.location = (0.0, 0.0, 0.0)
    vol.shlight.volume_resolution = (5, 5, 5)   # probes at -1, -0.5, 0, 0.5, 1
    bpy.context.view_layer.update()
    assert bpy.ops.shlight.bake_volume(rays=128) == {"FINISHED"}
    grid = read_grid(vol)
    pos = grid.positions()
    inside = np.all(np.abs(pos) < 0.6, axis=-1)
    np.testing.assert_array_equal(grid.valid, ~inside)
    np.testing.assert_allclose(grid.coeffs[inside], 0.0, atol=1e-6)
    assert grid.order == 4 and grid.coeffs.shape[-1] == 16  # the volume's own order setting
    # the stored fallback index points every probe at a nearest valid probe (brute force reference)
    assert "fill" in vol["shl_volume"].keys()
    p = pos.reshape(-1, 3)
    vflat = np.nonzero(grid.valid.reshape(-1))[0]
    best = np.linalg.norm(p[:, None] - p[vflat][None], axis=2).min(axis=1)
    np.testing.assert_allclose(np.linalg.norm(p - p[grid.fill_index], axis=1), best, atol=1e-9)
    # samples inside the cube come from the valid probes around it, never from the dark inside ones
    c, inside_vol = sample_volumes([grid], np.array([[0.1, -0.2, 0.05], [0.0, 0.0, 0.0]]))
    assert inside_vol.all() and (c[:, 0] > 1.0).all()


def test_bake_bad_input_reports_and_changes_nothing(blank):
    with pytest.raises(RuntimeError, match="No SH Volume"):
        bpy.ops.shlight.bake_volume()
    vol = ceiling_scene()
    vol.shlight.volume_use_spacing = True
    vol.shlight.volume_spacing = 0.01   # 401 x 301 x 101 probes
    with pytest.raises(RuntimeError, match="over the limit of 128.*MB"):
        bpy.ops.shlight.bake_volume()
    assert "shl_volume" not in vol.keys()
    vol.shlight.volume_use_spacing = False
    bpy.data.objects["Ceiling"].shlight.role = "DYNAMIC"
    with pytest.raises(RuntimeError, match="No Static casters"):
        bpy.ops.shlight.bake_volume()
    assert "shl_volume" not in vol.keys()
    bpy.data.objects["Ceiling"].shlight.role = "STATIC"
    vol.scale.y = 0.0
    bpy.context.view_layer.update()
    with pytest.raises(RuntimeError, match="zero size"):
        bpy.ops.shlight.bake_volume()
    assert "shl_volume" not in vol.keys()


def test_cancel_midway_keeps_previous_bake(blank, monkeypatch):
    vol = ceiling_scene()
    assert bpy.ops.shlight.bake_volume(order=2, rays=64) == {"FINISHED"}
    before = read_grid(vol)
    second = add_volume_around(["Ceiling"])
    second.location, second.scale = (3.0, 0.0, 0.0), (0.5, 0.5, 0.5)
    bpy.ops.object.select_all(action="DESELECT")  # bake both
    bpy.context.view_layer.update()
    original = ops_volume.VolumeBakeJob.steps
    seen = []

    def steps(self):
        for frac in original(self):
            seen.append((frac, self.status))
            if "volume 2/2" in self.status:
                jobs.request_cancel()   # as Esc would, after the first volume is complete
            yield frac

    monkeypatch.setattr(ops_volume.VolumeBakeJob, "steps", steps)
    assert bpy.ops.shlight.bake_volume(order=3, rays=128) == {"CANCELLED"}
    assert any("volume 1/2" in s for _, s in seen) and any("volume 2/2" in s for _, s in seen)
    after = read_grid(vol)
    assert after.order == 2
    np.testing.assert_array_equal(after.coeffs, before.coeffs)
    assert "shl_volume" not in second.keys()


def test_overlay_handler_follows_register_cycle(blank):
    import shlight_addon
    assert ops_volume._handle is not None
    shlight_addon.unregister()
    try:
        assert ops_volume._handle is None
        assert not hasattr(bpy.types, "SHLIGHT_OT_bake_volume") or \
            not getattr(bpy.types.SHLIGHT_OT_bake_volume, "is_registered", False)
    finally:
        shlight_addon.register()
    assert ops_volume._handle is not None
    bpy.ops.shlight.add_volume.get_rna_type()


def test_damaged_bake_data_is_reported(blank):
    vol = ceiling_scene()
    assert bpy.ops.shlight.bake_volume(order=2, rays=32) == {"FINISHED"}
    # a smaller re-bake replaces the arrays completely
    vol.shlight.volume_resolution = (2, 2, 2)
    assert bpy.ops.shlight.bake_volume(order=2, rays=32) == {"FINISHED"}
    assert read_grid(vol).coeffs.shape == (2, 2, 2, 4) and len(vol["shl_volume"]["coeffs"]) == 32
    vol["shl_volume"]["fill"] = [0, 1, 2, 3, 4, 5, 6, 99]   # out-of-range fallback index
    assert read_grid(vol) is None
    vol["shl_volume"]["fill"] = list(range(8))
    assert read_grid(vol) is not None
    vol["shl_volume"]["coeffs"] = [0.0] * 5   # wrong length for 2x2x2 probes at K=4
    assert read_grid(vol) is None
    ok, msg = grid_status(vol)
    assert not ok and "damaged" in msg
    assert scene_grids(bpy.context.scene) == []


class _AnyLayout:
    """Stands in for a UILayout: records every call, returns itself."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        def call(*args, **kwargs):
            self.calls.append((name, args, kwargs))
            return self
        return call


def test_panel_draws_for_scene_and_volume(blank):
    from types import SimpleNamespace
    vol = ceiling_scene()
    vol.shlight.volume_use_spacing = True
    vol.shlight.volume_spacing = 0.5
    assert ops_volume.volume_resolution(vol).tolist() == [9, 7, 3]  # 4 x 3 x 1 m box at 0.5 m
    layout = _AnyLayout()
    ops_volume.SHLIGHT_PT_volumes.draw(SimpleNamespace(layout=layout), bpy.context)
    labels = [kw.get("text", "") for name, _, kw in layout.calls if name == "label"]
    assert any("not baked" in t for t in labels)
    props = [args[1] for name, args, _ in layout.calls if name == "prop"]
    assert "volume_spacing" in props and "volume_resolution" not in props
