"""The "SH Light" tab of the 3D viewport sidebar. Feature modules add sub-panels with
``bl_parent_id = "SHLIGHT_PT_main"`` so each section lives beside its operators."""
import bpy

from ..bake.ray_engine import embree_status
from .roles import auto_role

PANEL_CATEGORY = "SH Light"


class SubPanel:
    """Mixin with the placement every SH Light sub-panel shares (bases: ``SubPanel, bpy.types.Panel``)."""

    bl_parent_id = "SHLIGHT_PT_main"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = PANEL_CATEGORY


class SHLIGHT_PT_main(bpy.types.Panel):
    bl_idname = "SHLIGHT_PT_main"
    bl_label = "SH Light"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = PANEL_CATEGORY

    def draw(self, context):
        layout = self.layout
        layout.use_property_split = True
        layout.use_property_decorate = False
        ok, message = embree_status()
        if not ok:
            box = layout.box()
            box.label(text="Baking Unavailable", icon="ERROR")
            for line in _wrap(message, 40):
                box.label(text=line)
        obj = context.object
        if obj is None:
            layout.label(text="No active object", icon="INFO")
            return
        layout.label(text=obj.name, icon="OBJECT_DATA")
        if obj.shlight.kind != "NONE":
            layout.label(text=obj.shlight.bl_rna.properties["kind"].enum_items[obj.shlight.kind].name,
                         icon="SPHERE" if obj.shlight.kind == "BLOCKER" else "LIGHTPROBE_VOLUME")
            return
        layout.prop(obj.shlight, "role")
        if obj.shlight.role == "AUTO":
            role, why = auto_role(obj)
            name = obj.shlight.bl_rna.properties["resolved_role"].enum_items[role].name
            layout.label(text="%s (%s)" % (name, why), icon="DECORATE_LINKED")
        if context.selected_objects:
            layout.operator_menu_enum("shlight.set_role", "role", text="Set Role of Selected", icon="GROUP")


def _wrap(text, width):
    words, lines, cur = text.split(), [], ""
    for w in words:
        if len(cur) + len(w) + 1 > width and cur:
            lines.append(cur)
            cur = w
        else:
            cur = (cur + " " + w).strip()
    if cur:
        lines.append(cur)
    return lines


classes = (SHLIGHT_PT_main,)
