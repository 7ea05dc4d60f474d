"""Per-object (``Object.shlight``) and per-scene (``Scene.shlight``) settings.

Roles decide who shadows whom (see docs/architecture.md, "Who shadows whom"):
STATIC (a room: PRT receiver, caster for PRT and volumes), STATIC_MOVING (a car: self PRT, volume
receiver, sphere caster), DYNAMIC (a walker: volume receiver, sphere caster), IGNORE (not involved).
Object kinds mark the add-on's own empties: BLOCKER (a sphere proxy) and VOLUME (an SH probe grid).
"""
import bpy
from bpy.props import (BoolProperty, EnumProperty, FloatProperty, IntProperty, IntVectorProperty,
                       PointerProperty, StringProperty)

ROLE_ITEMS = (
    ("STATIC", "Static", "Never moves: receives baked PRT visibility, casts into PRT bakes and volumes"),
    ("STATIC_MOVING", "Static moving", "Rigid and moving (a car, a door): self PRT bake, lit through volumes, "
                                       "casts through sphere proxies"),
    ("DYNAMIC", "Dynamic", "Deforming or animated (a walker): lit through volumes, casts through sphere proxies"),
    ("IGNORE", "Ignore", "Neither casts nor receives shlight shadows"),
)

KIND_ITEMS = (
    ("NONE", "None", "An ordinary object"),
    ("BLOCKER", "Sphere blocker", "A sphere proxy (empty, sphere display, size = radius) that casts log-SH shadows"),
    ("VOLUME", "SH volume", "An empty whose box holds a grid of SH visibility probes"),
)

EXP_ITEMS = (
    ("HDE", "HDE (accurate)", "Scaling and squaring with triple products, then optimal-linear at a small norm"),
    ("OL", "OL (fast)", "Optimal linear approximation only: one step, less accurate with many large blockers"),
)

DISPLAY_ITEMS = (
    ("SHADED", "Shaded", "Albedo times SH-shadowed lighting"),
    ("VISIBILITY", "Visibility", "Visibility alone (an ambient-occlusion look)"),
)


def _tag_redraw(self, context):
    screen = getattr(context, "screen", None)
    for area in (screen.areas if screen else ()):
        if area.type == "VIEW_3D":
            area.tag_redraw()


class SHLIGHT_PG_object(bpy.types.PropertyGroup):
    role: EnumProperty(name="Role", items=ROLE_ITEMS, default="STATIC",
                       description="How this object takes part in SH shadowing", update=_tag_redraw)
    kind: EnumProperty(name="Kind", items=KIND_ITEMS, default="NONE",
                       description="Marks shlight's own empties (sphere blockers, SH volumes)")
    # sphere blockers
    opacity: FloatProperty(name="Opacity", default=1.0, min=0.0, max=1.0, subtype="FACTOR",
                           description="1 = opaque blocker; below 1 the sphere lets light through "
                                       "(visibility 1 - opacity * cap)", update=_tag_redraw)
    blocker_enabled: BoolProperty(name="Cast", default=True,
                                  description="This sphere casts SH shadows", update=_tag_redraw)
    proxy_source: StringProperty(name="Fitted to", default="",
                                 description="Name of the object this sphere proxy was fitted to")
    # SH volumes
    volume_resolution: IntVectorProperty(name="Resolution", size=3, default=(8, 8, 4), min=2, max=128,
                                         description="Probes per axis")
    volume_use_spacing: BoolProperty(name="Use spacing", default=False,
                                     description="Derive the resolution from a probe spacing in metres")
    volume_spacing: FloatProperty(name="Spacing", default=0.5, min=0.01, unit="LENGTH",
                                  description="Distance between probes (when Use spacing is on)")
    volume_rays: IntProperty(name="Rays", default=256, min=16, max=4096, description="Rays per probe")
    volume_order: IntProperty(name="Order", default=4, min=2, max=6, description="SH order of the probes")


class SHLIGHT_PG_scene(bpy.types.PropertyGroup):
    order: IntProperty(name="Shading order", default=4, min=2, max=4,
                       description="SH order used by the shader (bands 0..order-1)", update=_tag_redraw)
    exp_method: EnumProperty(name="Exponentiation", items=EXP_ITEMS, default="HDE",
                             description="How the summed log visibility of the spheres is exponentiated",
                             update=_tag_redraw)
    display_mode: EnumProperty(name="Display", items=DISPLAY_ITEMS, default="SHADED", update=_tag_redraw)
    light_model: EnumProperty(
        name="Distant light", default="CAPS", update=_tag_redraw,
        items=(("CAPS", "Caps", "Suns and 64 world cells lit per pixel as caps with sharpened static "
                "visibility: crisper sun shadows, closest to Cycles"),
               ("SH", "SH", "Suns and world projected to SH and integrated by the triple product: "
                "softer, faster")),
        description="How the world and the suns are integrated against the visibility")
    viewport_enabled: BoolProperty(name="SH shadows in viewport", default=False,
                                   description="Draw receivers with SH soft shadows in the 3D viewport",
                                   update=_tag_redraw)
    bake_order: IntProperty(name="Bake order", default=4, min=2, max=6,
                            description="SH order of PRT visibility bakes (K = order^2 coefficients)")
    bake_rays: IntProperty(name="Rays", default=256, min=16, max=4096,
                           description="Rays per vertex for PRT visibility bakes")
    sphere_count: IntProperty(name="Spheres", default=24, min=1, max=1024,
                              description="Number of sphere proxies to fit")
    sphere_seed: IntProperty(name="Seed", default=0, min=0, description="Random seed of the sphere fit")
    show_spheres: BoolProperty(name="Show spheres", default=True, description="Show sphere proxies in the viewport")
    show_probes: BoolProperty(name="Show probes", default=False,
                              description="Overlay each volume probe as a small sphere shaded by its visibility")


classes = (SHLIGHT_PG_object, SHLIGHT_PG_scene)


def register_extra():
    bpy.types.Object.shlight = PointerProperty(type=SHLIGHT_PG_object)
    bpy.types.Scene.shlight = PointerProperty(type=SHLIGHT_PG_scene)


def unregister_extra():
    for owner in (bpy.types.Object, bpy.types.Scene):
        if hasattr(owner, "shlight"):
            del owner.shlight
