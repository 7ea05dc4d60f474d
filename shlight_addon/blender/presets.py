"""Bake and SH Volume presets through Blender's preset system.

Two preset kinds, each a header popover (``bl_ui.utils.PresetPanel``) and an ``AddPresetBase`` operator:

* ``shlight/bake``: ``Scene.shlight.order`` (the one SH Order of shading, bakes and volumes) and
  ``bake_rays``;
* ``shlight/volume``: the active SH Volume's ``volume_use_spacing``, ``volume_resolution``, ``volume_rays``.

"Draft" and "Final" ship with the add-on in ``shlight_addon/presets/<kind>/`` (read where they are, never
copied); presets the user adds go to Blender's user preset folder ``presets/shlight/<kind>/`` and are listed
after them. Applying one runs Blender's ``script.execute_preset``.
"""
import os

import bpy
from bl_operators.presets import AddPresetBase
from bl_ui.utils import PresetPanel


#: the presets shipped with the add-on: ``<this folder>/../presets/<kind>/*.py``
SHIPPED_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "presets")


def preset_dirs(kind):
    """Folders listing the presets of ``kind`` ("bake" | "volume"): the shipped one, then the user's."""
    shipped = os.path.join(SHIPPED_DIR, kind)
    return [shipped] + [d for d in bpy.utils.preset_paths("shlight/" + kind) if os.path.normpath(d) != shipped]


class _PresetPopover(PresetPanel):
    bl_space_type = "VIEW_3D"
    bl_region_type = "HEADER"
    preset_operator = "script.execute_preset"

    def draw(self, context):
        layout = self.layout
        layout.emboss = "PULLDOWN_MENU"
        layout.operator_context = "EXEC_DEFAULT"
        self.path_menu(preset_dirs(self.kind), self.preset_operator, filter_ext=lambda ext: ext.lower() == ".py",
                       add_operator=self.preset_add_operator,
                       display_name=lambda name: bpy.path.display_name(name, title_case=False))


class SHLIGHT_PT_bake_presets(_PresetPopover, bpy.types.Panel):
    bl_label = "Bake Presets"
    kind = "bake"
    preset_subdir = "shlight/bake"
    preset_add_operator = "shlight.bake_preset_add"


class SHLIGHT_PT_volume_presets(_PresetPopover, bpy.types.Panel):
    bl_label = "SH Volume Presets"
    kind = "volume"
    preset_subdir = "shlight/volume"
    preset_add_operator = "shlight.volume_preset_add"


class _AddPreset(AddPresetBase):
    """``AddPresetBase`` for the preset ``kind`` of a subclass (its id, popover and folder follow from it),
    with a poll that says why it is unavailable (``unavailable(context)``: a sentence, or None)."""

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.bl_idname = "shlight.%s_preset_add" % cls.kind
        cls.preset_menu = "SHLIGHT_PT_%s_presets" % cls.kind
        cls.preset_subdir = "shlight/" + cls.kind

    @classmethod
    def poll(cls, context):
        problem = cls.unavailable(context)
        if problem:
            cls.poll_message_set(problem)
        return not problem


class SHLIGHT_OT_bake_preset_add(_AddPreset, bpy.types.Operator):
    """Add or remove a bake preset (SH Order, Rays per Vertex)"""

    kind = "bake"
    bl_label = "Add Bake Preset"
    preset_defines = ["settings = bpy.context.scene.shlight"]
    preset_values = ["settings.order", "settings.bake_rays"]

    @staticmethod
    def unavailable(context):
        return None if getattr(context, "scene", None) is not None else "No scene"


class SHLIGHT_OT_volume_preset_add(_AddPreset, bpy.types.Operator):
    """Add or remove an SH Volume preset (resolution or spacing, Rays per Probe of the active volume)"""

    kind = "volume"
    bl_label = "Add SH Volume Preset"
    preset_defines = ["volume = bpy.context.object.shlight"]
    preset_values = ["volume.volume_use_spacing", "volume.volume_spacing", "volume.volume_resolution",
                     "volume.volume_rays"]

    @staticmethod
    def unavailable(context):
        obj = getattr(context, "object", None)
        return None if obj is not None and obj.shlight.kind == "VOLUME" else "Make an SH Volume the active object"


classes = (SHLIGHT_PT_bake_presets, SHLIGHT_PT_volume_presets, SHLIGHT_OT_bake_preset_add,
           SHLIGHT_OT_volume_preset_add)
