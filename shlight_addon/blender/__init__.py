"""Blender glue: properties, operators, panels, handlers. Thin: converts Blender data to arrays and back.

Each module listed in ``MODULES`` exposes ``classes`` (registered in order) and optionally
``register_extra()`` / ``unregister_extra()`` (handlers, pointer properties, draw callbacks).
Registration order matters: ``properties`` first (operators and panels read them).
"""
import importlib

MODULE_NAMES = (
    "properties",    # Object.shlight / Scene.shlight
    "roles",         # resolved_role (Auto) + the Set Role operator
    "jobs",          # shared long-job runner (progress, Esc, undo)
    "bake_cache",    # cached visibility-bake stale checks for drawing
    "prt_refined",   # refined copies of large-faced receivers (issue 19)
    "panel",         # SH Light sidebar tab (feature modules add sub-panels)
    "ops_bake",      # PRT visibility bake            (issue 4)
    "ops_volume",    # SH volume probes               (issue 5)
    "ops_spheres",   # Shadow Spheres                 (issue 6)
    "render_engine", # the SH Light render engine     (issue 21)
    "ops_render",    # render_preview: script wrapper over the engine (issue 7)
    "gpu_skinning",  # armature-deformed receivers skinned on the GPU (issue 20): cache invalidation
    "frame_cache",   # the viewport frame's kept scene data and its invalidation (issue 20)
    "viewport",      # live viewport draw handler     (issue 8)
    "presets",       # Draft / Final bake and volume presets
    "menus",         # Object > SH Light submenu (F3 search)
)

_registered = []


def _modules():
    return [importlib.import_module("." + name, __name__) for name in MODULE_NAMES]


def register():
    import bpy
    if _registered:  # idempotent: a second register() without unregister() must not double up
        unregister()
    for mod in _modules():
        for cls in mod.classes:
            bpy.utils.register_class(cls)
        if hasattr(mod, "register_extra"):
            mod.register_extra()
        _registered.append(mod)


def unregister():
    import bpy
    while _registered:
        mod = _registered.pop()
        if hasattr(mod, "unregister_extra"):
            mod.unregister_extra()
        for cls in reversed(mod.classes):
            if cls.is_registered:
                bpy.utils.unregister_class(cls)
