"""Bake and SH Volume presets through Blender's preset system (``script.execute_preset``, ``AddPresetBase``).

The expected values are the ones the user guide lists for "Draft" and "Final", written out here.
"""
import os
import types

import bpy
import pytest

from shlight_addon.blender import presets
from ui_recorder import draw

BAKE = {"Draft": {"order": 3, "bake_rays": 64}, "Final": {"order": 4, "bake_rays": 512}}
VOLUME = {"Draft": {"volume_use_spacing": False, "volume_resolution": (6, 6, 4), "volume_rays": 64},
          "Final": {"volume_use_spacing": False, "volume_resolution": (16, 16, 8), "volume_rays": 512}}


def _apply(kind, path):
    menu = "SHLIGHT_PT_%s_presets" % kind
    assert bpy.ops.script.execute_preset(filepath=path, menu_idname=menu) == {"FINISHED"}


def _listed(kind):
    """The presets the header popover lists: ``{label: file path}``."""
    cls = getattr(bpy.types, "SHLIGHT_PT_%s_presets" % kind)
    rec = draw(cls, types.SimpleNamespace())
    out = {}
    for a, k in rec.of("operator"):
        if a[0] == "script.execute_preset":
            out[k.get("text")] = k["props"].filepath
    return out


def _volume(scene):
    e = bpy.data.objects.new("SH Volume", None)
    e.shlight.kind = "VOLUME"
    scene.collection.objects.link(e)
    bpy.context.view_layer.update()
    bpy.context.view_layer.objects.active = e
    return e


def test_shipped_bake_presets_apply(blank):
    listed = _listed("bake")
    assert {"Draft", "Final"} <= set(listed)
    s = blank.shlight
    for name, values in BAKE.items():
        s.order, s.bake_rays = 2, 1000
        _apply("bake", listed[name])
        assert {k: getattr(s, k) for k in values} == values, name
    assert bpy.types.SHLIGHT_PT_bake_presets.bl_label == "Final"    # Blender shows the applied preset's name


def test_shipped_volume_presets_apply_to_the_active_volume(blank):
    vol = _volume(blank)
    listed = _listed("volume")
    assert {"Draft", "Final"} <= set(listed)
    for name, values in VOLUME.items():
        vol.shlight.volume_use_spacing, vol.shlight.volume_rays = True, 1000
        _apply("volume", listed[name])
        got = {k: getattr(vol.shlight, k) for k in values}
        got["volume_resolution"] = tuple(got["volume_resolution"])
        assert got == values, name


def test_a_user_preset_is_saved_listed_and_applied(blank):
    s = blank.shlight
    s.order, s.bake_rays = 2, 777
    assert bpy.ops.shlight.bake_preset_add(name="Mine") == {"FINISHED"}
    listed = _listed("bake")
    assert "Mine" in listed and os.path.isfile(listed["Mine"])
    assert not listed["Mine"].startswith(presets.SHIPPED_DIR)   # written to the user's preset folder
    s.order, s.bake_rays = 4, 16
    _apply("bake", listed["Mine"])
    assert (s.order, s.bake_rays) == (2, 777)
    os.remove(listed["Mine"])


def test_shipped_presets_are_in_the_package():
    for kind in ("bake", "volume"):
        for name in ("Draft", "Final"):
            assert os.path.isfile(os.path.join(presets.SHIPPED_DIR, kind, name + ".py"))
