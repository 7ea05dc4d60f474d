"""The draw callback's drawing code (viewport.draw_frame) offscreen over a played walk (GPU)."""
import bpy
import numpy as np

from helpers import require_gpu
from shlight_addon.blender import viewport
from test_viewport_handler import _walker_scene

W = H = 96


def _render(scene, view, proj, cull):
    import gpu
    off = gpu.types.GPUOffScreen(W, H, format="RGBA32F")
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0, 0, 0, 0), depth=1.0)
            plan = viewport.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj, cull)
            rgba = np.array(fb.read_color(0, 0, W, H, 4, 0, "FLOAT").to_list(), dtype=np.float32)
    finally:
        off.free()
    return rgba.reshape(H, W, 4), plan


def _top_camera():
    """Orthographic top view of the 6 m floor: world (x, y) -> pixel column/row linearly."""
    view = np.eye(4)
    view[2, 3] = -10.0                     # camera at z = 10 looking down -Z
    proj = np.diag([1 / 3.0, 1 / 3.0, -2.0 / 19.9, 1.0])
    proj[2, 3] = -(20.0 + 0.1) / 19.9
    return view, proj


def test_shadow_follows_the_walker_and_culling_keeps_the_image(blank):
    require_gpu()
    floor, body, carrier = _walker_scene()
    scene = bpy.context.scene
    view, proj = _top_camera()
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    shadow_x, walker_x, frames = [], [], []
    for frame in (1, 13, 25):
        scene.frame_set(frame)
        culled, plan = _render(scene, view, proj, True)
        full, _ = _render(scene, view, proj, False)
        for b in blockers:
            b.shlight.blocker_enabled = False
        open_sky, _ = _render(scene, view, proj, True)
        for b in blockers:
            b.shlight.blocker_enabled = True
        covered = open_sky[..., 3] > 0.5
        assert covered.mean() > 0.5
        unocc = open_sky[..., 1]
        assert np.max(np.abs(culled[..., 1] - full[..., 1])[covered] / unocc[covered]) < 0.01
        assert plan.mean_spheres_per_triangle() < len(plan.spheres)     # it culls
        dark = np.where(covered, 1.0 - culled[..., 1] / np.maximum(unocc, 1e-6), 0.0)
        w = np.where(dark > 0.5 * dark.max(), dark, 0.0)
        cols = (np.arange(W) + 0.5) / W * 6.0 - 3.0                      # pixel centre -> world x
        shadow_x.append(float((w.sum(axis=0) * cols).sum() / w.sum()))
        walker_x.append(float(plan.spheres.centers[:, 0].mean()))
        frames.append(culled[..., 1].copy())
    assert np.abs(frames[0] - frames[-1]).max() > 0.05                 # the image changes
    assert shadow_x[-1] - shadow_x[0] > 2.0, shadow_x
    np.testing.assert_allclose(shadow_x, walker_x, atol=0.4)
