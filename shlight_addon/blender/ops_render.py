"""``bpy.ops.shlight.render_preview``: the scene camera's view with SH shading, offscreen, to PNG or EXR.

PNG goes through the scene's colour management (view transform, look, exposure, gamma) exactly as
Blender's own renders: the linear float pixels are put in a float image and written with
``Image.save_render(filepath, scene=scene)``. OPEN_EXR keeps the linear values. Works in
``blender --background`` (a GPU context is created with a tiny Workbench render when needed).
Also the "Shading" sub-panel (the one place of Scene.shlight.order / shadow_strength / light_model /
exp_method / display_mode) and the "Render" sub-panel.
"""
import os

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty, StringProperty

from ..errors import ShlightError
from . import draw
from .panel import SubPanel

_gpu_ready = False


def ensure_gpu():
    """Make sure the gpu module has a context (background mode needs one render to create it)."""
    global _gpu_ready
    if _gpu_ready:
        return
    import gpu
    try:
        gpu.types.GPUOffScreen(4, 4).free()
        _gpu_ready = True
        return
    except Exception:
        pass
    scene = bpy.data.scenes.new("shlight_gpu_init")
    cam_data = bpy.data.cameras.new("shlight_gpu_init")
    cam = bpy.data.objects.new("shlight_gpu_init", cam_data)
    try:
        scene.collection.objects.link(cam)
        scene.camera = cam
        scene.render.engine = "BLENDER_WORKBENCH"
        scene.render.resolution_x = scene.render.resolution_y = 4
        bpy.ops.render.render(write_still=False, scene=scene.name)
        gpu.types.GPUOffScreen(4, 4).free()
        _gpu_ready = True
    finally:
        bpy.data.scenes.remove(scene)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)


def frame_path(filepath, frame, file_format):
    """Absolute output path: '#' runs replaced by the zero-padded frame, '//' resolved, extension added."""
    path = bpy.path.abspath(filepath)
    if "#" in path:
        start = path.index("#")
        end = start
        while end < len(path) and path[end] == "#":
            end += 1
        path = path[:start] + str(frame).zfill(end - start) + path[end:]
    ext = ".png" if file_format == "PNG" else ".exr"
    if not path.lower().endswith(ext):
        path += ext
    return path


def save_pixels(scene, rgba, path, file_format):
    """Write float ``rgba (H, W, 4)`` (bottom-up, linear) through the scene's colour management."""
    h, w = rgba.shape[:2]
    img = bpy.data.images.new("shlight_preview_tmp", w, h, alpha=True, float_buffer=True)
    settings = scene.render.image_settings
    saved = (settings.file_format, settings.color_depth, settings.color_mode)
    try:
        img.pixels.foreach_set(np.ascontiguousarray(rgba, np.float32).ravel())
        settings.file_format = file_format
        settings.color_mode = "RGBA"
        settings.color_depth = "8" if file_format == "PNG" else "32"
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        img.save_render(path, scene=scene)
    finally:
        settings.file_format, settings.color_depth, settings.color_mode = saved
        bpy.data.images.remove(img)


def render_frame(context, scene, width, height, settings=None):
    """Render the current frame of ``scene``: ``(rgba (H, W, 4), DrawReport)``."""
    ensure_gpu()
    depsgraph = context.evaluated_depsgraph_get()
    view, proj = draw.camera_matrices(scene, depsgraph, width, height)
    rgba, _depth, report = draw.render_offscreen(depsgraph, view, proj, width, height, settings)
    return rgba, report


class SHLIGHT_OT_render_preview(bpy.types.Operator):
    """Render the scene camera's view with SH soft shadows to PNG (colour managed) or linear OpenEXR"""

    bl_idname = "shlight.render_preview"
    bl_label = "Render SH Preview"
    # no REGISTER: a redo panel would render (and write) every frame again through execute
    bl_options = set()

    filepath: StringProperty(name="File Path", default="//preview_####", subtype="FILE_PATH",
                             description="Output path; '#' are replaced by the frame number")
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=1)
    file_format: EnumProperty(name="Format", items=(("PNG", "PNG", "8-bit, scene view transform"),
                                                    ("OPEN_EXR", "OpenEXR", "32-bit float, linear")),
                              default="PNG")

    @classmethod
    def poll(cls, context):
        if context.scene is None or context.scene.camera is None:
            cls.poll_message_set("The scene has no camera to render from: set one in Scene Properties > Scene")
            return False
        return True

    def execute(self, context):
        scene = context.scene
        if scene.camera is None:
            self.report({"ERROR"}, "The scene has no camera to render from")
            return {"CANCELLED"}
        if self.frame_end < self.frame_start:
            self.report({"ERROR"}, "End frame %d is before start frame %d" % (self.frame_end, self.frame_start))
            return {"CANCELLED"}
        r = scene.render
        width = max(1, int(r.resolution_x * r.resolution_percentage / 100))
        height = max(1, int(r.resolution_y * r.resolution_percentage / 100))
        old_frame = scene.frame_current
        written, warned = [], set()
        try:
            ensure_gpu()
            n = self.frame_end - self.frame_start + 1
            for i, frame in enumerate(range(self.frame_start, self.frame_end + 1)):
                scene.frame_set(frame)
                rgba, report = render_frame(context, scene, width, height)
                for w in report.warnings:
                    if w not in warned:
                        warned.add(w)
                        self.report({"WARNING"}, w)
                path = frame_path(self.filepath, frame, self.file_format)
                save_pixels(scene, rgba, path, self.file_format)
                written.append(path)
                print("shlight render_preview: frame %d (%d/%d) -> %s" % (frame, i + 1, n, path), flush=True)
        except ShlightError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        except RuntimeError as exc:  # file writing, GPU context
            self.report({"ERROR"}, "SH preview render failed: %s" % exc)
            return {"CANCELLED"}
        finally:
            scene.frame_set(old_frame)
        self.report({"INFO"}, "Rendered %d frame(s) to %s" % (len(written), os.path.dirname(written[-1])))
        return {"FINISHED"}


class SHLIGHT_PT_shading(SubPanel, bpy.types.Panel):
    """The one place of the shading settings (used by the viewport and by Render SH Preview)"""

    bl_idname = "SHLIGHT_PT_shading"
    bl_label = "Shading"

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        s = context.scene.shlight
        col = layout.column()
        col.prop(s, "order")
        col.prop(s, "shadow_strength", slider=True)
        col.prop(s, "light_model")
        col.prop(s, "exp_method")
        col.prop(s, "display_mode")


class SHLIGHT_PT_render(SubPanel, bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_render"
    bl_label = "Render"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        scene = context.scene
        op = layout.operator(SHLIGHT_OT_render_preview.bl_idname, icon="RENDER_STILL")
        op.frame_start = op.frame_end = scene.frame_current
        op = layout.operator(SHLIGHT_OT_render_preview.bl_idname, text="Render SH Animation", icon="RENDER_ANIMATION")
        op.frame_start, op.frame_end = scene.frame_start, scene.frame_end
        if scene.camera is not None:
            layout.label(text="Camera: %s" % scene.camera.name, icon="CAMERA_DATA")


classes = (SHLIGHT_OT_render_preview, SHLIGHT_PT_shading, SHLIGHT_PT_render)
