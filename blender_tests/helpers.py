"""Shared test helpers: asset paths, GPU initialisation, small scene builders, selection, the demo module."""
import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# SHLIGHT_SHARED_ASSETS overrides the location (a clone that does not sit beside the shared folder);
# otherwise ../shared/assets beside the checkout
SHARED_ASSETS = os.environ.get("SHLIGHT_SHARED_ASSETS") or os.path.normpath(
    os.path.join(ROOT, "..", "shared", "assets"))
REPO_ASSETS = os.path.join(ROOT, "assets")
EXAMPLES = os.path.join(ROOT, "docs", "examples")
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


def fragment_pass_info():
    """A ``GPUShaderCreateInfo`` for one full-screen fragment pass: vertex input ``pos`` (VEC2), output
    ``fragColor`` (VEC4) and the vertex shader; the caller adds its resources and fragment source."""
    import gpu
    info = gpu.types.GPUShaderCreateInfo()
    info.vertex_in(0, "VEC2", "pos")
    info.fragment_out(0, "VEC4", "fragColor")
    info.vertex_source("void main() { gl_Position = vec4(pos, 0.0, 1.0); }")
    return info


def run_fragment_pass(shader, width, height, bind=None):
    """Draw ``shader`` over a ``width x height`` RGBA32F offscreen (``bind(shader)`` after ``shader.bind()``
    sets its resources) and return the pixels, ``(height, width, 4)`` float64. Depth test and blending are off
    for the pass: it must not depend on the state an earlier draw left (4.2 leaves depth testing on after its
    first background render, and the offscreen's depth is not cleared here)."""
    import gpu
    from gpu_extras.batch import batch_for_shader
    batch = batch_for_shader(shader, "TRIS", {"pos": [(-1, -1), (3, -1), (-1, 3)]})   # covers the screen
    off = gpu.types.GPUOffScreen(width, height, format="RGBA32F")
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0, 0, 0, 0))
            gpu.state.depth_test_set("NONE")
            gpu.state.blend_set("NONE")
            shader.bind()
            if bind is not None:
                bind(shader)
            batch.draw(shader)
            buf = fb.read_color(0, 0, width, height, 4, 0, "FLOAT")
            # a multi-dimensional Buffer exports reversed strides to numpy (bpy 5.0.1): flatten it first
            buf.dimensions = width * height * 4
            return np.array(buf, dtype=np.float64).reshape(height, width, 4)
    finally:
        off.free()


def make_mesh_object(name, vertices, faces, collection=None):
    """A mesh object from numpy arrays (object space = world space), linked to the scene collection."""
    import bpy
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(np.asarray(vertices, float).tolist(), [], np.asarray(faces, int).tolist())
    mesh.update()
    obj = bpy.data.objects.new(name, mesh)
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


def select_only(objects, active=None):
    """Select exactly ``objects`` in the view layer; ``active`` (default: the first of them, none when empty)
    becomes the active object."""
    import bpy
    objects = list(objects)
    for ob in bpy.context.view_layer.objects:
        ob.select_set(False)
    for ob in objects:
        ob.select_set(True)
    bpy.context.view_layer.objects.active = active if active is not None else (objects[0] if objects else None)


def demo_module():
    """``docs/examples/demo_scene`` (the demo scene builder), imported from this repository."""
    if EXAMPLES not in sys.path:
        sys.path.insert(0, EXAMPLES)
    import demo_scene
    return demo_scene
