"""Sphere-proxy operators end to end: storage contract, parenting, refit/clear, bad input, the walker."""
import bpy
import numpy as np
import pytest
import trimesh
from helpers import make_mesh_object, shared_asset

from shlight_addon.blender import ops_spheres
from shlight_addon.blender.jobs import run_job
from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
from shlight_addon.errors import CancelledError
from shlight_addon.proxies.solid_sampling import sample_surface
from shlight_addon.proxies.sphere_metrics import in_union


def _activate(obj):
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj


def _box_object(name="Box"):
    m = trimesh.creation.box(extents=(2.0, 1.0, 0.6)).subdivide()
    return make_mesh_object(name, m.vertices, m.faces)


def _spheres_of(name):
    return [o for o in bpy.data.objects if o.shlight.kind == "BLOCKER" and o.shlight.proxy_source == name]


def test_fit_static_mesh_storage_and_follow(blank):
    obj = _box_object()
    obj.location = (1.0, 2.0, 3.0)
    obj.scale = (2.0, 2.0, 2.0)
    bpy.context.view_layer.update()
    _activate(obj)
    assert bpy.ops.shlight.fit_spheres(count=6) == {"FINISHED"}
    spheres = _spheres_of("Box")
    assert len(spheres) == 6
    coll = bpy.data.collections["Shadow Spheres / Box"]
    assert coll.name in bpy.data.collections["Shadow Spheres"].children
    assert all(s.empty_display_type == "SPHERE" and s.parent == obj and s.shlight.opacity == 1.0
               and s.shlight.blocker_enabled and s.name in coll.objects for s in spheres)
    report = coll[ops_spheres.REPORT_KEY]
    assert report["count"] == 6 and report["solid_method"] in ("ray_vote", "winding")
    # the blockers cover the world-space box (an independent set of surface samples)
    arr = evaluated_mesh_arrays(obj, bpy.context.evaluated_depsgraph_get())
    pts, _ = sample_surface(arr.vertices, arr.triangles, 20000, np.random.default_rng(5))
    bs = ops_spheres.read_blockers(blank)
    assert len(bs) == 6 and set(bs.source) == {"Box"}
    assert in_union(pts, bs.centers, bs.radii * (1 + 1e-4)).mean() > 0.999
    # moving the object moves the spheres with it
    before = bs.centers.copy()
    obj.location.x += 5.0
    bpy.context.view_layer.update()
    after = ops_spheres.read_blockers(blank)
    assert np.allclose(after.centers - before, [5.0, 0.0, 0.0], atol=1e-5)
    # opacity and enable flag are read; disabled spheres are skipped
    spheres[0].shlight.opacity = 0.25
    spheres[1].shlight.blocker_enabled = False
    bs = ops_spheres.read_blockers(blank)
    assert len(bs) == 5 and 0.25 in bs.opacity.tolist()
    # hiding the spheres in the viewport keeps them casting
    assert bpy.ops.shlight.show_spheres(show=False) == {"FINISHED"}
    assert len(ops_spheres.read_blockers(blank)) == 5
    # refit replaces, clear removes
    assert bpy.ops.shlight.fit_spheres(count=4) == {"FINISHED"}
    assert len(_spheres_of("Box")) == 4
    _activate(_spheres_of("Box")[0])  # clear from a selected sphere works too
    assert bpy.ops.shlight.clear_spheres() == {"FINISHED"}
    assert _spheres_of("Box") == [] and "Shadow Spheres / Box" not in bpy.data.collections
    assert obj.name in bpy.data.objects


def test_radius_follows_world_scale(blank):
    obj = _box_object()
    _activate(obj)
    assert bpy.ops.shlight.fit_spheres(count=3) == {"FINISHED"}
    r0 = ops_spheres.read_blockers(blank).radii.copy()
    obj.scale = (1.0, 3.0, 1.0)  # largest axis of the world scale
    bpy.context.view_layer.update()
    assert np.allclose(ops_spheres.read_blockers(blank).radii, 3.0 * r0)


def test_bad_input_leaves_nothing(blank):
    plane = make_mesh_object("Plane", [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2, 3]])
    _activate(plane)
    with pytest.raises(RuntimeError, match="volume"):
        bpy.ops.shlight.fit_spheres(count=2)
    box = _box_object()
    _activate(box)
    with pytest.raises(RuntimeError, match="vertices"):
        bpy.ops.shlight.fit_spheres(count=100000)
    empty = bpy.data.objects.new("Empty", None)
    blank.collection.objects.link(empty)
    _activate(empty)
    with pytest.raises(RuntimeError, match="not a mesh"):
        bpy.ops.shlight.fit_spheres(count=2)
    # an armature whose bones do not deform
    arm_data = bpy.data.armatures.new("Rig")
    arm = bpy.data.objects.new("Rig", arm_data)
    blank.collection.objects.link(arm)
    _activate(arm)
    bpy.ops.object.mode_set(mode="EDIT")
    b = arm_data.edit_bones.new("Bone")
    b.head, b.tail = (0, 0, 0), (0, 0, 1)
    b.use_deform = False
    bpy.ops.object.mode_set(mode="OBJECT")
    mod = box.modifiers.new("Armature", "ARMATURE")
    mod.object = arm
    box.vertex_groups.new(name="Bone").add(list(range(len(box.data.vertices))), 1.0, "REPLACE")
    _activate(box)
    with pytest.raises(RuntimeError, match="no deform bones"):
        bpy.ops.shlight.fit_spheres(count=2)
    assert [o for o in bpy.data.objects if o.shlight.kind == "BLOCKER"] == []
    assert "Shadow Spheres" not in bpy.data.collections


def test_cancel_midway_writes_nothing(blank):
    obj = _box_object()
    job = ops_spheres.FitSpheresJob(obj, 4, 0)
    with pytest.raises(CancelledError):
        run_job(job, lambda frac, j: frac > 0.05)
    assert [o for o in bpy.data.objects if o.shlight.kind == "BLOCKER"] == []


def _import_walker():
    bpy.ops.import_scene.gltf(filepath=shared_asset("characters", "CesiumMan_single_action.glb"))
    man = bpy.data.objects["Cesium_Man"]
    arm = bpy.data.objects["Armature"]
    return man, arm


def _uncovered_surface(scene, man, seed):
    arr = evaluated_mesh_arrays(man, bpy.context.evaluated_depsgraph_get())
    pts, _ = sample_surface(arr.vertices, arr.triangles, 20000, np.random.default_rng(seed))
    bs = ops_spheres.read_blockers(scene)
    return float((~in_union(pts, bs.centers, bs.radii)).mean()), bs


def test_walker_spheres_follow_the_walk(blank):
    man, arm = _import_walker()
    blank.frame_set(0)
    _activate(man)
    assert bpy.ops.shlight.fit_spheres(count=24) == {"FINISHED"}
    spheres = _spheres_of(man.name)
    assert len(spheres) == 24
    assert all(s.parent == arm and s.parent_type == "BONE" and s.parent_bone in arm.data.bones
               for s in spheres)
    assert len({s.parent_bone for s in spheres}) >= 8
    unc0, bs0 = _uncovered_surface(blank, man, 1)
    assert unc0 < 0.02
    blank.frame_set(20)
    unc20, bs20 = _uncovered_surface(blank, man, 2)
    moved = np.linalg.norm(bs20.centers - bs0.centers, axis=1).max()
    assert moved > 0.05  # the spheres really moved with the bones
    assert unc20 < 0.02, unc20


def test_cancel_during_the_fit_stops_the_worker(blank):
    """Cancelling once the fit itself runs (not between steps): no spheres, the worker thread ends."""
    import threading
    obj = _box_object()
    job = ops_spheres.FitSpheresJob(obj, 6, 0)
    with pytest.raises(CancelledError):
        run_job(job, lambda frac, j: j.status.startswith("fitting") and frac > 0.1)
    for t in threading.enumerate():
        if t.name == "shlight-sphere-fit":
            t.join(30.0)
            assert not t.is_alive()
    assert job.result is None
    assert [o for o in bpy.data.objects if o.shlight.kind == "BLOCKER"] == []
