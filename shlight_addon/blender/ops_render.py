"""``bpy.ops.shlight.render_preview``: a script's one-call render through the SH Light engine.

A thin wrapper over ``bpy.ops.render.render(animation=True)`` with the ``SHLIGHT`` engine
(``render_engine``): for the call it sets the scene's engine, output path, frame range (step 1) and file
format (PNG: 8-bit through the scene's colour management; OpenEXR: 32-bit linear; OpenEXR multilayer:
every pass), lets Blender render and write the frames, and puts the scene's settings back. Paths follow
Blender's rules (``//`` relative to the .blend, ``#`` runs are the zero-padded frame, the frame number is
appended when there is no ``#``, the extension is added); one frame with no ``#`` is written to that very
file (a still).

Before anything is drawn the output folder is checked (:func:`output_problem`): a folder that cannot be
created, a path under a file, or a folder without write permission gives one error report and writes
nothing. Also the "Shading" sub-panel (the one place of Scene.shlight.order / shadow_strength / light_model /
exp_method / display_mode) and the "Render" sub-panel.
"""
import os
import tempfile

import bpy
from bpy.props import EnumProperty, IntProperty, StringProperty

from .panel import SubPanel
from .render_engine import ENGINE_ID

#: file formats of the operator: (Blender file format, colour depth)
FORMATS = {"PNG": ("PNG", "8"), "OPEN_EXR": ("OPEN_EXR", "32"), "OPEN_EXR_MULTILAYER": ("OPEN_EXR_MULTILAYER", "32")}


#: Blender 5.0 groups file formats by media type (which must be set first); 4.2 to 4.5 have none
MEDIA_TYPES = {"OPEN_EXR_MULTILAYER": "MULTI_LAYER_IMAGE", "FFMPEG": "VIDEO"}


def set_file_format(image_settings, file_format):
    """``image_settings.file_format = file_format`` on every supported Blender (media type first in 5.0)."""
    if hasattr(image_settings, "media_type"):
        image_settings.media_type = MEDIA_TYPES.get(file_format, "IMAGE")
    image_settings.file_format = file_format


def output_problem(path, check_folder=True):
    """Why no file can be written at ``path`` (absolute), or None.

    Checks without leaving anything behind: ``path`` is not a folder; the nearest existing folder above it
    is a folder (not a file) and a file can really be created in it (a probe file, removed at once; so
    read-only mounts, immutable folders and missing permissions are found even when running as root).
    ``check_folder`` False checks only the first point (the folder was checked for another frame).
    """
    if os.path.isdir(path):
        return "the output path %s is a folder, not a file name" % path
    if not check_folder:
        return None
    folder = os.path.dirname(path) or "."
    probe = folder
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        return "the output folder %s cannot be created: %s is a file" % (folder, probe)
    try:
        fd, tmp = tempfile.mkstemp(prefix=".shlight-write-check-", dir=probe)
    except OSError as exc:
        return "cannot write into %s: %s" % (probe, exc.strerror or exc)
    os.close(fd)
    os.remove(tmp)
    return None


class _SceneOutput:
    """The scene settings the operator changes for one call, put back on exit."""

    FIELDS = (("render", "engine"), ("render", "filepath"), ("render", "use_file_extension"),
              ("render", "frame_map_old"), ("render", "frame_map_new"), ("scene", "frame_start"),
              ("scene", "frame_end"), ("scene", "frame_step"), ("image", "media_type"), ("image", "file_format"),
              ("image", "color_depth"), ("image", "color_mode"))

    def __init__(self, scene):
        self.owners = {"render": scene.render, "scene": scene, "image": scene.render.image_settings}
        self.saved = [(o, f, getattr(self.owners[o], f)) for o, f in self.FIELDS if hasattr(self.owners[o], f)]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for owner, name, value in self.saved:
            try:
                setattr(self.owners[owner], name, value)
            except (TypeError, ValueError):     # e.g. a colour depth the restored format does not offer
                pass
        return False


class SHLIGHT_OT_render_preview(bpy.types.Operator):
    """Render frames of the scene camera's view with the SH Light engine to PNG (colour managed) or OpenEXR"""

    bl_idname = "shlight.render_preview"
    bl_label = "Render SH Preview"
    # no REGISTER: a redo panel would render (and write) every frame again through execute
    bl_options = set()

    filepath: StringProperty(name="File Path", default="//preview_####", subtype="FILE_PATH",
                             description="Output path; '#' are replaced by the frame number")
    frame_start: IntProperty(name="Start", default=1)
    frame_end: IntProperty(name="End", default=1)
    file_format: EnumProperty(name="Format", items=(("PNG", "PNG", "8-bit, scene view transform"),
                                                    ("OPEN_EXR", "OpenEXR", "32-bit float, linear"),
                                                    ("OPEN_EXR_MULTILAYER", "OpenEXR multilayer",
                                                     "32-bit float, linear, every pass")),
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
        frames = range(self.frame_start, self.frame_end + 1)
        with _SceneOutput(scene):
            r = scene.render
            r.engine = ENGINE_ID
            r.filepath = self.filepath
            r.use_file_extension = True
            r.frame_map_old = r.frame_map_new = 100
            fmt, depth = FORMATS[self.file_format]
            set_file_format(r.image_settings, fmt)
            r.image_settings.color_mode = "RGBA"
            r.image_settings.color_depth = depth
            # one frame and no '#' in the path: that file, as a still (as the operator always did); otherwise
            # Blender's frame paths (the frame number appended when there is no '#')
            still = len(frames) == 1 and "#" not in self.filepath
            if still:
                path = bpy.path.abspath(self.filepath)
                paths = [path if path.lower().endswith(r.file_extension) else path + r.file_extension]
            else:
                paths = [r.frame_path(frame=f) for f in frames]
            checked = set()
            for path in paths:
                problem = output_problem(path, check_folder=os.path.dirname(path) not in checked)
                checked.add(os.path.dirname(path))
                if problem:
                    self.report({"ERROR"}, "Nothing rendered: %s" % problem)
                    return {"CANCELLED"}
            scene.frame_start, scene.frame_end, scene.frame_step = self.frame_start, self.frame_end, 1
            try:
                if still:
                    old_frame = scene.frame_current
                    scene.frame_set(self.frame_start)
                    r.filepath = paths[0]
                    try:
                        bpy.ops.render.render(write_still=True, scene=scene.name)
                    finally:
                        scene.frame_set(old_frame)
                else:
                    bpy.ops.render.render(animation=True, scene=scene.name)
            except RuntimeError as exc:     # the engine's or Blender's error report (write failures too)
                msg = str(exc).strip()
                self.report({"ERROR"}, msg[len("Error: "):] if msg.startswith("Error: ") else msg)
                return {"CANCELLED"}
        written = [p for p in paths if os.path.exists(p)]
        if len(written) != len(paths):
            self.report({"ERROR"}, "Rendered %d of %d frame(s) to %s" % (len(written), len(paths),
                                                                         os.path.dirname(paths[0])))
            return {"CANCELLED"}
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
        col.prop(s, "skin_on_gpu")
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
