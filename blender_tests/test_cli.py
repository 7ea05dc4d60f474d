"""``blender -c shlight <command>`` (shlight_addon/blender/cli.py), run as Blender runs it.

The bpy wheel has no ``blender`` executable, so each run is a fresh bpy process that registers the add-on
and calls the function the add-on registered with ``bpy.utils.register_cli_command``, with an argument
list, exiting with its return value (what ``blender -c shlight ARGS`` does). The scene is the tiny one of
test_examples.py: a Static floor under a Static box, a moving Dynamic ball, an SH volume, a camera, a sun.
"""
import os
import subprocess
import sys

import bpy
import numpy as np

from helpers import ROOT, require_gpu
from test_examples import BOX_CENTRE, BOX_SIZE, build_tiny_scene, hemisphere_dc_reference

# the command registered by the add-on, looked up the way Blender does: by the id "shlight"
RUNNER = """
import sys
import bpy
sys.path.insert(0, {root!r})
commands = {{}}
real = bpy.utils.register_cli_command
def spy(cli_id, execute):
    commands[cli_id] = execute
    return real(cli_id, execute)
bpy.utils.register_cli_command = spy
import shlight_addon
shlight_addon.register()
bpy.utils.register_cli_command = real
from shlight_addon.blender import compat
compat.end_process(commands["shlight"](sys.argv[1:]))  # as Blender ends a -c command: with its status
"""


def blender_c_shlight(*args, timeout=300):
    """``blender -c shlight ARGS`` in a fresh bpy process; returns the CompletedProcess."""
    cmd = [sys.executable, "-c", RUNNER.format(root=ROOT)] + [str(a) for a in args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def _png(path):
    """``(H, W, 4)`` floats of a PNG, bottom row first (Blender's image loader)."""
    img = bpy.data.images.load(str(path), check_existing=False)
    w, h = img.size
    px = np.array(img.pixels[:], np.float32).reshape(h, w, 4)
    bpy.data.images.remove(img)
    return px


def test_help_of_every_command():
    res = blender_c_shlight("--help")
    assert res.returncode == 0, res.stderr
    assert "usage: blender -c shlight" in res.stdout
    for command in ("bake", "volumes", "fit", "render", "all"):
        assert command in res.stdout
    # one process per --help is slow; the per-command help is argparse's, reached the same way
    from shlight_addon.blender import cli
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert sorted(sub.choices) == sorted(cli.COMMANDS)
    res = blender_c_shlight("all", "--help")
    assert res.returncode == 0, res.stderr
    for flag in ("--order", "--rays", "--probe-rays", "--spheres", "--out", "--start", "--end", "--no-save",
                 "--per-vertex"):
        assert flag in res.stdout, flag


def test_bad_arguments_and_missing_file_exit_non_zero(tmp_path):
    res = blender_c_shlight("bake")  # no file
    assert res.returncode == 2
    assert "FILE.blend" in res.stderr
    missing = tmp_path / "nope.blend"
    res = blender_c_shlight("bake", missing)
    assert res.returncode == 1
    assert "no such file: %s" % missing in res.stdout


def test_all_bakes_saves_and_renders(blank, tmp_path):
    require_gpu()
    from shlight_addon.blender import prt_storage
    from shlight_addon.blender.volume_storage import grid_status
    blend = tmp_path / "tiny.blend"
    names = build_tiny_scene(blend)
    res = blender_c_shlight("all", blend, "--order", 4, "--rays", 128, "--probe-rays", 64, "--spheres", 5,
                            "--out", "//cli_####", "--start", 1, "--end", 2)
    out = res.stdout + res.stderr
    assert res.returncode == 0, out[-4000:]
    # progress lines of every step, in order, and the save before the render
    lines = res.stdout.splitlines()
    order = [next(i for i, line in enumerate(lines) if line.startswith(prefix)) for prefix in
             ("shlight: bake: PRT visibility of 2 Static", "shlight: volumes: 1 SH volume", "shlight: fit: 5 spheres",
              "shlight: saved %s" % blend, "shlight: render: frames 1 to 2", "shlight: all: done")]
    assert order == sorted(order), lines
    assert any(line.startswith("shlight: ") and "100%" in line for line in lines), lines

    bpy.ops.wm.open_mainfile(filepath=str(blend))  # what the command saved
    from shlight_addon.blender import prt_refined
    floor, box = bpy.data.objects[names["floor"]], bpy.data.objects[names["box"]]
    # baked as the panel bakes (the file's Refine Large Faces, on by default): the 0.8 m box's face diagonals
    # (1.13 m) are over Max Edge 1 m, so it is drawn from a refined copy; the floor's 0.4 m grid stays per vertex
    copy = prt_refined.drawn_copy(box)
    assert copy is not None and prt_refined.drawn_copy(floor) is None
    for obj, holder in ((floor, floor.data), (box, copy)):
        ok, msg = prt_storage.bake_status(obj, 4)
        assert ok, (obj.name, msg)
        assert prt_storage.read_meta(holder)["rays"] == 128
    # the copy's vertices inside the box's open top face see the whole sky on their upper side: DC sqrt(pi)
    front, back, axes = prt_storage.read_two_sided(copy, 4)
    co = np.array([v.co[:] for v in copy.vertices])
    half, c = BOX_SIZE / 2, np.array(BOX_CENTRE)
    top = (np.abs(co[:, 2] - c[2] - half) < 1e-4) & (np.abs(co[:, :2] - c[:2]).max(axis=1) < 0.8 * half)
    assert top.sum() >= 1, top.sum()             # (the centre: the split of the face diagonal)
    upper = np.where(axes[top, 2] > 0, front[top, 0], back[top, 0])
    np.testing.assert_allclose(upper, np.sqrt(np.pi), atol=0.05)
    # the floor's visibility under and away from the box against ray-traced hemisphere integrals
    vis = prt_storage.read_visibility(floor.data)
    co = np.array([v.co[:] for v in floor.data.vertices])
    picks = [int(np.argmin(np.linalg.norm(co - p, axis=1))) for p in ((0.8, 0.0, 0), (-1.6, -1.6, 0))]
    ref = hemisphere_dc_reference(co[picks], c - BOX_SIZE / 2, c + BOX_SIZE / 2)
    assert np.allclose(vis[picks, 0], ref, atol=0.12), (vis[picks, 0], ref)
    assert grid_status(bpy.data.objects[names["volume"]], 4)[0]
    spheres = [o for o in bpy.data.objects if o.shlight.kind == "BLOCKER"]
    assert len(spheres) == 5 and all(s.parent == bpy.data.objects[names["ball"]] for s in spheres)

    frames = [_png(tmp_path / ("cli_%04d.png" % f)) for f in (1, 2)]
    for fr in frames:
        assert fr.shape == (36, 64, 4)
        covered = fr[..., 3] > 0.99
        assert covered.mean() > 0.4
        lum = fr[..., :3][covered].mean(axis=1)
        assert 0.02 < np.median(lum) < 0.98 and lum.std() > 0.01
    assert np.abs(frames[0][..., :3] - frames[1][..., :3]).max() > 0.1  # the ball moved between the frames


def test_no_camera_fails_with_the_reason_and_changes_nothing(blank, tmp_path):
    blend = tmp_path / "nocam.blend"
    build_tiny_scene(blend, with_camera=False)
    before = blend.read_bytes()
    for command in ("render", "all"):
        res = blender_c_shlight(command, blend, "--out", "//nocam_####")
        assert res.returncode == 1, (command, res.stdout[-3000:], res.stderr[-3000:])
        assert "shlight: error: the scene 'Scene' has no camera to render from" in res.stdout, res.stdout
        assert "bake:" not in res.stdout  # `all` checks before it bakes
    assert blend.read_bytes() == before  # not saved
    assert not any(p.name.startswith("nocam_") for p in tmp_path.iterdir())


def test_failed_step_exits_non_zero_and_does_not_save(blank, tmp_path):
    # a volume whose box has no size cannot be baked: the operator's own message, status 1, file untouched
    blend = tmp_path / "flat.blend"
    names = build_tiny_scene(blend)
    bpy.data.objects[names["volume"]].scale = (2.0, 0.0, 1.0)
    bpy.ops.wm.save_mainfile()
    before = blend.read_bytes()
    res = blender_c_shlight("volumes", blend, "--rays", 16)
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-3000:]
    assert "shlight: error: volumes: 1 SH volume(s) failed: %s: " % names["volume"] in res.stdout, res.stdout
    assert "nothing was saved" in res.stdout
    assert blend.read_bytes() == before


def test_register_cli_command_is_undone_by_unregister(monkeypatch):
    import shlight_addon
    from shlight_addon.blender import cli
    calls = []
    monkeypatch.setattr(bpy.utils, "register_cli_command", lambda i, f: calls.append(("+", i, f)) or "h")
    monkeypatch.setattr(bpy.utils, "unregister_cli_command", lambda h: calls.append(("-", h)))
    old = cli._handle
    cli._handle = None
    try:
        shlight_addon.register()
        shlight_addon.register()  # idempotent: the first registration is dropped
        shlight_addon.unregister()
    finally:
        cli._handle = old
        monkeypatch.undo()
        shlight_addon.register()
    assert calls == [("+", "shlight", cli.cli_main), ("-", "h"), ("+", "shlight", cli.cli_main), ("-", "h")]


def test_fit_save_as_into_a_missing_folder_fails_and_keeps_the_file(blank, tmp_path):
    blend = tmp_path / "fit.blend"
    build_tiny_scene(blend)
    before = blend.read_bytes()
    target = tmp_path / "no_such_folder" / "out.blend"
    res = blender_c_shlight("fit", blend, "--spheres", 3, "--save-as", target)
    assert res.returncode == 1, res.stdout[-3000:] + res.stderr[-3000:]
    assert "shlight: fit: 3 spheres for Ball (1/1)" in res.stdout  # the fit itself ran
    assert "shlight: error: cannot save %s" % target in res.stdout, res.stdout
    assert not target.exists() and blend.read_bytes() == before
