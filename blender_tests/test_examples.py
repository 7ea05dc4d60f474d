"""The headless TD scripts (docs/examples/bake_all.py, render_preview.py) run as Blender would run them.

Each script runs in a subprocess under the bpy wheel the way ``blender --background scene.blend --python
script.py -- args`` does: open the .blend, set ``sys.argv`` with the script's arguments after ``--``, run
the file as ``__main__`` (the script registers the add-on itself through ``_addon.py``). The scene is tiny:
a Static floor with a Static box hovering over it, a Dynamic ball that moves between frames 1 and 2, an SH
volume over the floor, a camera, a sun and a grey world, at 64 x 36 pixels.
"""
import os
import subprocess
import sys

import bpy
import numpy as np
import trimesh

from helpers import ROOT, make_mesh_object, require_gpu

EXAMPLES = os.path.join(ROOT, "docs", "examples")
# the script's exit status goes through compat.end_process (bpy 4.2 / 4.5 modules crash in Python's finalisation)
RUNNER = ("import bpy, runpy, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); script = sys.argv[2]; "
          "sys.argv = [script, '--'] + sys.argv[3:]; status = 0\n"
          "try: runpy.run_path(script, run_name='__main__')\n"
          "except SystemExit as exc: status = exc.code\n"
          "sys.path.insert(0, %r); from shlight_addon.blender import compat; compat.end_process(status)" % ROOT)
BOX_CENTRE, BOX_SIZE = (0.8, 0.0, 0.7), 0.8


def run_example(blend, script, *args, timeout=120):
    """Run ``docs/examples/<script>`` on ``blend`` in a fresh bpy process; returns the CompletedProcess."""
    cmd = [sys.executable, "-c", RUNNER, str(blend), os.path.join(EXAMPLES, script)] + [str(a) for a in args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _grid(n, size):
    xs = np.linspace(-size / 2, size / 2, n)
    gx, gy = np.meshgrid(xs, xs)
    verts = np.stack([gx.ravel(), gy.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    faces = np.stack([a, a + 1, a + n + 1, a + n], 1)
    return verts, faces


def build_tiny_scene(path, with_camera=True):
    """Save the test scene to ``path``; returns the names used."""
    scene = bpy.context.scene
    v, f = _grid(11, 4.0)
    floor = make_mesh_object("Floor", v, f)
    floor.shlight.role = "STATIC"
    box = trimesh.creation.box(extents=(BOX_SIZE,) * 3)
    roof = make_mesh_object("Box", box.vertices + np.array(BOX_CENTRE), box.faces)
    roof.shlight.role = "STATIC"
    ball_m = trimesh.creation.icosphere(subdivisions=2, radius=0.4)
    ball = make_mesh_object("Ball", ball_m.vertices, ball_m.faces)
    ball.shlight.role = "DYNAMIC"
    for frame, x in ((1, -1.2), (2, 0.0)):
        ball.location = (x, -0.6, 0.6)
        ball.keyframe_insert("location", frame=frame)
    scene.frame_set(1)
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    floor.select_set(True)
    bpy.context.view_layer.objects.active = floor
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    vol = bpy.context.view_layer.objects.active
    vol.scale = (2.0, 2.0, 1.0)
    vol.location = (0.0, 0.0, 1.0)
    vol.shlight.volume_resolution = (4, 4, 3)
    if with_camera:
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        cam.location = (0.0, -5.0, 3.5)
        cam.rotation_euler = (np.radians(55), 0.0, 0.0)
        scene.collection.objects.link(cam)
        scene.camera = cam
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 3.0
    sun.data.angle = np.radians(20.0)
    sun.rotation_euler = (0.4, 0.3, 0.0)
    scene.collection.objects.link(sun)
    world = bpy.data.worlds.new("Grey")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.3, 0.3, 0.3, 1)
    scene.world = world
    scene.render.resolution_x, scene.render.resolution_y = 64, 36
    scene.render.resolution_percentage = 100
    scene.frame_start, scene.frame_end = 1, 2
    bpy.ops.wm.save_as_mainfile(filepath=str(path), check_existing=False)
    return {"floor": floor.name, "box": roof.name, "ball": ball.name, "volume": vol.name}


def hemisphere_dc_reference(points, lo, hi, n=4096):
    """SH DC of the upper-hemisphere visibility at floor ``points`` (normal +z) under the axis-aligned box
    ``lo..hi``: slab-method ray-box tests over ``n`` Fibonacci directions, Y00 * (open solid angle)."""
    i = np.arange(n) + 0.5
    z = 1.0 - i / n  # uniform in z on the upper hemisphere
    phi = np.pi * (1 + 5 ** 0.5) * i
    r = np.sqrt(1 - z * z)
    dirs = np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
    out = []
    for p in points:
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (np.asarray(lo) - p) / dirs, (np.asarray(hi) - p) / dirs
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (tmax >= np.maximum(tmin, 0.0))
        out.append((1.0 - hit.mean()) * 2 * np.pi / np.sqrt(4 * np.pi))
    return np.array(out)


def _dc_above_floor(x, y, d, half=2.0):
    """SH DC of the visibility at (x, y, d) above the floor square [-half, half]^2 at z = 0 (nothing else):
    Y00 * (4 pi - solid angle of the rectangle), F(u, v) = atan(u v / (d sqrt(u^2 + v^2 + d^2)))."""
    def f(u, v):
        return np.arctan(u * v / (d * np.sqrt(u * u + v * v + d * d)))
    x1, x2, y1, y2 = -half - x, half - x, -half - y, half - y
    omega = f(x2, y2) - f(x1, y2) - f(x2, y1) + f(x1, y1)
    return (4 * np.pi - omega) / np.sqrt(4 * np.pi)


def test_bake_all_then_render_preview(blank, tmp_path):
    require_gpu()
    from shlight_addon.blender import ops_spheres, prt_storage
    from shlight_addon.blender.volume_storage import grid_status, read_grid
    from shlight_addon.proxies.solid_sampling import sample_surface
    from shlight_addon.proxies.sphere_metrics import in_union
    blend = tmp_path / "tiny.blend"
    names = build_tiny_scene(blend)

    res = run_example(blend, "bake_all.py", "--order", 4, "--rays", 128, "--probe-rays", 64, "--spheres", 5)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "bake_all: done" in res.stdout and "saved" in res.stdout

    bpy.ops.wm.open_mainfile(filepath=str(blend))  # what the script saved
    floor, box = bpy.data.objects[names["floor"]], bpy.data.objects[names["box"]]
    from shlight_addon.blender.prt_refined import drawn_copy
    assert drawn_copy(box) is not None and drawn_copy(floor) is None   # the box's 1.13 m diagonals: refined
    for ob in (floor, box):
        ok, msg = prt_storage.bake_status(ob, 4)
        assert ok, (ob.name, msg)
        meta = prt_storage.read_meta(drawn_copy(ob) or ob.data)     # the mesh that is drawn holds the bake
        assert meta["order"] == 4 and meta["rays"] == 128 and meta["mode"] == "SCENE"
    vis = prt_storage.read_visibility(floor.data)
    assert vis.shape == (len(floor.data.vertices), 16)
    # floor vertices under and beside the box against an independent ray-traced hemisphere integral
    co = np.array([v.co[:] for v in floor.data.vertices])
    picks = [int(np.argmin(np.linalg.norm(co - p, axis=1))) for p in ((0.8, 0.0, 0), (0.4, 0.4, 0), (-1.6, -1.6, 0))]
    c = np.array(BOX_CENTRE)
    ref = hemisphere_dc_reference(co[picks], c - BOX_SIZE / 2, c + BOX_SIZE / 2)
    assert ref[0] < 0.75 * ref[2]  # the vertex under the box really is shadowed
    assert np.allclose(vis[picks, 0], ref, atol=0.12), (vis[picks, 0], ref)

    vol = bpy.data.objects[names["volume"]]
    grid = read_grid(vol)
    assert grid is not None and tuple(grid.resolution) == (4, 4, 3) and grid.order == 4
    assert grid_status(vol, 4)[0]
    # top layer (z = 2 m): open sphere minus the 4 x 4 m floor's solid angle (closed form; the box below
    # takes a little more); probe (i, j, k) sits at the box corner + (i, j, k) / (res - 1) * size
    coeffs = grid.coeffs.reshape(4, 4, 3, 16)
    xs = np.linspace(-2.0, 2.0, 4)
    top = np.array([[_dc_above_floor(x, y, 2.0) for y in xs] for x in xs])
    got = coeffs[:, :, 2, 0]
    assert grid.valid.reshape(4, 4, 3)[:, :, 2].all()
    assert np.all(got < top + 0.1), (got, top)
    assert abs(got.mean() - top.mean()) < 0.2, (got, top)
    assert np.all(coeffs[:, :, 0, 0] < 0.5 * top)  # probes on the floor see at most half the sphere

    ball = bpy.data.objects[names["ball"]]
    spheres = [o for o in bpy.data.objects if o.shlight.kind == "BLOCKER"]
    assert len(spheres) == 5 and all(s.shlight.proxy_source == ball.name and s.parent == ball for s in spheres)
    bs = ops_spheres.read_blockers(bpy.context.scene)
    from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
    arr = evaluated_mesh_arrays(ball, bpy.context.evaluated_depsgraph_get())
    pts, _ = sample_surface(arr.vertices, arr.triangles, 5000, np.random.default_rng(1))
    assert in_union(pts, bs.centers, bs.radii * 1.02).mean() > 0.98  # the spheres cover the ball

    res = run_example(blend, "render_preview.py", "--out", "//prev_####", "--start", 1, "--end", 2)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    frames = []
    for f in (1, 2):
        path = tmp_path / ("prev_%04d.png" % f)
        assert path.exists(), res.stdout[-2000:]
        img = bpy.data.images.load(str(path), check_existing=False)
        assert tuple(img.size) == (64, 36)
        px = np.empty(64 * 36 * 4, np.float32)
        img.pixels.foreach_get(px)
        bpy.data.images.remove(img)
        frames.append(px.reshape(36, 64, 4))
    for fr in frames:
        covered = fr[..., 3] > 0.99
        assert covered.mean() > 0.4  # the floor fills most of the view
        lum = fr[..., :3][covered].mean(axis=1)
        assert 0.02 < np.median(lum) < 0.98 and lum.std() > 0.01  # lit, not blown out, not flat
    assert np.abs(frames[0][..., :3] - frames[1][..., :3]).max() > 0.1  # the ball moved
    # --light-model SH renders frame 1 with the other distant-light model: same coverage, other shading
    res = run_example(blend, "render_preview.py", "--out", "//sh_####", "--start", 1, "--end", 1,
                      "--light-model", "SH")
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    img = bpy.data.images.load(str(tmp_path / "sh_0001.png"), check_existing=False)
    px = np.empty(64 * 36 * 4, np.float32)
    img.pixels.foreach_get(px)
    bpy.data.images.remove(img)
    sh = px.reshape(36, 64, 4)
    np.testing.assert_array_equal(sh[..., 3] > 0.99, frames[0][..., 3] > 0.99)
    assert np.abs(sh[..., :3] - frames[0][..., :3]).max() > 0.02


def test_render_preview_without_camera_fails_cleanly(blank, tmp_path):
    blend = tmp_path / "nocam.blend"
    build_tiny_scene(blend, with_camera=False)
    res = run_example(blend, "render_preview.py", "--out", "//x_####", "--start", 1, "--end", 1)
    assert res.returncode == 1
    assert "FAILED" in res.stdout and "no camera" in (res.stdout + res.stderr)
    assert not list(tmp_path.glob("x_*.png"))


def test_bake_all_reports_a_failed_step(blank, tmp_path):
    """A Dynamic object without faces: the sphere fit fails, the script says so and exits 1 (the rest is baked)."""
    blend = tmp_path / "bad.blend"
    names = build_tiny_scene(blend)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    empty_mesh = bpy.data.meshes.new("NoFaces")
    ob = bpy.data.objects.new("NoFaces", empty_mesh)
    bpy.context.scene.collection.objects.link(ob)
    ob.shlight.role = "DYNAMIC"
    bpy.ops.wm.save_mainfile()
    res = run_example(blend, "bake_all.py", "--rays", 32, "--probe-rays", 16, "--spheres", 3)
    assert res.returncode == 1, res.stdout[-2000:]
    assert "FAILED sphere proxies for NoFaces" in res.stdout
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    from shlight_addon.blender import prt_storage
    assert prt_storage.bake_status(bpy.data.objects[names["floor"]], 4)[0]  # the good steps were saved
