"""shlight: real-time spherical-harmonics soft shadows for Blender.

This file only registers the add-on. The numpy core lives in ``sh/``, ``bake/``, ``proxies/`` and
``shading/`` (none of which import ``bpy``); the Blender glue lives in ``blender/``.
Only relative imports are used so the package works as an extension (``bl_ext.<repo>.shlight_addon``)
and when imported straight from the repository in tests.
"""


def register():
    from . import blender
    from .blender import cli
    blender.register()
    cli.register()  # blender -c shlight ...


def unregister():
    from . import blender
    from .blender import cli
    cli.unregister()
    blender.unregister()
