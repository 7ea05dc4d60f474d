"""Live viewport: a ``SpaceView3D`` POST_VIEW draw handler, redraw handlers, the "Viewport" sub-panel.

Per redraw the handler draws ``gpu_frame.draw_frame`` (the GPU tile cull) through ``draw_view``, which keeps
the frame's ``FrameReport`` for the panel.

Depth: in POST_VIEW Blender's viewport depth buffer is bound, so the draw module's depth pre-pass
runs with LESS_EQUAL against it (receivers re-draw their own depth, equal to what Blender wrote,
and anything in front of them keeps its depth) and the shading pass uses EQUAL: only visible
receiver pixels are shaded. The handler draws only in Solid and Material Preview shading.

Handlers: ``frame_change_post`` and ``depsgraph_update_post`` tag VIEW_3D areas for redraw (playback,
scrubbing, edits; geometry updates drop the edited receivers' cached buffers, ``receiver_cache.forget``);
a persistent ``load_post`` drops the GPU caches. All are added in ``register_extra`` and removed in
``unregister_extra`` (idempotent: never two of each).
"""
import dataclasses

import bpy

from . import app_handlers, draw, gpu_frame, gpu_skinning, receiver_cache
from .bake_cache import bake_status
from .ops_spheres import read_blockers
from .roles import resolved_role
from .volume_storage import grid_status, volume_objects

RECEIVER_ROLES = ("STATIC", "STATIC_MOVING", "DYNAMIC")
SHADING_TYPES = ("SOLID", "MATERIAL")

_state = {"handle": None, "last": None, "error": ""}


def receiver_objects(scene, view_layer=None):
    """Visible mesh objects whose role makes them shlight receivers."""
    view_layer = view_layer or bpy.context.view_layer
    return [o for o in scene.objects if o.type == "MESH" and o.shlight.kind == "NONE"
            and resolved_role(o) in RECEIVER_ROLES and o.visible_get(view_layer=view_layer)]


def draw_view(scene, depsgraph, view_matrix, projection_matrix, options=None):
    """What the draw handler draws into the bound framebuffer: ``gpu_frame.draw_frame`` (``options``: its
    ``FrameOptions``); the frame's ``FrameReport`` is returned, and kept for the panel's status lines without
    its GPU tile lists (no GPU resource outlives the frame's caches: ``last_frame``)."""
    report = gpu_frame.draw_frame(scene, depsgraph, view_matrix, projection_matrix, options)
    _state["last"] = dataclasses.replace(report, tile_lists=None)
    _state["error"] = ""
    return report


def _draw_callback():
    context = bpy.context
    scene = context.scene
    if scene is None or not scene.shlight.viewport_enabled:
        return
    space = context.space_data
    if space is None or space.shading.type not in SHADING_TYPES:
        return
    rv3d = context.region_data
    if rv3d is None:
        return
    try:
        draw_view(scene, context.evaluated_depsgraph_get(), rv3d.view_matrix, rv3d.window_matrix)
    except Exception as exc:  # a draw callback must never raise into Blender's redraw loop
        _state["error"] = "%s: %s" % (type(exc).__name__, exc)


def _tag_view3d_redraw():
    wm = bpy.context.window_manager
    for window in (wm.windows if wm else ()):
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.tag_redraw()


@bpy.app.handlers.persistent
def shl_viewport_frame_change(scene, depsgraph=None):
    if scene.shlight.viewport_enabled:
        _tag_view3d_redraw()


@bpy.app.handlers.persistent
def shl_viewport_depsgraph_update(scene, depsgraph=None):
    if depsgraph is not None:     # edited meshes: their cached buffers are stale
        ids = app_handlers.geometry_updated(depsgraph)
        if ids:
            receiver_cache.forget(ids)
    if scene.shlight.viewport_enabled:
        _tag_view3d_redraw()


@bpy.app.handlers.persistent
def shl_viewport_load_post(*_args):
    clear_caches()


def clear_caches():
    """Drop the last frame's report and the draw's GPU caches (after a file load)."""
    _state["last"] = None
    _state["error"] = ""
    draw.clear_caches()


_HANDLERS = (("frame_change_post", shl_viewport_frame_change),
             ("depsgraph_update_post", shl_viewport_depsgraph_update),
             ("load_post", shl_viewport_load_post))


def register_extra():
    unregister_extra()
    _state["handle"] = bpy.types.SpaceView3D.draw_handler_add(_draw_callback, (), "WINDOW", "POST_VIEW")
    app_handlers.add(_HANDLERS)


def unregister_extra():
    if _state["handle"] is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_state["handle"], "WINDOW")
        _state["handle"] = None
    app_handlers.remove(_HANDLERS)
    clear_caches()


def handler_counts():
    """``{handler list: number of shlight viewport handlers in it}`` plus ``draw`` (0 or 1)."""
    out = app_handlers.count(_HANDLERS)
    out["draw"] = int(_state["handle"] is not None)
    return out


def last_frame():
    """The ``gpu_frame.FrameReport`` of the last frame the handler drew, without its tile lists (None after a
    load or before any)."""
    return _state["last"]


# ---------------------------------------------------------------- panel

def status_lines(context):
    """``[(icon, text)]`` for the panel: what is active and why something is off."""
    scene = context.scene
    s = scene.shlight
    lines = []
    if not s.viewport_enabled:
        return [("INFO", "SH shadows are off in the viewport")]
    space = getattr(context, "space_data", None)
    shading = getattr(getattr(space, "shading", None), "type", None)
    if shading is not None and shading not in SHADING_TYPES:
        lines.append(("ERROR", "Switch to Solid or Material Preview shading"))
    recv = receiver_objects(scene, context.view_layer)
    spheres = read_blockers(scene)
    lines.append(("MESH_DATA", "%d receivers, %d spheres" % (len(recv), len(spheres.radii))))
    names = {p: {i.identifier: i.name for i in s.bl_rna.properties[p].enum_items}
             for p in ("light_model", "exp_method")}
    lines.append(("SHADING_RENDERED", "SH Order %d, %s Sun and Sky, %s Sphere Shadows"
                  % (s.order, names["light_model"][s.light_model], names["exp_method"][s.exp_method])))
    last = _state["last"]
    if last is not None:
        lines.append(("VIEW_CAMERA", "Last frame: %d spheres, %s, %d draws, CPU %.1f ms"
                      % (last.spheres, "culled on the GPU per 16 px tile" if last.culling == "TILES"
                         else "unculled", last.draws, last.frame_ms)))
    for obj in recv:                        # which path draws each deforming receiver
        if resolved_role(obj) == "DYNAMIC" or len(obj.modifiers) or obj.data.shape_keys is not None:
            lines.append(("MOD_ARMATURE", gpu_skinning.path_text(obj)))
    if _state["error"]:
        lines.append(("ERROR", _state["error"][:120]))
    for obj in recv:                           # (bake_cache.bake_status: cached, no per-vertex work per redraw)
        if resolved_role(obj) in ("STATIC", "STATIC_MOVING"):
            ok, msg = bake_status(obj, s.order)
            if not ok:
                lines.append(("ERROR", "%s: %s" % (obj.name, msg)))
    for empty in volume_objects(scene):
        ok, msg = grid_status(empty, s.order)
        if not ok:
            lines.append(("ERROR", "%s: %s" % (empty.name, msg)))
    return lines


class SHLIGHT_PT_viewport(bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_viewport"
    bl_label = "Viewport"
    bl_parent_id = "SHLIGHT_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "SH Light"

    def draw_header(self, context):
        self.layout.prop(context.scene.shlight, "viewport_enabled", text="")

    def draw(self, context):
        layout = self.layout                   # the settings are in the Shading panel (one place each)
        box = layout.box()
        for icon, text in status_lines(context):
            box.label(text=text, icon=icon)


classes = (SHLIGHT_PT_viewport,)
