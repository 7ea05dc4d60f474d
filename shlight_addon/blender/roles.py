"""The one place that says which role an object plays (docs/architecture.md, "Who shadows whom").

``Object.shlight.role`` is what the user chose; everything that decides who shadows whom reads
:func:`resolved_role` instead, which turns the default ``AUTO`` into a concrete role from what the object
is:

* ``DYNAMIC``: deformed by an armature (modifier or armature parent), shape keys, animated mesh data,
  modifiers with animated or driven settings, or a time-dependent modifier (cloth, soft body, wave, ...);
* ``STATIC_MOVING``: otherwise, when its transform moves: animated or driven location / rotation / scale,
  constraints, an active rigid body, or a parent (object or bone) that moves;
* ``STATIC``: everything else with geometry;
* ``IGNORE``: cameras, lights and other objects without surfaces, and shlight's own empties.
"""
import bpy

from . import compat

#: the numbers are stored in .blend files: STATIC..IGNORE keep the numbers they had before AUTO existed
ROLE_ITEMS = (
    ("AUTO", "Auto", "Chosen from what the object is: Dynamic when an armature, shape keys or animated "
                     "modifiers deform it, Static Moving when only its transform is animated, Static otherwise; "
                     "cameras and lights are ignored", 4),
    ("STATIC", "Static", "Never moves: receives baked visibility, casts into visibility bakes and volumes", 0),
    ("STATIC_MOVING", "Static Moving", "Rigid and moving (a car, a door): bakes its own shadows (Bake Self), "
                                       "lit through volumes, casts through Shadow Spheres", 1),
    ("DYNAMIC", "Dynamic", "Deforming (a walker): lit through volumes, casts through Shadow Spheres", 2),
    ("IGNORE", "Ignore", "Neither casts nor receives SH Light shadows", 3),
)

#: what AUTO resolves to (the read-only ``Object.shlight.resolved_role``), numbered as in ROLE_ITEMS
RESOLVED_ROLE_ITEMS = tuple(item for item in ROLE_ITEMS if item[0] != "AUTO")

RESOLVED_ROLES = ("STATIC", "STATIC_MOVING", "DYNAMIC", "IGNORE")

#: object types that never receive or cast
NO_SURFACE_TYPES = frozenset(("CAMERA", "LIGHT", "LIGHT_PROBE", "LIGHTPROBE", "SPEAKER", "ARMATURE", "EMPTY",
                              "LATTICE"))

#: modifiers whose result changes with the frame by themselves
TIME_MODIFIERS = frozenset(("CLOTH", "SOFT_BODY", "WAVE", "OCEAN", "FLUID", "DYNAMIC_PAINT", "EXPLODE",
                            "MESH_CACHE", "MESH_SEQUENCE_CACHE", "PARTICLE_SYSTEM", "COLLISION"))

_TRANSFORM_PATHS = ("location", "rotation_euler", "rotation_quaternion", "rotation_axis_angle", "scale",
                    "delta_location", "delta_rotation_euler", "delta_rotation_quaternion", "delta_scale",
                    "matrix_world", "matrix_basis")


def _animated_paths(id_data):
    """Data paths of the F-curves and drivers of an ID (its action's slot, NLA strips, drivers)."""
    ad = getattr(id_data, "animation_data", None)
    if ad is None:
        return []
    paths = [d.data_path for d in ad.drivers]
    actions = [(ad.action, compat.action_slot(ad))]
    for track in ad.nla_tracks:
        if not track.mute:
            actions += [(s.action, compat.action_slot(s)) for s in track.strips if not s.mute]
    for action, slot in actions:
        if action is None:
            continue
        paths += [fc.data_path for fc in compat.action_fcurves(action, slot)]
    return paths


def _deform_reason(obj, paths):
    for mod in obj.modifiers:
        if not mod.show_viewport:
            continue
        if mod.type == "ARMATURE" and mod.object is not None:
            return "armature %s" % mod.object.name
        if mod.type in TIME_MODIFIERS:
            return "%s modifier" % mod.name
    if obj.parent is not None and obj.parent_type == "ARMATURE":
        return "armature parent %s" % obj.parent.name
    data = obj.data
    keys = getattr(data, "shape_keys", None)
    if keys is not None and len(keys.key_blocks) > 1:
        return "shape keys"
    if any(p.startswith("modifiers[") for p in paths):
        return "animated modifiers"
    if data is not None and _animated_paths(data):
        return "animated mesh data"
    return None


def _moves(obj, paths, depth=0):
    """Why ``obj``'s transform changes over time (animation, drivers, constraints, rigid body, parent), or None."""
    if any(p in _TRANSFORM_PATHS for p in paths):
        return "animated transform"
    if any(c.enabled if hasattr(c, "enabled") else not c.mute for c in obj.constraints):
        return "constraints"
    body = getattr(obj, "rigid_body", None)
    if body is not None and body.type == "ACTIVE":
        return "rigid body"
    parent = obj.parent
    if parent is None or depth > 32:
        return None
    if obj.parent_type == "BONE" and parent.type == "ARMATURE" and (_animated_paths(parent) or
                                                                   getattr(parent.pose, "bones", None) and
                                                                   any(b.constraints for b in parent.pose.bones)):
        return "bone parent %s" % parent.name
    if _moves(parent, _animated_paths(parent), depth + 1):
        return "moving parent %s" % parent.name
    return None


def auto_role(obj):
    """``(role, reason)`` that ``AUTO`` resolves to for ``obj`` (reason: a few words for the panel)."""
    if obj.shlight.kind != "NONE":
        return "IGNORE", "shlight's own empty"
    if obj.type in NO_SURFACE_TYPES:
        return "IGNORE", "no surfaces (%s)" % obj.type.lower().replace("_", " ")
    paths = _animated_paths(obj)
    why = _deform_reason(obj, paths)
    if why:
        return "DYNAMIC", why
    why = _moves(obj, paths)
    if why:
        return "STATIC_MOVING", why
    return "STATIC", "does not move"


def resolved_role(obj):
    """The concrete role of ``obj`` (one of :data:`RESOLVED_ROLES`): its own role, or :func:`auto_role`."""
    role = obj.shlight.role
    if role != "AUTO":
        return role
    return auto_role(obj)[0]


# -- the Set Role operator ------------------------------------------------------------------------------

def _role_targets(context):
    return [o for o in getattr(context, "selected_objects", None) or () if o.shlight.kind == "NONE"]


class SHLIGHT_OT_set_role(bpy.types.Operator):
    """Set the SH Light role of every selected object"""

    bl_idname = "shlight.set_role"
    bl_label = "Set Role"
    bl_options = {"REGISTER", "UNDO"}

    role: bpy.props.EnumProperty(name="Role", items=ROLE_ITEMS, default="AUTO")

    @classmethod
    def poll(cls, context):
        if not _role_targets(context):
            cls.poll_message_set("Select the objects whose role to set (Shadow Spheres and SH Volumes have no role)")
            return False
        return True

    def execute(self, context):
        targets = _role_targets(context)
        for obj in targets:
            obj.shlight.role = self.role
        name = self.properties.bl_rna.properties["role"].enum_items[self.role].name
        self.report({"INFO"}, "Role %s set on %d object%s" % (name, len(targets), "" if len(targets) == 1 else "s"))
        return {"FINISHED"}


classes = (SHLIGHT_OT_set_role,)
