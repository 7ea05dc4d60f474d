"""Output-path errors of ``bpy.ops.shlight.render_preview`` (issue 18, trap 3), through the real operator.

Each bad path gives one clear error line (in background mode an operator's error report is raised as
``RuntimeError`` with exactly that text: no Python traceback in it), writes nothing anywhere (the file tree
under the test folder is the same before and after) and leaves the scene's output settings as they were.
"No permission" is made real for root too: an immutable folder (``chattr +i``: even root gets EPERM) and a
read-only bind mount (EROFS); each is skipped, with its reason, where the system does not allow it.
"""
import os
import subprocess

import bpy
import pytest

from helpers import make_mesh_object, require_gpu


def _scene(scene):
    make_mesh_object("Floor", [(-1, -1, 0), (1, -1, 0), (1, 1, 0), (-1, 1, 0)], [(0, 1, 2, 3)])
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (0, 0, 3)
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 16, 12, 100
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.filepath = "//user_output_"


def _tree(root):
    return sorted(os.path.relpath(os.path.join(d, n), root) for d, ds, fs in os.walk(root) for n in ds + fs)


def _expect_error(scene, root, filepath, match):
    before = _tree(root)
    settings = (scene.render.engine, scene.render.filepath, scene.frame_start, scene.frame_end)
    with pytest.raises(RuntimeError) as err:
        bpy.ops.shlight.render_preview(filepath=filepath, frame_start=1, frame_end=2, file_format="PNG")
    msg = str(err.value).strip()
    assert match in msg, msg
    assert "Traceback" not in msg and "File \"" not in msg and msg.count("\n") == 0, msg
    assert _tree(root) == before                      # nothing written, not even a folder
    assert (scene.render.engine, scene.render.filepath, scene.frame_start, scene.frame_end) == settings
    return msg


def test_path_under_a_file(blank, tmp_path):
    require_gpu()
    _scene(blank)
    (tmp_path / "notes.txt").write_text("a file, not a folder")
    msg = _expect_error(blank, tmp_path, str(tmp_path / "notes.txt" / "renders" / "f_#"), "is a file")
    assert str(tmp_path / "notes.txt") in msg


def test_frame_path_is_a_folder(blank, tmp_path):
    require_gpu()
    _scene(blank)
    (tmp_path / "f_1.png").mkdir()                    # where frame 1 would be written
    _expect_error(blank, tmp_path, str(tmp_path / "f_#"), "is a folder")


def _immutable(path):
    if os.geteuid() != 0:
        os.chmod(path, 0o555)
        return lambda: os.chmod(path, 0o755)
    res = subprocess.run(["chattr", "+i", str(path)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip("chattr +i is not possible here (%s): cannot make a folder unwritable for root"
                    % res.stderr.strip())
    return lambda: subprocess.run(["chattr", "-i", str(path)], check=True)


def test_folder_without_permission(blank, tmp_path):
    require_gpu()
    _scene(blank)
    locked = tmp_path / "locked"
    locked.mkdir()
    undo = _immutable(locked)
    try:
        _expect_error(blank, tmp_path, str(locked / "f_#"), "cannot write into")
        # a folder to be created below the locked one: the same message, no folder made
        _expect_error(blank, tmp_path, str(locked / "new" / "deeper" / "f_#"), "cannot write into")
    finally:
        undo()


def test_read_only_mount(blank, tmp_path):
    require_gpu()
    _scene(blank)
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0:
        pytest.skip("a read-only bind mount needs root")
    mounted = subprocess.run(["mount", "--bind", str(ro), str(ro)], capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip("bind mounts are not allowed here: %s" % mounted.stderr.strip())
    try:
        res = subprocess.run(["mount", "-o", "remount,bind,ro", str(ro)], capture_output=True, text=True)
        if res.returncode != 0:
            pytest.skip("cannot remount read-only: %s" % res.stderr.strip())
        msg = _expect_error(blank, tmp_path, str(ro / "f_#"), "cannot write into")
        assert "Read-only file system" in msg
    finally:
        subprocess.run(["umount", str(ro)], check=True)


def test_good_path_after_errors_writes_every_frame(blank, tmp_path):
    """The same operator with a writable path: Blender's frame paths, every frame, settings put back."""
    require_gpu()
    _scene(blank)
    assert bpy.ops.shlight.render_preview(filepath=str(tmp_path / "new" / "f_##"), frame_start=3, frame_end=4,
                                          file_format="PNG") == {"FINISHED"}
    assert sorted(os.listdir(tmp_path / "new")) == ["f_03.png", "f_04.png"]
    assert blank.render.engine == "BLENDER_WORKBENCH" and blank.render.filepath == "//user_output_"


def test_one_frame_without_hash_is_written_to_that_file(blank, tmp_path):
    require_gpu()
    _scene(blank)
    assert bpy.ops.shlight.render_preview(filepath=str(tmp_path / "walk_07.png"), frame_start=7, frame_end=7,
                                          file_format="PNG") == {"FINISHED"}
    assert os.listdir(tmp_path) == ["walk_07.png"]
    assert bpy.ops.shlight.render_preview(filepath=str(tmp_path / "still"), frame_start=2, frame_end=2,
                                          file_format="OPEN_EXR") == {"FINISHED"}
    assert sorted(os.listdir(tmp_path)) == ["still.exr", "walk_07.png"]
    assert blank.frame_current == 1
