"""Everything that differs between the supported Blender versions (4.2 LTS to 5.x), in one place.

Callers ask this module instead of testing ``bpy.app.version`` or ``hasattr`` themselves. Each function
names the version where the difference ends, so it can be deleted when that version is no longer supported.
"""
import bpy


def action_slot(owner):
    """The action slot of an ``AnimData`` or NLA strip, or None: ``action_slot`` exists from Blender 4.4."""
    return getattr(owner, "action_slot", None)


def action_fcurves(action, slot):
    """F-curves of ``action`` for ``slot``: a slotted action's channel bag (Blender 4.4+, through
    ``bpy_extras.anim_utils.action_get_channelbag_for_slot``), else a legacy action's ``Action.fcurves``
    (gone in 5.0)."""
    if slot is not None:
        try:
            from bpy_extras.anim_utils import action_get_channelbag_for_slot
        except ImportError:     # before 4.4 (no slots there either)
            action_get_channelbag_for_slot = None
        if action_get_channelbag_for_slot is not None:
            bag = action_get_channelbag_for_slot(action, slot)
            return list(bag.fcurves) if bag is not None else []
    return list(getattr(action, "fcurves", ()))


def shader_nodes(idblock):
    """The node tree a material or world renders with, or None (it renders its plain colour). From 5.0 they
    always render their node tree and ``use_nodes`` is deprecated (reading it warns); 4.x renders the tree
    only while ``use_nodes`` is on."""
    if idblock is None or idblock.node_tree is None:
        return None
    return idblock.node_tree if bpy.app.version >= (5, 0, 0) or idblock.use_nodes else None


def enable_nodes(idblock):
    """Make a material or world render its node tree (4.x: ``use_nodes``, which creates the default tree;
    5.x: always so). Returns the tree."""
    if shader_nodes(idblock) is None:
        idblock.use_nodes = True
    return idblock.node_tree


def finalisation_crashes():
    """Whether Python's own finalisation crashes in this process: the ``bpy`` *module* (no Blender
    executable, ``bpy.app.binary_path`` empty) before 5.0, once an add-on has registered a property with an
    update callback or a ``blender -c`` command. Measured: bpy 4.2.23 ends with a segmentation fault, 4.5.18
    with one or hangs (even after unregistering); 5.0.1 exits cleanly. Blender itself is not affected."""
    return bpy.app.version < (5, 0, 0) and not bpy.app.binary_path


def end_process(status=0):
    """End a script that imported ``bpy`` as a module with exit ``status`` (as ``sys.exit(status)`` would).

    Where :func:`finalisation_crashes`, the ``atexit`` handlers (Blender's own exit among them) run, the
    output is flushed and the process ends before Python's finalisation; elsewhere ``sys.exit(status)``.
    """
    import sys
    if not finalisation_crashes():
        sys.exit(status)
    import atexit
    import os
    if status is not None and not isinstance(status, int):  # as sys.exit("message") does
        print(status, file=sys.stderr)
        status = 1
    atexit._run_exitfuncs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status or 0)


def new_world(name):
    """``bpy.data.worlds.new(name)`` with the same background on every version: a Background node.

    Blender 5 gives a new world that node tree (colour 0.05 grey, strength 1) and renders it; 4.2 and 4.5
    give none and render ``World.color``. Here 4.x gets the node tree before anything sets ``World.color``
    (which 4.x would copy into the node), so the world renders the same grey everywhere.
    """
    world = bpy.data.worlds.new(name)
    enable_nodes(world)
    return world


def custom_normals_encoded(mesh):
    """Whether :func:`custom_normal_data` can read ``mesh``'s custom normals (see there)."""
    attr = mesh.attributes.get("custom_normal")
    return attr is not None and attr.data_type == "INT16_2D" and attr.domain == "CORNER"


def custom_normal_data(mesh):
    """``(L, 2) int16`` of a mesh's custom normals in Blender's corner-space encoding, or None (no custom
    normals, or not readable: before Blender 5.0 they are no generic attribute, and 5.x "free" custom
    normals are vectors). The ``custom_normal`` INT16_2D corner attribute exists from 5.0."""
    if not custom_normals_encoded(mesh):
        return None
    import numpy as np
    attr = mesh.attributes["custom_normal"]
    out = np.empty(len(mesh.loops) * 2, np.int16)
    attr.data.foreach_get("value", out)
    return out.reshape(-1, 2)
