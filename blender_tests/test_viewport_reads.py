"""Issue 8 follow-up: one mesh read per receiver per frame, shared by the plan and the draw.

References: ``scene_arrays.evaluated_mesh_arrays`` (the shared reader) and plain RNA reads of the
evaluated mesh for ``viewport.read_receiver``; the plain dictionary grouping of clusters for
``ReceiverPlan.draw_group_members``; call counts for "read once".
"""
import os

import bpy
import numpy as np
import pytest
from mathutils import Matrix

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import draw, viewport
from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
from test_viewport_handler import _walker_scene, crowd_scene


def _rna_corners(obj, depsgraph):
    """(corner vertices (3T,), corner normals (3T, 3)) of the evaluated mesh through the per-item RNA
    paths (``loop_triangles.vertices / loops``, ``corner_normals``)."""
    ob = obj.evaluated_get(depsgraph)
    me = ob.to_mesh()
    try:
        me.calc_loop_triangles()
        nt, nl = len(me.loop_triangles), len(me.loops)
        tv = np.empty(3 * nt, np.int32)
        me.loop_triangles.foreach_get("vertices", tv)
        lp = np.empty(3 * nt, np.int32)
        me.loop_triangles.foreach_get("loops", lp)
        cn = np.empty(3 * nl, np.float32)
        me.corner_normals.foreach_get("vector", cn)
        return tv, cn.reshape(nl, 3)[lp]
    finally:
        ob.to_mesh_clear()


def _check_read(obj, depsgraph):
    arrays, dm = viewport.read_receiver(obj, depsgraph)
    ref = evaluated_mesh_arrays(obj, depsgraph, "WORLD")
    np.testing.assert_allclose(arrays.vertices, ref.vertices, atol=1e-9 * (1 + np.abs(ref.vertices).max()))
    np.testing.assert_allclose(arrays.normals, ref.normals, atol=1e-6)
    np.testing.assert_array_equal(arrays.triangles, ref.triangles)
    tv, cn = _rna_corners(obj, depsgraph)
    np.testing.assert_array_equal(dm.corner_vert, tv)
    np.testing.assert_array_equal(dm.corner_normals, cn)
    inv = np.linalg.inv(ref.matrix)
    obj_space = ref.vertices @ inv[:3, :3].T + inv[:3, 3]
    np.testing.assert_allclose(dm.co, obj_space, atol=1e-5 * (1 + np.abs(obj_space).max()))
    return arrays, dm


def test_read_receiver_matches_the_shared_reader_on_a_skinned_walker(blank):
    floor, body, carrier = _walker_scene()
    scene = bpy.context.scene
    for frame in (1, 13):
        scene.frame_set(frame)
        dg = bpy.context.evaluated_depsgraph_get()
        _check_read(body, dg)         # custom (corner) normals, all triangles, armature-deformed
        _check_read(floor, dg)


def test_read_receiver_quads_ngons_and_a_mirrored_matrix(blank):
    # a quad strip and a concave hexagon: loop triangles are not the faces' own corners here
    v = np.array([[0, 0, 0], [1, 0, 0.2], [2, 0, 0], [0, 1, 0.1], [1, 1, 0], [2, 1, 0.3],
                  [3, 0, 0], [4, 0, 0], [4.2, 1, 0], [3.5, 0.3, 0], [3, 1, 0], [2.8, 0.5, 0]], float)
    mesh = bpy.data.meshes.new("Mixed")
    mesh.from_pydata(v.tolist(), [], [[0, 1, 4, 3], [1, 2, 5, 4], [6, 7, 8, 10, 11], [7, 9, 8]])
    mesh.update()
    obj = bpy.data.objects.new("Mixed", mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.matrix_world = Matrix(((-2.0, 0.0, 0.0, 1.0), (0.0, 0.5, 0.3, -2.0), (0.0, 0.0, 1.5, 0.5), (0, 0, 0, 1)))
    dg = bpy.context.evaluated_depsgraph_get()
    arrays, dm = _check_read(obj, dg)
    assert len(dm.loops) == dm.corner_vert.size and not np.array_equal(dm.loops, np.arange(len(dm.loops)))
    obj.scale = (0.0, 1.0, 1.0)      # singular: reported as a skipped receiver, not a numpy error
    obj.shlight.role = "STATIC"
    bpy.context.view_layer.update()
    plan = viewport.prepare_frame(bpy.context.scene, bpy.context.evaluated_depsgraph_get())
    assert [name for name, _why in plan.skipped] == ["Mixed"]


def _grouped_by_dict(rp, max_spheres):
    """The plain per-cluster dictionary grouping (reference for the vectorised one)."""
    lists, cl = rp.lists, rp.clusters
    folded = lists.lighting
    far = None if lists.far_log is None else np.any(lists.far_log != 0.0, axis=1)
    groups = {}
    for c in range(len(cl)):
        if cl.triangle_offsets[c + 1] == cl.triangle_offsets[c]:
            continue
        lit = folded is not None and far is not None and bool(far[c])
        key = (lists.kept[c].tobytes(), folded[c].tobytes() if lit else b"",
               b"" if lists.sun is None else (lists.sun[c] & lists.kept[c]).tobytes(),
               b"" if lists.pixel_log is None else np.asarray(lists.pixel_log[c], np.float32).tobytes())
        groups.setdefault(key, []).append(c)
    out = []
    for members in groups.values():
        c0 = members[0]
        lit = folded is not None and far is not None and bool(far[c0])
        out.append((np.array(members), np.concatenate([cl.triangles_of(c) for c in members]),
                    lists.of(c0)[:max_spheres], folded[c0] if lit else None,
                    min(int(lists.sun_counts[c0]), max_spheres)))
    return out


@pytest.mark.parametrize("small", [0, 10 ** 6])          # the vectorised grouping, and the small-receiver path
def test_draw_group_members_equal_the_dictionary_grouping(blank, monkeypatch, small):
    monkeypatch.setattr(viewport, "SMALL_GROUPING", small)
    crowd_scene([(-1.5, -1.0), (1.5, 1.0), (1.5, -1.5)], 24, 3.0)
    scene = bpy.context.scene
    scene.frame_set(5)
    dg = bpy.context.evaluated_depsgraph_get()
    # with the log fold every walker cluster has its own far log, so only clusters of the floor can merge;
    # without it (and unculled) the walkers' clusters that keep the same spheres share a draw too
    for cull, log_fold in ((True, True), (True, False), (False, True)):
        monkeypatch.setattr(viewport, "LOG_FOLD", log_fold)
        plan = viewport.prepare_frame(scene, dg, cull=cull)
        merged = 0
        for rp in plan.receivers:
            got, ref = rp.draw_group_members(20), _grouped_by_dict(rp, 20)
            assert len(got) == len(ref)
            merged += len(rp.clusters) - len(got)
            for (m, t, k, d, n), (m2, t2, k2, d2, n2) in zip(got, ref):
                assert n == n2
                np.testing.assert_array_equal(m, m2)
                np.testing.assert_array_equal(t, t2)
                np.testing.assert_array_equal(k, k2)
                assert (d is None) == (d2 is None)
                if d is not None:
                    np.testing.assert_array_equal(d, d2)
        if not (cull and log_fold):
            assert merged > 0                  # some clusters do share a draw


def test_each_receiver_is_read_once_per_frame(blank, monkeypatch):
    """draw_frame reads each receiver's evaluated mesh once (the plan's read): the draw module does not
    read planned receivers again, except for the corner UVs when its topology cache misses."""
    require_gpu()
    import gpu
    crowd_scene([(-1.0, 0.0), (1.0, 0.5)], 12, 2.0)
    scene = bpy.context.scene
    reads, draw_reads, uv_reads = [], [], []
    real_read, real_draw_read, real_uv = viewport.read_draw_mesh, draw._read_mesh, draw._uv_of
    monkeypatch.setattr(viewport, "read_draw_mesh", lambda mesh: reads.append(1) or real_read(mesh))
    monkeypatch.setattr(draw, "_read_mesh", lambda *a, **k: draw_reads.append(1) or real_draw_read(*a, **k))
    monkeypatch.setattr(draw, "_uv_of", lambda ob, read: uv_reads.append(read.uv is None) or real_uv(ob, read))
    view, proj = np.eye(4), np.diag([0.4, 0.4, -0.1, 1.0])
    view[2, 3] = -5.0
    off = gpu.types.GPUOffScreen(32, 32, format="RGBA32F")
    try:
        for frame in (1, 5, 9):
            scene.frame_set(frame)
            del reads[:]
            with off.bind():
                gpu.state.active_framebuffer_get().clear(color=(0, 0, 0, 0), depth=1.0)
                plan = viewport.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj)
            assert len(plan.receivers) == 3
            # two walkers and the floor: one read each on the first frame; the static floor's read is
            # cached after it (its positions, matrix and counts are unchanged)
            assert len(reads) == (3 if frame == 1 else 2), reads
            assert draw_reads == []
            assert len(uv_reads) == 3                   # frame 1 only: UVs for the topology cache
    finally:
        off.free()


def test_static_receivers_are_read_once_and_reread_when_they_change(blank, monkeypatch):
    """A static receiver's read and cluster geometry are reused across frames while its positions,
    matrix and counts stay; moving a vertex, moving the object or adding a modifier re-reads it, and
    every plan's arrays equal a fresh uncached read."""
    from test_viewport_culling import grid_floor
    v, t = grid_floor(6, 2.0)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "STATIC"
    e = bpy.data.objects.new("S", None)
    bpy.context.scene.collection.objects.link(e)
    e.empty_display_type, e.empty_display_size, e.location = "SPHERE", 0.2, (0.3, 0.2, 0.5)
    e.shlight.kind = "BLOCKER"
    scene = bpy.context.scene
    reads = []
    real_read = viewport.read_receiver
    monkeypatch.setattr(viewport, "read_receiver", lambda *a, **k: reads.append(1) or real_read(*a, **k))

    def plan_matches_fresh_read():
        dg = bpy.context.evaluated_depsgraph_get()
        plan = viewport.prepare_frame(scene, dg)
        fresh, fresh_dm = real_read(floor, dg)
        rp = plan.by_name()["Floor"]
        np.testing.assert_array_equal(rp.vertices, fresh.vertices)
        np.testing.assert_array_equal(rp.draw_mesh.co, fresh_dm.co)
        np.testing.assert_array_equal(rp.draw_mesh.world_normals(), fresh_dm.world_normals())
        cached = dict(viewport._state["static"])
        viewport._state["static"].clear()                  # the same frame planned without the cache
        n = len(reads)
        again = viewport.prepare_frame(scene, dg).by_name()["Floor"]
        del reads[n:]
        viewport._state["static"].update(cached)
        np.testing.assert_array_equal(rp.lists.kept, again.lists.kept)
        np.testing.assert_array_equal(rp.lists.lighting, again.lists.lighting)
        return plan
    plan_matches_fresh_read()
    assert len(reads) == 1
    plan_matches_fresh_read()
    assert len(reads) == 1                                  # cached
    floor.data.vertices[0].co.z += 0.5                     # an edit without any depsgraph handler
    floor.data.update()
    plan_matches_fresh_read()
    assert len(reads) == 2
    floor.location.x += 1.0
    plan_matches_fresh_read()
    assert len(reads) == 3
    plan_matches_fresh_read()
    assert len(reads) == 3
    floor.modifiers.new("Wave", "WAVE")                    # deforms: read every frame
    plan_matches_fresh_read()
    plan_matches_fresh_read()
    assert len(reads) == 5
    assert not viewport._state["static"]


_BLAS_PROBE = r'''
import glob, json, os, sys, time
def tids():
    return {int(p.rsplit("/", 1)[1]) for p in glob.glob("/proc/self/task/*")}
before = tids()
import numpy as np
blas = sorted(tids() - before)          # the only threads numpy's import starts: its BLAS pool's workers
sys.path[:0] = [sys.argv[1], os.path.join(sys.argv[1], "blender_tests")]
import os

import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon
shlight_addon.register()
import gpu
from helpers import require_gpu
require_gpu()
from shlight_addon.blender import viewport
from test_viewport_handler import crowd_scene
bpy.ops.wm.read_homefile(use_empty=True)
scene = bpy.context.scene
crowd_scene([(-1.5, 0.0), (1.5, 0.0)], 24, 4.0)
view = np.array([[1, 0, 0, 0], [0, 0.6, 0.8, -1.0], [0, -0.8, 0.6, -11.0], [0, 0, 0, 1.0]])
proj = np.array([[2.0, 0, 0, 0], [0, 2.0, 0, 0], [0, 0, -1.002, -0.2002], [0, 0, -1, 0]])
off = gpu.types.GPUOffScreen(128, 128, format="RGBA32F")
def frame(f):
    scene.frame_set(f)
    with off.bind():
        fb = gpu.state.active_framebuffer_get()
        fb.clear(color=(0, 0, 0, 0), depth=1.0)
        viewport.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj, True)
        fb.read_color(64, 64, 1, 1, 4, 0, "FLOAT")
def ticks():
    out = {}
    for t in blas:
        with open("/proc/self/task/%d/stat" % t) as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        out[t] = int(f[11]) + int(f[12])
    return out
frame(1)
time.sleep(0.6)                         # a worker woken by the set-up spins a while, then sleeps
a = ticks()
for f in (3, 5, 7, 9):
    frame(f)
b = ticks()
print(json.dumps({"blas_threads": blas, "ticks": {str(t): b[t] - a[t] for t in blas},
                  "hz": os.sysconf("SC_CLK_TCK")}))
from shlight_addon.blender import compat
compat.end_process(0)  # bpy 4.2 / 4.5 modules crash in Python's finalisation
'''


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc thread stats")
def test_viewport_frames_do_not_wake_the_blas_thread_pool(tmp_path):
    """No LAPACK / threaded BLAS call on the per-frame path: one ``numpy.linalg.inv`` of the view matrix woke
    OpenBLAS's worker, which then spun for tens of milliseconds per frame on the cores llvmpipe rasterises
    on. In a fresh process (numpy imported first, so its pool's threads are known), four culled crowd frames
    must leave those threads' CPU time (clock ticks from /proc) unchanged."""
    import json
    import subprocess
    import sys
    script = tmp_path / "blas_probe.py"
    script.write_text(_BLAS_PROBE)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.run([sys.executable, str(script), root], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ))
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    if not out["blas_threads"]:
        pytest.skip("numpy's BLAS starts no worker threads here")
    spent = {t: v / out["hz"] for t, v in out["ticks"].items()}
    assert max(spent.values()) <= 0.02, "BLAS workers ran during the frames: %s s" % spent
