"""Shared test helpers: asset paths, GPU initialisation, small scene builders."""
import os

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# SHLIGHT_SHARED_ASSETS overrides the location (a clone that does not sit beside the shared folder);
# otherwise ../shared/assets beside the checkout
SHARED_ASSETS = os.environ.get("SHLIGHT_SHARED_ASSETS") or os.path.normpath(
    os.path.join(ROOT, "..", "shared", "assets"))
REPO_ASSETS = os.path.join(ROOT, "assets")
# shared assets that are also bundled in assets/ (byte-identical copies): used when the shared folder is absent
_BUNDLED_COPIES = {("characters", "CesiumMan_single_action.glb"): ("CesiumMan_single_action.glb",),
                   ("scenes", "holodeck"): ("holodeck",)}

_gpu_state = None  # None = not tried, True = ok, str = failure reason


def shared_asset(*parts):
    """Path of a file under ``../shared/assets`` (fails under CI, skips elsewhere, if it is missing)."""
    path = os.path.join(SHARED_ASSETS, *parts)
    for prefix, bundled in _BUNDLED_COPIES.items():
        if not os.path.exists(path) and tuple(parts[:len(prefix)]) == prefix:
            copy = os.path.join(REPO_ASSETS, *(bundled + tuple(parts[len(prefix):])))
            path = copy if os.path.exists(copy) else path
    if not os.path.exists(path):
        msg = "shared asset missing: %s (set SHLIGHT_SHARED_ASSETS to the shared assets folder)" % path
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def repo_asset(*parts):
    return os.path.join(REPO_ASSETS, *parts)


def _init_gpu():
    import bpy
    import gpu
    scene = bpy.data.scenes.new("shlight_gpu_init")
    cam_data = bpy.data.cameras.new("shlight_gpu_init")
    cam = bpy.data.objects.new("shlight_gpu_init", cam_data)
    scene.collection.objects.link(cam)
    scene.camera = cam
    try:
        scene.render.engine = "BLENDER_WORKBENCH"
        scene.render.resolution_x = scene.render.resolution_y = 4
        window_scene = bpy.context.window.scene if bpy.context.window else None
        if bpy.context.window:
            bpy.context.window.scene = scene
        bpy.ops.render.render(write_still=False, scene=scene.name)
        if window_scene is not None:
            bpy.context.window.scene = window_scene
        gpu.platform.backend_type_get()
        off = gpu.types.GPUOffScreen(4, 4)
        off.free()
    finally:
        bpy.data.scenes.remove(scene)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)


def require_gpu():
    """Initialise Blender's GPU module in background mode once; skip (or fail under CI) if impossible."""
    global _gpu_state
    if _gpu_state is None:
        try:
            _init_gpu()
            _gpu_state = True
        except Exception as exc:  # no EGL, no Mesa
            _gpu_state = "%s: %s" % (type(exc).__name__, exc)
    if _gpu_state is not True:
        msg = ("no GPU could be initialised in background mode (%s). Install Mesa EGL: "
               "apt-get install libegl1 libgl1-mesa-dri" % _gpu_state)
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)


def make_mesh_object(name, vertices, faces, collection=None):
    """A mesh object from numpy arrays (object space = world space), linked to the scene collection."""
    import bpy
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(vertices, float).tolist(), [], np.asarray(faces, int).tolist())
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj
