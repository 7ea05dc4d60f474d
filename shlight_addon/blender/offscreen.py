"""The offscreen render: ``render_offscreen`` draws a frame (``draw.draw_scene``) into a float offscreen and
reads it back; ``camera_matrices`` gives the scene camera's view and projection for an image size;
``prepare_resources`` makes the textures and shaders a draw needs before any framebuffer is bound."""
import gpu
import numpy as np

from ..errors import ShlightError
from ..small_linalg import inv4
from . import draw, gpu_cull, gpu_resources, gpu_skinning, shader_variants
from .scene_arrays import matrix_to_numpy


def camera_matrices(scene, depsgraph, width, height):
    """(view (4, 4), projection (4, 4)) numpy arrays of the scene camera for a width x height image."""
    cam = scene.camera
    if cam is None:
        raise ShlightError("the scene has no camera")
    cam_eval = cam.evaluated_get(depsgraph)
    view = inv4(matrix_to_numpy(cam_eval.matrix_world))
    proj = matrix_to_numpy(cam_eval.calc_matrix_camera(depsgraph, x=int(width), y=int(height)))
    return view, proj


def prepare_resources(depsgraph, settings=None):
    """Create (cache) the GPU textures and shaders a draw of this scene needs, before a framebuffer is bound.

    Creating textures while an offscreen is bound has been seen to leave the following draws outside it
    (llvmpipe, after a Cycles render in the same session): nothing drawn, depth all 1.
    """
    scene = depsgraph.scene
    settings = settings or draw.DrawSettings.from_scene(scene)
    order = int(settings.order)
    gpu_resources.white()
    if settings.skin_on_gpu:
        gpu_skinning.prepare(depsgraph)          # skinned receivers' textures
    if settings.display_mode == "PLAIN":
        return
    vols = gpu_resources.volume_textures(gpu_resources.scene_volume_grids(scene, order, draw.DrawReport()), order)
    sph = draw.scene_spheres(scene)
    blockers = len(sph) > 0
    table_ubo = draw.blocker_table(order, sph.opacity, settings.table_ubo)[2] if blockers else None
    for unit_vs in (False, True):        # receivers with and without static visibility
        shader_variants.get_shader(order, settings.exp_method, settings.display_mode, blockers, vols is not None,
                                   caps=settings.light_model == "CAPS", table_ubo=table_ubo is not None,
                                   unit_vs=unit_vs)
        shader_variants.get_shader(order, settings.exp_method, settings.display_mode, False, depth_only=True,
                                   unit_vs=unit_vs)


def render_offscreen(depsgraph, view_matrix, projection_matrix, width, height, settings=None,
                     background=(0.0, 0.0, 0.0, 0.0), after=None):
    """Render into a float offscreen: returns ``(rgba (H, W, 4) float32 bottom-up, depth (H, W), report)``
    (``settings.culling``: default 'NONE', every sphere at every pixel). ``after(view_matrix,
    projection_matrix)``, when given, draws into the same offscreen after the receivers, before the read-back
    (the render engine's world background)."""
    off = gpu.types.GPUOffScreen(int(width), int(height), format="RGBA32F")
    prepare_resources(depsgraph, settings)
    try:
        for _attempt in range(2):
            with off.bind():
                fb = gpu.state.active_framebuffer_get()
                fb.clear(color=background, depth=1.0)
                report = draw.draw_scene(depsgraph, view_matrix, projection_matrix, settings)
                if after is not None:
                    after(view_matrix, projection_matrix)
                # np.array(Buffer) mis-strides multi-dimensional buffers in 5.0.1, and to_list() takes ~1 s at
                # 960 x 540: read into flat (1-D) buffers, which convert directly (~30 ms)
                n = int(width) * int(height)
                color_buf, depth_buf = gpu.types.Buffer("FLOAT", n * 4), gpu.types.Buffer("FLOAT", n)
                fb.read_color(0, 0, int(width), int(height), 4, 0, "FLOAT", data=color_buf)
                fb.read_depth(0, 0, int(width), int(height), data=depth_buf)
                rgba, depth = np.array(color_buf, np.float32), np.array(depth_buf, np.float32)
            # Seen on llvmpipe after a Cycles render in the same session: the first draw of a freshly built
            # shader variant can be lost (nothing drawn, depth all 1.0). Draw once more in that case; a view
            # that really shows no receiver costs one extra (empty) pass.
            if report.objects == 0 or depth.min() < 1.0:
                break
    finally:
        off.free()
        gpu_cull.forget(width, height)
    return rgba.reshape(int(height), int(width), 4), depth.reshape(int(height), int(width)), report
