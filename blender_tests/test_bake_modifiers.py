"""Generative modifiers on a baked receiver (Array, Mirror, Geometry Nodes copy the base mesh to other places).

A floor strip with a Mirror modifier whose mirrored half lies under a roof: the base mesh cannot hold both
halves' visibility. Without consent the bake report names the modifier and the fix, and the draw reports that
the bake does not fit the evaluated mesh instead of showing the base half's visibility on the copy. With
``apply_modifiers`` the evaluated mesh becomes the object's own (modifier gone) and each half carries its own
visibility: against rays cast from its vertices at the real geometry (ray-traced truth).
"""
import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, select_only

from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.blender import prt_storage
from shlight_addon.blender.ops_bake import make_bake_job
from shlight_addon.sh.basis import SQRT_4PI
from shlight_addon.sh.sampling import hemisphere_fibonacci

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")


def _scene():
    n = 8
    xs, ys = np.linspace(0.1, 1.0, n + 1), np.linspace(-0.5, 0.5, n + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    verts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    strip = make_mesh_object("Strip", verts, quads)
    strip.shlight.role = "STATIC"
    mod = strip.modifiers.new("Mirror", "MIRROR")
    mod.use_axis[0] = True
    roof = make_mesh_object("Roof", [(-1.3, -0.8, 0.3), (0.0, -0.8, 0.3), (0.0, 0.8, 0.3), (-1.3, 0.8, 0.3)],
                            [(0, 3, 2, 1)])
    roof.shlight.role = "STATIC"
    bpy.context.view_layer.update()
    return strip, roof


def test_mirror_reported_without_consent(blank):
    strip, _roof = _scene()
    select_only([strip])
    job = make_bake_job(bpy.context, "SCENE", 4, 64)
    text = " ".join(m for _l, m in job.notes)
    assert "Strip: modifier Mirror copies the mesh" in text and "Apply Modifiers" in text
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
    from shlight_addon.blender import draw, receiver_cache
    report = draw.DrawReport()
    prt, _meta, _axes = receiver_cache.read_prt(strip, 4, report, len(strip.evaluated_get(bpy.context.evaluated_depsgraph_get()).data.vertices))
    assert prt is None and any("bake ignored" in w for w in report.warnings)


def test_apply_modifiers_bakes_each_copy(blank):
    strip, _roof = _scene()
    select_only([strip])
    bpy.ops.ed.undo_push(message="before")
    assert bpy.ops.shlight.bake_visibility(order=4, rays=512, apply_modifiers=True) == {"FINISHED"}
    strip = bpy.data.objects["Strip"]
    assert len(strip.modifiers) == 0 and len(strip.data.vertices) == 2 * 81
    assert prt_storage.bake_status(strip, 4)[0], prt_storage.bake_status(strip, 4)
    vis = prt_storage.read_visibility(strip.data)
    co = np.array([v.co for v in strip.data.vertices])
    roof_v = np.array([(-1.3, -0.8, 0.3), (0.0, -0.8, 0.3), (0.0, 0.8, 0.3), (-1.3, 0.8, 0.3)])
    truth = RayScene(roof_v, np.array([[0, 1, 2], [0, 2, 3]]))   # the strip itself is flat: it hides nothing above it
    dirs = hemisphere_fibonacci(np.array([0.0, 0.0, 1.0]), 4096)
    expected = np.array([1 - truth.occluded_batch(np.repeat(p[None] + [0, 0, 1e-4], len(dirs), 0), dirs).mean()
                         for p in co])
    baked = 2.0 * vis[:, 0] / SQRT_4PI
    under, open_ = co[:, 0] < -0.05, co[:, 0] > 0.05
    assert expected[under].mean() < 0.5 * expected[open_].mean()     # the roof matters
    assert np.max(np.abs(baked - expected)) < 0.08, np.max(np.abs(baked - expected))
    bpy.ops.ed.undo_push(message="bake")
    bpy.ops.ed.undo()
    strip = bpy.data.objects["Strip"]
    assert len(strip.modifiers) == 1 and len(strip.data.vertices) == 81 and prt_storage.read_meta(strip.data) is None
