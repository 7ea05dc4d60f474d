"""Blender application handlers (``bpy.app.handlers``) of the add-on's modules, added and removed by name.

A module lists its handlers as ``((handler list name, function), ...)``; :func:`add` appends them once
(removing any earlier copy, so a second ``register()`` or a reloaded module never doubles them) and
:func:`remove` takes out every handler of the same name (also the ones an earlier load of the module added).
"""
import bpy


def remove(handlers):
    """Remove every handler named as one of ``handlers``' functions from its list."""
    for list_name, fn in handlers:
        lst = getattr(bpy.app.handlers, list_name)
        for h in [h for h in lst if getattr(h, "__name__", "") == fn.__name__]:
            lst.remove(h)


def add(handlers):
    """Append ``handlers`` to their lists, once each."""
    remove(handlers)
    for list_name, fn in handlers:
        getattr(bpy.app.handlers, list_name).append(fn)


def count(handlers):
    """``{handler list: how many handlers named as its function are in it}``."""
    return {list_name: sum(getattr(h, "__name__", "") == fn.__name__ for h in getattr(bpy.app.handlers, list_name))
            for list_name, fn in handlers}



def geometry_updated(depsgraph):
    """``session_uid``s of the original objects and meshes whose geometry this depsgraph update changed
    (what the caches keyed on them must forget); empty without a depsgraph."""
    if depsgraph is None:
        return []
    return [u.id.original.session_uid for u in depsgraph.updates
            if u.is_updated_geometry and isinstance(u.id, (bpy.types.Object, bpy.types.Mesh))]
