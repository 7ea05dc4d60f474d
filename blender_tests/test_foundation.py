"""The add-on registers cleanly, exposes its properties and panel, and survives re-registration."""
import bpy
import pytest

import shlight_addon
from shlight_addon import blender as glue


def _our_classes():
    return [cls for mod in glue._modules() for cls in getattr(mod, "classes", ())]


def test_properties_exist_and_default(blank):
    obj = bpy.data.objects.new("E", None)
    blank.collection.objects.link(obj)
    assert obj.shlight.role == "AUTO"
    obj.shlight.role = "DYNAMIC"
    assert obj.shlight.role == "DYNAMIC"
    assert {i.identifier for i in obj.shlight.bl_rna.properties["role"].enum_items} == {
        "AUTO", "STATIC", "STATIC_MOVING", "DYNAMIC", "IGNORE"}
    assert blank.shlight.order == 4
    assert blank.shlight.exp_method in {"HDE", "OL"}


def test_panel_registered():
    assert hasattr(bpy.types, "SHLIGHT_PT_main")
    assert bpy.types.SHLIGHT_PT_main.bl_category == "SH Light"


def test_register_unregister_register_is_clean():
    classes = _our_classes()
    handler_lists = [getattr(bpy.app.handlers, n) for n in dir(bpy.app.handlers)
                     if isinstance(getattr(bpy.app.handlers, n), list)]
    handler_counts = [len(h) for h in handler_lists]
    own_counts = _own_handler_counts(handler_lists)
    shlight_addon.unregister()
    try:
        assert not any(getattr(c, "is_registered", False) for c in classes)
        assert not hasattr(bpy.types.Object, "shlight")
        assert not hasattr(bpy.types.Scene, "shlight")
        assert [len(h) for h in handler_lists] == [n - k for n, k in zip(handler_counts, own_counts)]
        assert sum(_own_handler_counts(handler_lists)) == 0
    finally:
        shlight_addon.register()
    assert all(c.is_registered for c in classes)
    assert [len(h) for h in handler_lists] == handler_counts
    # registering twice in a row must not double anything up
    shlight_addon.register()
    assert [len(h) for h in handler_lists] == handler_counts
    assert all(c.is_registered for c in classes)


def _own_handler_counts(handler_lists):
    return [sum(1 for f in h if getattr(f, "__module__", "").startswith("shlight_addon")) for h in handler_lists]


def test_core_modules_do_not_import_bpy():
    import ast
    import os
    root = os.path.dirname(shlight_addon.__file__)
    offenders = []
    for sub in ("sh", "bake", "proxies", "shading"):
        for dirpath, _, files in os.walk(os.path.join(root, sub)):
            for f in files:
                if f.endswith(".py"):
                    path = os.path.join(dirpath, f)
                    tree = ast.parse(open(path).read())
                    for node in ast.walk(tree):
                        names = []
                        if isinstance(node, ast.Import):
                            names = [a.name for a in node.names]
                        elif isinstance(node, ast.ImportFrom) and node.module:
                            names = [node.module]
                        if any(n.split(".")[0] in ("bpy", "gpu", "mathutils", "bmesh") for n in names):
                            offenders.append(path)
    assert not offenders, offenders


def test_bake_unavailable_message_without_embree(monkeypatch):
    from shlight_addon.bake import ray_engine
    from shlight_addon.errors import MissingDependencyError
    monkeypatch.setattr(ray_engine, "_embree_state", (False, "Baking unavailable: test", None))
    ok, msg = ray_engine.embree_status()
    assert not ok and "unavailable" in msg
    with pytest.raises(MissingDependencyError):
        ray_engine.RayScene([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
