"""The screen-space resolve (draw._resolve_gbuffer, draw._ResolveShade): receivers without PRT or volume drawn from a frame plan are
shaded once per pixel from a G-buffer instead of once per covered pixel block of each triangle.

It is an exact reorganisation of the forward pass (the same fragment code on the same position, normal and
albedo), so the reference is the forward pass of the same plan (which test_shading_gpu holds to the CPU
reference; that test also goes through the resolve): the same frame to float precision, for both light
models and the visibility display, a two-sided floor seen from above and below, textured skinned walkers, a
mirrored receiver, and a receiver that must stay forward (a volume sampler) next to them. Depth already in
the target (Blender's own scene in the live viewport) hides what is behind it, as in the forward pass. The
group rectangles hold every pixel of their clusters (checked against the projected vertices)."""
import bpy
import gpu
import numpy as np
import pytest
from mathutils import Matrix

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import compat, draw, viewport
from test_viewport_culling import grid_floor
from test_draw_facing import _camera as facing_camera
from test_viewport_handler import add_walker

SIZE = 160


def _camera(eye, target=(0.0, 0.0, 0.6)):
    return facing_camera(eye, target)


def _scene(light_model):
    scene = bpy.context.scene
    add_walker(scene, -0.8, 0.0, "_a")
    add_walker(scene, 0.9, 0.6, "_b")
    v, t = grid_floor(24, 3.0)
    floor = make_mesh_object("Floor", v, t)               # two-sided (no Backface Culling)
    floor.shlight.role = "STATIC"
    bpy.ops.mesh.primitive_uv_sphere_add(segments=16, ring_count=8, radius=0.35, location=(0.2, -1.2, 0.5))
    ball = bpy.context.active_object
    ball.scale = (-1.0, 1.0, 1.0)                          # mirrored receiver
    ball.shlight.role = "DYNAMIC"
    sun = bpy.data.lights.new("Sun", "SUN")
    sun.energy, sun.angle = 3.0, np.radians(20.0)
    sun_ob = bpy.data.objects.new("Sun", sun)
    sun_ob.rotation_euler = (0.4, 0.3, 0.0)
    scene.collection.objects.link(sun_ob)
    scene.world = compat.new_world("World")  # Blender's default background on every version: 0.05 grey
    scene.shlight.order = 4
    scene.shlight.light_model = light_model
    scene.frame_set(7)
    return scene


def _frame(scene, view, proj, resolve, depth_quad=None, blend="NONE"):
    """The plan's frame drawn with (or without) the resolve into a float offscreen: (rgba, report)."""
    dg = bpy.context.evaluated_depsgraph_get()
    plan = viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj)
    off = gpu.types.GPUOffScreen(SIZE, SIZE, format="RGBA32F")
    old = draw.SCREEN_RESOLVE
    draw.SCREEN_RESOLVE = resolve
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
            if depth_quad is not None:
                _depth_only_quad(*depth_quad)
            gpu.state.blend_set(blend)           # whatever the viewport left: the draw must not blend
            settings = draw.DrawSettings.from_scene(scene)
            settings.culling = "NONE"                  # (the frame plan's lists)
            report = draw.draw_scene(dg, view, proj, settings, sphere_lists=plan)
            assert gpu.state.blend_get() == blend
            gpu.state.blend_set("NONE")
            rgba = np.array(fb.read_color(0, 0, SIZE, SIZE, 4, 0, "FLOAT").to_list(), np.float32)
    finally:
        draw.SCREEN_RESOLVE = old
        off.free()
    return rgba, report


def _depth_only_quad(x1, ndc_z):
    """Depth (no colour) of a screen-aligned rectangle from NDC x = -1 to ``x1`` at NDC depth ``ndc_z``: what
    Blender's own scene leaves in the viewport's depth before the draw handler runs."""
    from gpu_extras.batch import batch_for_shader
    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    pts = [(-1.0, -1.0, ndc_z), (x1, -1.0, ndc_z), (x1, 1.0, ndc_z), (-1.0, 1.0, ndc_z)]
    batch = batch_for_shader(shader, "TRIS", {"pos": pts}, indices=[(0, 1, 2), (0, 2, 3)])
    with gpu.matrix.push_pop(), gpu.matrix.push_pop_projection():
        gpu.matrix.load_identity()
        gpu.matrix.load_projection_matrix(Matrix.Identity(4))
        gpu.state.depth_test_set("ALWAYS")
        gpu.state.depth_mask_set(True)
        gpu.state.color_mask_set(False, False, False, False)
        shader.bind()
        shader.uniform_float("color", (1.0, 0.0, 0.0, 1.0))
        batch.draw(shader)
        gpu.state.color_mask_set(True, True, True, True)
        gpu.state.depth_mask_set(False)
        gpu.state.depth_test_set("NONE")


@pytest.mark.parametrize("light_model,display,eye", [
    ("CAPS", "SHADED", (2.5, -6.5, 4.0)),
    ("SH", "SHADED", (2.5, -6.5, 4.0)),
    ("CAPS", "VISIBILITY", (2.5, -6.5, 4.0)),
    ("CAPS", "SHADED", (1.5, -6.0, -2.5)),          # the two-sided floor from below: flipped normals
])
def test_resolve_gives_the_forward_frame(blank, light_model, display, eye):
    require_gpu()
    scene = _scene(light_model)
    scene.shlight.display_mode = display
    view, proj = _camera(eye)
    forward, rep_f = _frame(scene, view, proj, False)
    resolved, rep_r = _frame(scene, view, proj, True, blend="ALPHA")
    receivers = rep_f.objects
    assert rep_f.resolved == 0 and rep_r.resolved == receivers == 4      # floor, two walkers, ball
    covered = forward[..., 3] > 0.5
    assert covered.mean() > 0.3 and np.array_equal(covered, resolved[..., 3] > 0.5)
    peak = forward[..., :3].max()
    assert peak > 0.0
    diff = np.abs(resolved[..., :3] - forward[..., :3]).max()
    assert diff <= 1e-5 * peak, diff / peak


def test_resolve_leaves_forward_receivers_and_hides_behind_existing_depth(blank):
    """A receiver with a PRT bake stays in the forward pass next to the resolved ones, and depth already in the
    target (nearer than every receiver on the left third) hides them there in both passes."""
    require_gpu()
    scene = _scene("CAPS")
    ball = next(o for o in scene.objects if o.type == "MESH" and o.name.startswith("Sphere"))
    ball.shlight.role = "STATIC"
    for o in scene.objects:
        o.select_set(o is ball)
    bpy.context.view_layer.objects.active = ball
    assert bpy.ops.shlight.bake_visibility(order=4, rays=64, mode="SCENE") == {"FINISHED"}
    view, proj = _camera((2.5, -6.5, 4.0))
    near = (-0.33, -0.999)
    forward, rep_f = _frame(scene, view, proj, False, near)
    resolved, rep_r = _frame(scene, view, proj, True, near)
    assert rep_r.objects == 4 and rep_r.resolved == 3        # the baked ball is drawn forward
    cols = int(round((near[0] + 1.0) / 2.0 * SIZE))
    assert np.all(resolved[:, :cols - 1, 3] == 0.0) and np.all(forward[:, :cols - 1, 3] == 0.0)
    assert (resolved[:, cols + 1:, 3] > 0.5).mean() > 0.3
    peak = forward[..., :3].max()
    assert np.abs(resolved - forward)[..., :3].max() <= 1e-5 * peak


def test_cluster_rects_hold_the_projected_vertices():
    """Every vertex of a ball projects inside the ball's rectangle; balls reaching the eye plane get the
    whole screen (checked against perspective projection of points sampled in the balls)."""
    rng = np.random.default_rng(3)
    view, proj = _camera((1.0, -4.0, 2.0), (0.0, 0.0, 0.0))
    vp = proj @ view
    centres = rng.uniform(-3.0, 3.0, (200, 3))
    radii = rng.uniform(0.01, 1.5, 200)
    rects = draw.cluster_rects(centres, radii, vp)
    d = rng.normal(size=(200, 64, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    pts = centres[:, None] + radii[:, None, None] * d * rng.uniform(0, 1, (200, 64, 1)) ** (1 / 3)
    clip = np.einsum("cpk,jk->cpj", pts, vp[:, :3]) + vp[:, 3]
    front = clip[..., 3] > 1e-6
    ndc = clip[..., :2] / np.where(front, clip[..., 3], 1.0)[..., None]
    onscreen = front & np.all(np.abs(ndc) <= 1.0, axis=2)
    inside = ((ndc[..., 0] >= rects[:, None, 0] - 1e-9) & (ndc[..., 0] <= rects[:, None, 2] + 1e-9)
              & (ndc[..., 1] >= rects[:, None, 1] - 1e-9) & (ndc[..., 1] <= rects[:, None, 3] + 1e-9))
    assert np.all(inside[onscreen])
    eye = np.linalg.inv(view)[:3, 3]
    reach = np.linalg.norm(centres - eye, axis=1) <= radii * np.sqrt(3.0)     # box may reach the eye
    assert np.all(rects[reach] == [-1.0, -1.0, 1.0, 1.0])
    small = ~reach & np.all(front, axis=1)
    assert np.mean((rects[small, 2] - rects[small, 0]) < 1.0) > 0.5            # and they are not all full


def test_a_resolve_shader_that_fails_to_build_falls_back_to_the_forward_pass(blank, monkeypatch):
    """If a screen-space resolve shader does not compile (a driver's GLSL quirk), the frame is drawn triangle by
    triangle instead, the same image, with a warning in the report; nothing else is lost."""
    require_gpu()
    from shlight_addon.shading.shader_source import ShaderBuildError
    scene = _scene("CAPS")
    view, proj = _camera((2.5, -6.5, 4.0))
    forward, _ = _frame(scene, view, proj, False)

    def broken(stage):
        raise ShaderBuildError("screen-space resolve shader (%s) failed to compile: test" % stage.lower())
    monkeypatch.setattr(draw, "_resolve_shader", broken)
    draw._shaders.clear()
    fallback, rep = _frame(scene, view, proj, True)
    assert rep.resolved == 0 and rep.objects == 4
    assert any("failed to compile" in w and "triangle by triangle" in w for w in rep.warnings)
    np.testing.assert_array_equal(fallback, forward)


def test_receivers_beyond_the_group_depth_range_are_drawn_forward(blank, monkeypatch):
    """The group depths hold at most ``MAX_RESOLVE_GROUPS`` clusters a frame (one depth each): receivers whose
    clusters would go beyond are drawn by the forward pass instead (the frame is the same, nothing is left
    unshaded). With the limit at the smallest receiver's cluster count, that one is resolved, not all."""
    require_gpu()
    from shlight_addon.shading import shader_source
    scene = _scene("SH")
    view, proj = _camera((2.5, -6.5, 4.0))
    forward, _ = _frame(scene, view, proj, False)
    plan = viewport.prepare_frame(scene, bpy.context.evaluated_depsgraph_get(), True, view_matrix=view,
                                  projection_matrix=proj)
    monkeypatch.setattr(shader_source, "MAX_RESOLVE_GROUPS", min(len(r.clusters) for r in plan.receivers))
    mixed, rep = _frame(scene, view, proj, True)
    assert 0 < rep.resolved < rep.objects
    assert np.abs(mixed - forward)[..., :3].max() <= 1e-5 * forward[..., :3].max()
