"""What the headless examples share: the shlight add-on made available, script arguments, selection.

:func:`ensure_shlight`: in a Blender with the extension installed and enabled nothing happens. With the
``bpy`` wheel (or a Blender where the extension is not installed) the add-on is registered from this
repository.
"""
import os
import sys

import bpy


def ensure_shlight():
    try:
        bpy.ops.shlight.bake_visibility.get_rna_type()
        return
    except (KeyError, AttributeError):
        pass
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    if root not in sys.path:
        sys.path.insert(0, root)
    import shlight_addon
    shlight_addon.register()


def script_args(argv=None):
    """Arguments after ``--`` on Blender's command line (Blender ignores them)."""
    argv = sys.argv if argv is None else argv
    return argv[argv.index("--") + 1:] if "--" in argv else []


def select_only(objects):
    """Select exactly ``objects`` in the view layer and make the first one active (none: no active)."""
    objects = list(objects)
    for ob in bpy.context.view_layer.objects:
        ob.select_set(False)
    for ob in objects:
        ob.select_set(True)
    bpy.context.view_layer.objects.active = objects[0] if objects else None
