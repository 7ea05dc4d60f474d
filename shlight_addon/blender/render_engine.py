"""The "SH Light" render engine (``SHLIGHT``): F12, animations, movies and the Rendered viewport.

``render()`` draws the scene camera's view with the draw module (``offscreen.render_offscreen``, the same code
as the viewport) into a float ``GPUOffScreen`` at the scene's resolution x percentage, with the world
behind it (``world_background``; skipped with Film > Transparent) and writes the render result's passes:

* ``Combined`` (RGBA, linear, premultiplied): the SH shading with the scene's order, exp method and light
  model (``Scene.shlight``);
* ``Visibility`` (RGB, when ``ViewLayer.shlight_use_pass_visibility``): the visibility-only look
  (``display_mode='VISIBILITY'``), a second draw;
* ``Depth`` (``Z``, when the view layer's Z pass is on): distance along the camera axis, 1e10 where no
  receiver is drawn (as Cycles writes it).

Everything after the result is Blender's: colour management, compositor, frame range and step, output
path, image and FFmpeg movie writers, metadata stamps. Per frame: ``update_stats`` / ``update_progress``.
Esc (``test_break``) or a callable of :data:`cancel_hooks` returning True stops the render before the
frame's result is written; errors (no camera, a shader that fails to build) go to ``report`` and
``error_set``, which also stops an animation; missing bakes are warnings (drawing goes on without them).

``view_update`` / ``view_draw`` draw the Rendered viewport with the same code into an offscreen of the
region's size, shown through Blender's display-space shader (colour management of the viewport).
"""
import collections
import time

import bpy
import gpu
import numpy as np
from bpy.props import BoolProperty

from ..errors import ShlightError
from ..shading.shader_source import ShaderBuildError
from . import draw, offscreen
from .world_background import WorldBackground

ENGINE_ID = "SHLIGHT"
#: Depth written where no receiver is drawn (Cycles' value for the background)
FAR_DEPTH = 1.0e10

#: the last frames rendered (newest last, at most 1000): dicts with ``frame``, ``seconds`` (the
#: frame's draw and read-back), ``objects``, ``spheres``, ``warnings``; scripts read their timings from it
frame_stats = collections.deque(maxlen=1000)

#: extra cancel requests besides Esc: callables ``(scene) -> bool`` asked before a frame is drawn and before
#: its result is written; True stops the render as Esc does (scripts: time limits; tests: a cancel at frame N)
cancel_hooks = []


def render_size(scene):
    """(width, height) in pixels: the scene's resolution times its percentage (as Blender rounds it)."""
    r = scene.render
    return (max(1, int(r.resolution_x * r.resolution_percentage / 100)),
            max(1, int(r.resolution_y * r.resolution_percentage / 100)))


def linear_depth(window_depth, projection_matrix):
    """Camera-axis distance of OpenGL window depths ``[0, 1]`` under ``projection_matrix``; FAR_DEPTH at 1."""
    p = np.asarray(projection_matrix, np.float64)
    z_ndc = 2.0 * window_depth.astype(np.float64) - 1.0
    if abs(p[3, 3]) < 1e-12:        # perspective: z_ndc = (p22 z + p23) / -z
        dist = p[2, 3] / (z_ndc + p[2, 2])
    else:                           # orthographic: z_ndc = p22 z + p23
        dist = -(z_ndc - p[2, 3]) / p[2, 2]
    return np.where(window_depth >= 1.0, FAR_DEPTH, dist).astype(np.float32)


class FramePasses:
    """One rendered frame: ``combined (H, W, 4)``, ``visibility (H, W, 3)`` or None, ``depth (H, W)``,
    all bottom-up float32 as a render result stores them; ``warnings`` of the draw and the world."""

    def __init__(self, combined, visibility, depth, warnings, report=None):
        self.combined, self.visibility, self.depth, self.warnings = combined, visibility, depth, warnings
        self.report = report


def render_passes(depsgraph, width, height, settings=None, transparent=None, visibility=False):
    """Draw the scene camera's view of ``depsgraph`` at ``width x height``: a :class:`FramePasses`.

    ``transparent`` None takes Film > Transparent from the scene. Raises ShlightError (no camera) and
    ShaderBuildError. Needs a GPU context (a render engine's ``render()`` has one).
    """
    scene = depsgraph.scene
    settings = settings or draw.DrawSettings.from_scene(scene)
    transparent = scene.render.film_transparent if transparent is None else transparent
    view, proj = offscreen.camera_matrices(scene, depsgraph, width, height)
    world = None if transparent else WorldBackground(scene.world)
    after = world.draw if world is not None else None
    rgba, depth, report = offscreen.render_offscreen(depsgraph, view, proj, width, height, settings, after=after)
    warnings = list(report.warnings) + (world.warnings if world is not None else [])
    vis = None
    if visibility:
        vis_settings = draw.DrawSettings(settings.order, settings.exp_method, "VISIBILITY", settings.light_model)
        vis_rgba, _d, vis_report = offscreen.render_offscreen(depsgraph, view, proj, width, height, vis_settings)
        vis = vis_rgba[..., :3]
        warnings += [w for w in vis_report.warnings if w not in warnings]
    return FramePasses(rgba, vis, linear_depth(depth, proj), warnings, report)


def _cancel_requested(engine, scene):
    return engine.test_break() or any(hook(scene) for hook in list(cancel_hooks))


class SHLIGHT_RE_engine(bpy.types.RenderEngine):
    bl_idname = ENGINE_ID
    bl_label = "SH Light"
    bl_use_gpu_context = True
    bl_use_postprocess = True       # compositor and sequencer
    bl_use_preview = False
    bl_use_eevee_viewport = False
    bl_use_shading_nodes_custom = False     # materials and worlds are Blender's own nodes (Principled, Background)

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._view_offscreen = None

    def __del__(self):
        off = getattr(self, "_view_offscreen", None)
        if off is not None:
            try:
                off.free()
            except Exception:       # the GPU context may be gone at exit
                pass

    # ------------------------------------------------------------------------------------ final render
    def update_render_passes(self, scene=None, renderlayer=None):
        self.register_pass(scene, renderlayer, "Combined", 4, "RGBA", "COLOR")
        if renderlayer.shlight_use_pass_visibility:
            self.register_pass(scene, renderlayer, "Visibility", 3, "RGB", "COLOR")
        if renderlayer.use_pass_z:
            self.register_pass(scene, renderlayer, "Depth", 1, "Z", "VALUE")

    def _fail(self, message):
        self.report({"ERROR"}, message)
        self.error_set(message)

    def render(self, depsgraph):
        scene = depsgraph.scene
        layer = depsgraph.view_layer
        frame = scene.frame_current
        width, height = render_size(scene)
        self.update_stats("", "SH Light | frame %d | drawing %d x %d" % (frame, width, height))
        if _cancel_requested(self, scene):
            self._stop(frame)
            return
        use_vis = layer.shlight_use_pass_visibility
        t0 = time.perf_counter()
        try:
            passes = render_passes(depsgraph, width, height, visibility=use_vis)
        except ShaderBuildError as exc:
            self._fail("SH Light: a shader failed to build: %s" % exc)
            return
        except ShlightError as exc:
            self._fail("SH Light: %s" % exc)
            return
        for w in passes.warnings:
            self.report({"WARNING"}, "SH Light: %s" % w)
        if _cancel_requested(self, scene):
            self._stop(frame)
            return
        if use_vis:
            self.add_pass("Visibility", 3, "RGB", layer=layer.name)
        result = self.begin_result(0, 0, width, height, layer=layer.name)
        rl = result.layers[0]
        # foreach_set: ~2 ms at 960 x 540, where assigning ``rect`` a sequence takes ~0.8 s
        rl.passes["Combined"].rect.foreach_set(np.ascontiguousarray(passes.combined, np.float32).ravel())
        if use_vis and "Visibility" in rl.passes:
            rl.passes["Visibility"].rect.foreach_set(np.ascontiguousarray(passes.visibility, np.float32).ravel())
        if "Depth" in rl.passes:
            rl.passes["Depth"].rect.foreach_set(np.ascontiguousarray(passes.depth, np.float32).ravel())
        self.end_result(result)
        frame_stats.append({"frame": frame, "seconds": time.perf_counter() - t0, "warnings": passes.warnings,
                            "objects": passes.report.objects, "spheres": passes.report.spheres})
        self.update_progress(1.0)
        self.update_stats("", "SH Light | frame %d | done" % frame)

    def _stop(self, frame):
        """Cancelled: no result for this frame. Esc stops Blender's frame loop itself; a hook's cancel is
        reported as an error, which stops it the same way (nothing is written for this frame or later)."""
        if self.test_break():
            return
        self.report({"ERROR"}, "SH Light: render cancelled before frame %d" % frame)

    # --------------------------------------------------------------------------------- Rendered viewport
    def view_update(self, context, depsgraph):
        try:
            offscreen.prepare_resources(depsgraph)
        except (ShlightError, ShaderBuildError) as exc:     # view_draw reports it in the viewport's stats
            self.update_stats("", "SH Light: %s" % exc)

    def view_draw(self, context, depsgraph):
        region, rv3d = context.region, context.region_data
        scene = depsgraph.scene
        width, height = region.width, region.height
        view = np.array(rv3d.view_matrix, np.float64)
        proj = np.array(rv3d.window_matrix, np.float64)
        # Creating an offscreen (or textures) unbinds the framebuffer Blender draws the region into: note it
        # first and draw the result inside it again.
        target = gpu.state.active_framebuffer_get()
        off = self._view_offscreen
        if off is None or (off.width, off.height) != (width, height):
            if off is not None:
                off.free()
            off = self._view_offscreen = gpu.types.GPUOffScreen(width, height, format="RGBA16F")
        settings = draw.DrawSettings.from_scene(scene)
        try:
            world = None if scene.render.film_transparent else WorldBackground(scene.world)
            offscreen.prepare_resources(depsgraph, settings)
        except (ShlightError, ShaderBuildError) as exc:
            self.update_stats("", "SH Light: %s" % exc)
            return
        with target.bind():
            try:
                with off.bind():
                    fb = gpu.state.active_framebuffer_get()
                    fb.clear(color=(0.0, 0.0, 0.0, 0.0), depth=1.0)
                    draw.draw_scene(depsgraph, view, proj, settings)
                    if world is not None:
                        world.draw(view, proj)
            except (ShlightError, ShaderBuildError) as exc:
                self.update_stats("", "SH Light: %s" % exc)
                return
            from gpu_extras.presets import draw_texture_2d
            gpu.state.face_culling_set("NONE")         # the receivers' draw leaves its facing state behind
            gpu.state.front_facing_set(False)
            gpu.state.depth_test_set("NONE")
            gpu.state.depth_mask_set(False)
            gpu.state.blend_set("ALPHA_PREMULT")
            self.bind_display_space_shader(scene)
            draw_texture_2d(off.texture_color, (0, 0), width, height)   # linear: Blender's viewport applies
            self.unbind_display_space_shader()                          # the view transform after engines draw
            gpu.state.blend_set("NONE")


# ------------------------------------------------------------------------------------------- panels

#: Blender's own panels shown for this engine besides those that list the legacy 'BLENDER_RENDER' engine
#: (Output, Format, Frame Range, Stamp, Color Management, Post Processing, materials, lights, cameras...)
EXTRA_PANELS = ("RENDER_PT_opengl_film", "VIEWLAYER_PT_layer_passes", "VIEWLAYER_PT_workbench_layer_passes_data",
                "RENDER_PT_color_management", "RENDER_PT_color_management_curves",
                "EEVEE_WORLD_PT_surface", "EEVEE_MATERIAL_PT_context_material", "EEVEE_MATERIAL_PT_surface",
                "EEVEE_MATERIAL_PT_settings", "EEVEE_MATERIAL_PT_settings_surface", "DATA_PT_EEVEE_light")
#: panels of other engines' settings that list 'BLENDER_RENDER' but do nothing for this one
EXCLUDED_PANELS = ("VIEWLAYER_PT_filter", "VIEWLAYER_PT_layer_passes_aov", "VIEWLAYER_PT_layer_passes_cryptomatte")


def compatible_panels():
    """Blender's panel classes that get ``SHLIGHT`` in their ``COMPAT_ENGINES``."""
    out = []
    for panel in bpy.types.Panel.__subclasses__():
        engines = getattr(panel, "COMPAT_ENGINES", None)
        if not isinstance(engines, set) or panel.__name__ in EXCLUDED_PANELS:
            continue
        if "BLENDER_RENDER" in engines or panel.__name__ in EXTRA_PANELS:
            out.append(panel)
    return out


class SHLIGHT_PT_passes_visibility(bpy.types.Panel):
    bl_space_type = "PROPERTIES"
    bl_region_type = "WINDOW"
    bl_context = "view_layer"
    bl_label = "SH Light"
    bl_parent_id = "VIEWLAYER_PT_layer_passes"
    COMPAT_ENGINES = {ENGINE_ID}

    @classmethod
    def poll(cls, context):
        return context.engine in cls.COMPAT_ENGINES

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.prop(context.view_layer, "shlight_use_pass_visibility", text="Visibility")


classes = (SHLIGHT_RE_engine,)
_added_to = []


def register_extra():
    bpy.types.ViewLayer.shlight_use_pass_visibility = BoolProperty(
        name="Visibility", default=False,
        description="SH Light: also write the visibility-only look as a 'Visibility' pass (a second draw)")
    for panel in compatible_panels():
        panel.COMPAT_ENGINES.add(ENGINE_ID)
        _added_to.append(panel)
    if hasattr(bpy.types, "VIEWLAYER_PT_layer_passes"):
        bpy.utils.register_class(SHLIGHT_PT_passes_visibility)


def unregister_extra():
    if SHLIGHT_PT_passes_visibility.is_registered:
        bpy.utils.unregister_class(SHLIGHT_PT_passes_visibility)
    while _added_to:
        _added_to.pop().COMPAT_ENGINES.discard(ENGINE_ID)
    if hasattr(bpy.types.ViewLayer, "shlight_use_pass_visibility"):
        del bpy.types.ViewLayer.shlight_use_pass_visibility
