"""The "SH Light" submenu of the 3D viewport's Object menu: every shlight operator, so F3 search finds them.

Object > SH Light > Set Role, Bake Visibility (Scene / Self), Add SH Volume, Bake SH Volumes, Fit / Clear /
Show / Hide Shadow Spheres, Render SH Preview.
"""
import bpy


class SHLIGHT_MT_object(bpy.types.Menu):
    bl_idname = "SHLIGHT_MT_object"
    bl_label = "SH Light"

    def draw(self, context):
        layout = self.layout
        layout.operator_menu_enum("shlight.set_role", "role", icon="GROUP")
        layout.separator()
        op = layout.operator("shlight.bake_visibility", text="Bake Visibility (Scene)", icon="SCENE_DATA")
        refine = context.scene.shl_refine.enabled
        op.mode, op.refine = "SCENE", refine
        op = layout.operator("shlight.bake_visibility", text="Bake Visibility (Self)", icon="OBJECT_DATA")
        op.mode, op.refine = "SELF", refine
        layout.separator()
        layout.operator("shlight.add_volume", icon="ADD")
        layout.operator("shlight.bake_volume", icon="LIGHTPROBE_VOLUME")
        layout.separator()
        layout.operator("shlight.fit_spheres", icon="MESH_UVSPHERE")
        layout.operator("shlight.clear_spheres", icon="TRASH")
        layout.operator("shlight.show_spheres", text="Show Shadow Spheres", icon="HIDE_OFF").show = True
        layout.operator("shlight.show_spheres", text="Hide Shadow Spheres", icon="HIDE_ON").show = False
        layout.separator()
        layout.operator("shlight.render_preview", icon="RENDER_STILL")


def draw_object_menu(self, context):
    self.layout.separator()
    self.layout.menu(SHLIGHT_MT_object.bl_idname, icon="LIGHT_SUN")


classes = (SHLIGHT_MT_object,)


def register_extra():
    unregister_extra()
    bpy.types.VIEW3D_MT_object.append(draw_object_menu)


def unregister_extra():
    menu = getattr(bpy.types, "VIEW3D_MT_object", None)
    if menu is not None:
        menu.remove(draw_object_menu)
