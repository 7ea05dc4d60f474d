"""Objects that share one mesh (linked duplicates) and the PRT scene bake.

* Without consent nothing of theirs is written and the report names the objects of the shared mesh and
  what to do; the other receivers are baked.
* With ``make_single_user`` each gets a mesh copy of its own holding the visibility of its own place: a
  crate 4 cm from a wall sees the wall on that side (the face's vertices nearly all blocked: the wall covers
  all but ~2% of their hemisphere, closed form below) while its twin in the open does not; undo restores the
  one shared mesh with no bake.
* The bake report says which was done.
"""
import math

import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, select_only
from scene_fixtures_invariance import add_crate, crate_mesh
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.blender import prt_storage
from shlight_addon.blender.ops_bake import make_bake_job, shared_mesh_groups
from shlight_addon.sh.basis import SQRT_4PI

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")

WALL_GAP = 0.04


def _scene():
    bpy.ops.wm.read_homefile(use_empty=True)
    floor = make_mesh_object("Floor", [(-4, -4, 0), (4, -4, 0), (4, 4, 0), (-4, 4, 0)], [(0, 1, 2, 3)])
    floor.shlight.role = "STATIC"
    # a wall of 6 x 3 m in the plane y = 0.25 + gap, facing -y, beside crate A (which spans y in [-0.25, 0.25])
    y = 0.25 + WALL_GAP
    wall = make_mesh_object("Wall", [(-3, y, 0), (3, y, 0), (3, y, 3), (-3, y, 3)], [(0, 3, 2, 1)])
    wall.shlight.role = "STATIC"
    mesh = crate_mesh("CrateMesh", 0.5)
    a = add_crate("CrateA", (0.0, 0.0, 0.0), mesh)
    b = add_crate("CrateB", (2.5, -2.5, 0.0), mesh)
    bpy.context.view_layer.update()
    return floor, wall, a, b


def _face_dc(ob, axis, sign):
    """Mean DC visibility (fraction of the sphere open) of the vertices of ``ob`` strictly inside its face
    whose outward normal is ``sign * axis`` (the 2 x 2 inner grid vertices)."""
    vis = prt_storage.read_visibility(ob.data)
    co = np.array([v.co for v in ob.data.vertices]) - np.array([0.0, 0.0, 0.25])   # crate centre
    half = 0.25
    inner = np.isclose(co[:, axis], sign * half, atol=1e-5)
    for k in range(3):
        if k != axis:
            inner &= np.abs(co[:, k]) < half - 1e-4
    assert inner.sum() == 4
    return float(np.mean(vis[inner, 0])) / SQRT_4PI


def test_groups_list_every_user():
    _floor, _wall, a, b = _scene()
    groups = shared_mesh_groups([a], bpy.context.scene)
    assert groups == {"CrateMesh": ["CrateA", "CrateB"]}


def test_without_consent_nothing_of_theirs_is_written():
    floor, wall, a, b = _scene()
    select_only([])
    job = make_bake_job(bpy.context, "SCENE", 4, 64)
    names = sorted(r.object_name for r in job.receivers)
    assert names == ["Floor", "Wall"]
    text = " ".join(m for _lvl, m in job.notes)
    assert "CrateA, CrateB share the mesh CrateMesh" in text and "Make Single User" in text
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64) == {"FINISHED"}
    assert prt_storage.read_meta(a.data) is None and a.data == b.data
    assert prt_storage.bake_status(floor, 4)[0] and a.data.shl_refined is None   # (the floor on a refined copy)
    # only the shared objects selected: nothing to bake, a clear error, nothing written
    select_only([a, b])
    with pytest.raises(RuntimeError, match="shared mesh CrateMesh"):
        bpy.ops.shlight.bake_visibility(order=4, rays=64)
    assert prt_storage.read_meta(a.data) is None and a.data == b.data


def test_make_single_user_bakes_each_place_and_undo_restores():
    floor, wall, a, b = _scene()
    select_only([])
    bpy.ops.ed.undo_push(message="before the bake")
    job = make_bake_job(bpy.context, "SCENE", 4, 256, make_single_user=True)
    assert sorted(r.object_name for r in job.receivers) == ["CrateA", "CrateB", "Floor", "Wall"]
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256, make_single_user=True) == {"FINISHED"}
    a, b = bpy.data.objects["CrateA"], bpy.data.objects["CrateB"]
    assert a.data != b.data and {a.data.name, b.data.name} >= {"CrateMesh"}
    for ob in (a, b):
        assert prt_storage.bake_status(ob, 4)[0], prt_storage.bake_status(ob, 4)
    # the +y face of A looks at the wall WALL_GAP away; closed form of the open part of its hemisphere: a point
    # at distance g facing a 6 x 3 m rectangle that covers the hemisphere but for the wall's far edges;
    # the fraction of the (cosine-free) hemisphere open is at most the solid angle beyond the wall's top edge
    # seen from the face's highest inner vertex (z = 1/3 * 0.5 ... 2/3 * 0.5 m): < 1 - atan(2.5 / g)/(pi/2)
    # ~ 1%, plus the sides (~1%), so the full-sphere open fraction is < 2% / 2 = 1%
    g = WALL_GAP
    bound = 0.5 * ((1 - math.atan(2.5 / g) / (math.pi / 2)) + 2 * (1 - math.atan(2.7 / g) / (math.pi / 2)))
    a_face = _face_dc(a, 1, +1.0)
    b_face = _face_dc(b, 1, +1.0)
    assert a_face < bound + 0.02, (a_face, bound)
    # B's +y face in the open: nothing above the floor in front of it (the upper half of its hemisphere open)
    assert b_face > 0.15 and b_face > 5 * a_face, (a_face, b_face)
    bpy.ops.ed.undo_push(message="bake")   # in a window the operator's UNDO flag pushes this step
    bpy.ops.ed.undo()
    a, b = bpy.data.objects["CrateA"], bpy.data.objects["CrateB"]
    assert a.data == b.data and a.data.name == "CrateMesh"
    assert prt_storage.read_meta(a.data) is None
    assert prt_storage.read_meta(bpy.data.objects["Floor"].data) is None


def test_report_says_single_user_was_made():
    _scene()
    select_only([])
    job = make_bake_job(bpy.context, "SCENE", 4, 32, make_single_user=True)
    from shlight_addon.blender.jobs import run_job
    run_job(job)
    summary = job.commit(bpy.context)
    assert "made single user" in summary and "CrateB" in summary


class _Layout:
    """Records what a panel draws (labels, operator buttons and the options set on them)."""

    def __init__(self, log=None):
        self.log = [] if log is None else log
        self.enabled = True

    def column(self, align=False):
        return _Layout(self.log)

    row = column

    def label(self, text="", icon="NONE"):
        self.log.append(("label", text))

    def operator(self, idname, text="", icon="NONE"):
        op = type("Op", (), {})()
        self.log.append(("operator", text, op))
        return op


def test_panel_shows_shared_mesh_and_modifiers_with_their_fixes():
    from shlight_addon.blender.ops_bake import _draw_mesh_notes
    _floor, _wall, a, _b = _scene()
    a.modifiers.new("Mirror", "MIRROR")
    layout = _Layout()
    _draw_mesh_notes(layout, bpy.context, a, bpy.context.scene.shlight)
    labels = " ".join(e[1] for e in layout.log if e[0] == "label")
    assert "Mesh CrateMesh is shared by 2 objects" in labels and "Mirror copies the mesh" in labels
    ops = {e[1]: e[2] for e in layout.log if e[0] == "operator"}
    assert ops["Bake Scene, Make Single User"].make_single_user is True
    assert ops["Bake Scene, Apply Modifiers"].apply_modifiers is True
