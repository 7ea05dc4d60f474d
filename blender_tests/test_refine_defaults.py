"""Refinement by default (issue 19): every entry point bakes as the panel does, lengths in metres through the
scene's Unit Scale, and a clear warning where a scene's size means the forced splits alone would pass the vertex
budget. References: the forced-split vertex count of a quad in closed form (sides of s pieces, a diagonal of k:
each half split uniformly into k^2 triangles, 4 corners + 4 (s - 1) side vertices + (k - 1) diagonal vertices +
2 (k - 1)(k - 2) / 2 interior ones), and the vertex budget itself."""
import bpy
import numpy as np
import pytest

from helpers import select_only
from scene_fixtures_twosided import box_mesh
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.bake.refine import RefineOptions, refine
from shlight_addon.blender import prt_refined, prt_storage
from shlight_addon.blender.jobs import run_job
from shlight_addon.blender.ops_bake import make_bake_job

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex not available")


def _quad_vertices(side, diagonal):
    return 4 + 4 * (side - 1) + (diagonal - 1) + (diagonal - 1) * (diagonal - 2)


def _plane(size, name="Floor"):
    bpy.ops.mesh.primitive_plane_add(size=size)
    floor = bpy.context.active_object
    floor.name = name
    floor.shlight.role = "STATIC"
    return floor


def test_the_operator_follows_the_scenes_refine_setting(blank):
    """Unset, ``refine`` is the scene's Refine Large Faces (on by default): the 6 m quad is drawn from a refined
    copy, the 0.7 m box stays per vertex; the scene setting off bakes per vertex (the copy is unlinked); an
    explicit ``refine=True`` refines whatever the scene says."""
    assert blank.shl_refine.enabled                              # the default of a new scene
    floor = _plane(6.0)
    box = box_mesh("Box", (0.2, 0.3, 0.15), (0.9, 1.0, 0.85))
    box.shlight.role = "STATIC"
    select_only([floor, box])
    assert bpy.ops.shlight.bake_visibility(order=2, rays=32) == {"FINISHED"}
    copy = prt_refined.drawn_copy(floor)
    assert copy is not None and len(copy.vertices) >= _quad_vertices(8, 16)
    assert prt_storage.read_meta(floor.data) is None             # the copy holds the floor's bake
    assert prt_refined.copy_of(box) is None and prt_storage.read_meta(box.data)["vertices"] == 8
    blank.shl_refine.enabled = False
    assert bpy.ops.shlight.bake_visibility(order=2, rays=32) == {"FINISHED"}
    assert prt_refined.copy_of(floor) is None and prt_storage.read_meta(floor.data)["vertices"] == 4
    assert bpy.ops.shlight.bake_visibility(order=2, rays=32, refine=True) == {"FINISHED"}
    assert prt_refined.drawn_copy(floor) is not None
    assert prt_storage.bake_status(floor, 2)[0] and prt_storage.bake_status(box, 2)[0]


def test_lengths_are_metres_through_the_unit_scale(blank):
    """A 2000-unit quad: at Unit Scale 1 (2 km) its forced splits to 1 m need millions of vertices, over the
    2,000,000 budget: the job bakes it per vertex and says why and what fixes it (the panel line too); at Unit
    Scale 0.01 (20 m, centimetres) Max Edge 1 m is 100 units: sides of 20 pieces -> 32, diagonal 28.3 -> 32."""
    floor = _plane(2000.0)
    crate = box_mesh("Crate", (0.0, 0.0, 0.0), (30.0, 30.0, 30.0))   # 30 m at Unit Scale 1: refined alone
    crate.shlight.role = "STATIC"
    select_only([floor, crate])
    dg = bpy.context.evaluated_depsgraph_get()
    options = prt_refined.scene_options(blank)
    assert options.max_edge == pytest.approx(1.0)
    job = make_bake_job(bpy.context, "SCENE", 2, 32, refine=options)
    # the scene is at a wrong scale: every mesh of the bake per vertex (the crate too), one warning with the fix
    assert [r.refine for r in job.receivers] == [None, None]
    warnings = [text for level, text in job.notes if level == "WARNING"]
    assert len(warnings) == 1 and "2000 m across" in warnings[0] and "Unit Scale" in warnings[0], warnings
    assert "per vertex" in warnings[0] and str(_quad_vertices(2048, 4096)) in warnings[0], warnings
    # a concrete Unit Scale to try: centimetres make it a 20 m floor (the common unit nearest a 10 m scene)
    assert "try 0.01: 20 m across" in warnings[0], warnings
    select_only([crate])
    assert make_bake_job(bpy.context, "SCENE", 2, 32, refine=options).receivers[0].refine is not None
    select_only([floor])
    line = prt_refined.estimate_line(floor, dg, options, scale=1.0)
    assert line.startswith("Bake: per vertex") and "Unit Scale (try 0.01)" in line, line

    blank.unit_settings.scale_length = 0.01
    options = prt_refined.scene_options(blank)
    assert options.max_edge == pytest.approx(100.0) and options.min_edge == pytest.approx(30.0)
    job = make_bake_job(bpy.context, "SCENE", 2, 32, refine=options)
    assert job.receivers[0].refine is not None and not [n for n in job.notes if n[0] == "WARNING"], job.notes
    assert job.receivers[0].refine.estimate[0] == _quad_vertices(32, 32)
    line = prt_refined.estimate_line(floor, dg, options, scale=0.01)
    assert line.startswith("Bake: refined, at least %d vertices" % _quad_vertices(32, 32)), line
    run_job(job)
    r = job.receivers[0].refined.result
    edges = np.concatenate([r.triangles[:, [0, 1]], r.triangles[:, [1, 2]], r.triangles[:, [2, 0]]])
    longest = np.linalg.norm(r.points[edges[:, 0]] - r.points[edges[:, 1]], axis=1).max()
    assert longest <= 100.0 + 1e-6                                # no edge over 1 m = 100 units
    assert not r.budget_hit


def test_the_suggested_unit_scale_is_the_models_unit():
    """The suggestion for models whose unit is known: the shared holodeck (831 units across, an 8.3 m room in
    centimetres), a 12 m hall in millimetres, feet and metres; and the scene at its suggested scale is in range."""
    assert prt_refined.suggested_unit_scale(831.0) == 0.01
    assert prt_refined.suggested_unit_scale(12000.0) == 0.001
    assert prt_refined.suggested_unit_scale(30.0) == 0.3048     # 30 ft: 9.1 m
    assert prt_refined.suggested_unit_scale(8.0) == 1.0
    for units in (3.0, 45.0, 700.0, 2706.0, 2e4):
        assert 2.0 <= units * prt_refined.suggested_unit_scale(units) <= 50.0


def test_a_refinement_stopped_by_the_budget_says_so(blank):
    """The tolerance splits of a shadow edge need more vertices than a budget of 400 allows (the forced splits
    of the 6 m floor need 257): the copy keeps to the budget and the job warns."""
    floor = _plane(6.0)
    box = box_mesh("Box", (0.2, 0.3, 0.15), (0.9, 1.0, 0.85))
    box.shlight.role = "STATIC"
    select_only([floor, box])
    blank.shl_refine.max_vertices = 1000        # the property's minimum; a budget below is set on the options
    options = prt_refined.scene_options(blank)
    options = RefineOptions(tolerance=options.tolerance, min_edge=0.05, max_edge=options.max_edge,
                            max_vertices=400)
    job = make_bake_job(bpy.context, "SCENE", 2, 64, refine=options)
    run_job(job)
    rec = next(r for r in job.receivers if r.refine is not None)
    assert rec.object_name == "Floor"
    assert len(rec.refined.result.points) <= 400 and rec.refined.result.budget_hit
    assert any(level == "WARNING" and "vertex budget" in text for level, text in job.notes), job.notes


def test_budget_hit_in_the_core():
    """refine(): a bake that differs from its edge ends' mean everywhere splits every candidate edge; with a
    budget the copy stops at it and reports ``budget_hit``, without one it does not."""
    pts = np.array([[0, 0, 0], [4, 0, 0], [4, 4, 0], [0, 4, 0]], float)
    tris = np.array([[0, 1, 2], [0, 2, 3]])
    nrm = np.tile([0.0, 0.0, 1.0], (4, 1))

    def bake(p, _n):
        return np.stack([np.sin(3.0 * p[:, 0]) * np.cos(2.0 * p[:, 1])] * 2, axis=1) * 3.0

    free = refine(pts, nrm, tris, bake, RefineOptions(min_edge=0.3, max_edge=10.0, max_vertices=100000))
    assert not free.budget_hit and len(free.points) > 120
    capped = refine(pts, nrm, tris, bake, RefineOptions(min_edge=0.3, max_edge=10.0, max_vertices=120))
    assert capped.budget_hit and len(capped.points) <= 120
