"""Per-object (``Object.shlight``) and per-scene (``Scene.shlight``) settings.

Roles decide who shadows whom (see docs/architecture.md, "Who shadows whom"):
AUTO (the default: resolved by :func:`.roles.resolved_role`, the one reader of roles), STATIC (a room: PRT
receiver, caster for PRT and volumes), STATIC_MOVING (a car: self PRT, volume receiver, sphere caster),
DYNAMIC (a walker: volume receiver, sphere caster), IGNORE (not involved).
Object kinds mark the add-on's own empties: BLOCKER (a sphere proxy) and VOLUME (an SH probe grid).
"""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, IntVectorProperty,
                       PointerProperty, StringProperty)

from .ops_spheres import set_spheres_shown
from .roles import RESOLVED_ROLE_ITEMS, ROLE_ITEMS, resolved_role


def _get_resolved_role(self):
    role = resolved_role(self.id_data)
    return next(item[-1] for item in RESOLVED_ROLE_ITEMS if item[0] == role)


KIND_ITEMS = (
    ("NONE", "None", "An ordinary object"),
    ("BLOCKER", "Shadow Sphere", "A sphere (empty, sphere display, size = radius) that casts soft shadows"),
    ("VOLUME", "SH Volume", "An empty whose box holds a grid of visibility probes"),
)

EXP_ITEMS = (
    ("HDE", "Accurate", "Scaling and squaring with SH products, then a linear step at a small norm (HDE)"),
    ("OL", "Fast", "One optimal-linear step (OL): less accurate where many large spheres overlap"),
)

DISPLAY_ITEMS = (
    ("SHADED", "Shaded", "Albedo times the shadowed lighting"),
    ("VISIBILITY", "Visibility", "Visibility alone (an ambient-occlusion look)"),
)

LIGHT_MODEL_ITEMS = (
    ("CAPS", "Sharp", "Suns and 64 sky cells lit per pixel, each as a small cap against a sharpened visibility "
                      "(Caps): crisper sun shadows, closest to Cycles"),
    ("SH", "Soft", "Suns and sky projected to spherical harmonics and integrated by the SH triple product: "
                   "softer, faster"),
)


def _tag_redraw(self, context):
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == "VIEW_3D":
            area.tag_redraw()


class SHLIGHT_PG_object(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLE_ITEMS, default="AUTO",
                       description="How this object takes part in SH shadowing", update=_tag_redraw)
    resolved_role: EnumProperty(name="Resolved Role", items=RESOLVED_ROLE_ITEMS, get=_get_resolved_role,
                                description="The role this object plays: its Role, or what Auto chose")
    kind: EnumProperty(name="Kind", items=KIND_ITEMS, default="NONE",
                       description="Marks SH Light's own empties (Shadow Spheres, SH Volumes)")
    # Shadow Spheres
    opacity: FloatProperty(name="Opacity", default=1.0, min=0.0, max=1.0, subtype="FACTOR",
                           description="1 = opaque; below 1 the sphere lets light through "
                                       "(visibility 1 - opacity x the sphere's cap)", update=_tag_redraw)
    blocker_enabled: BoolProperty(name="Casts Shadows", default=True,
                                  description="This Shadow Sphere casts shadows", update=_tag_redraw)
    proxy_source: StringProperty(name="Fitted To", default="",
                                 description="Name of the object this Shadow Sphere was fitted to")
    # SH Volumes
    volume_resolution: IntVectorProperty(name="Resolution", size=3, default=(8, 8, 4), min=2, max=128,
                                         description="Probes per axis")
    volume_use_spacing: BoolProperty(name="Use Spacing", default=False,
                                     description="Derive the resolution from a probe spacing")
    volume_spacing: FloatProperty(name="Spacing", default=0.5, min=0.01, unit="LENGTH",
                                  description="Distance between probes (when Use Spacing is on)")
    volume_rays: IntProperty(name="Rays per Probe", default=256, min=16, max=4096,
                             description="Rays traced from each probe of this volume")


def _show_spheres_update(self, context):
    set_spheres_shown(self.show_spheres)
    _tag_redraw(self, context)


class SHLIGHT_PG_scene(bpy.types.PropertyGroup):
    order: IntProperty(name="SH Order", default=4, min=2, max=4, update=_tag_redraw,
                       description="Detail of the soft shadows: spherical-harmonic bands 0..order-1 (order^2 "
                                   "coefficients); bakes and volumes are made at this order")
    shadow_strength: FloatProperty(name="Shadow Strength", default=1.0, min=0.0, max=1.0, subtype="FACTOR",
                                   update=_tag_redraw,
                                   description="How dark the shadows get: 1 = fully shadowed, 0 = no shadows "
                                               "(the picture is mixed towards the unshadowed one)")
    exp_method: EnumProperty(name="Sphere Shadows", items=EXP_ITEMS, default="HDE", update=_tag_redraw,
                             description="How the Shadow Spheres' shadows are combined (exponentiation of "
                                         "their summed log visibility)")
    display_mode: EnumProperty(name="Display", items=DISPLAY_ITEMS, default="SHADED", update=_tag_redraw,
                               description="What the SH shading shows")
    light_model: EnumProperty(name="Sun and Sky", items=LIGHT_MODEL_ITEMS, default="CAPS", update=_tag_redraw,
                              description="How the world and the suns are lit against the visibility")
    skin_on_gpu: BoolProperty(name="GPU Skinning", default=True, update=_tag_redraw,
                              description="Bend characters deformed by one Armature modifier on the graphics card "
                                          "instead of reading their deformed mesh every frame (the same picture; "
                                          "the viewport panel says which characters qualify)")
    viewport_enabled: BoolProperty(name="SH Shadows in Viewport", default=False, update=_tag_redraw,
                                   description="Draw receivers with SH soft shadows in the 3D viewport "
                                               "(Solid or Material Preview shading)")
    bake_rays: IntProperty(name="Rays per Vertex", default=256, min=16, max=4096,
                           description="Rays traced from each vertex by a visibility bake")
    sphere_count: IntProperty(name="Spheres", default=24, min=1, max=1024,
                              description="Number of Shadow Spheres to fit")
    sphere_seed: IntProperty(name="Seed", default=0, min=0, description="Random seed of the sphere fit")
    show_spheres: BoolProperty(name="Show Shadow Spheres", default=True, update=_show_spheres_update,
                               description="Show the Shadow Spheres in the viewport (hidden ones still cast)")
    show_probes: BoolProperty(name="Show Probes", default=False, update=_tag_redraw,
                              description="Overlay each volume probe as a small sphere shaded by its visibility")


classes = (SHLIGHT_PG_object, SHLIGHT_PG_scene)


def register_extra():
    bpy.types.Object.shlight = PointerProperty(type=SHLIGHT_PG_object)
    bpy.types.Scene.shlight = PointerProperty(type=SHLIGHT_PG_scene)


def unregister_extra():
    for owner in (bpy.types.Object, bpy.types.Scene):
        if hasattr(owner, "shlight"):
            del owner.shlight
