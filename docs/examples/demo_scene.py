"""The bundled demo scene: the Cesium Man walker crossing the holodeck room, built headlessly.

Plain functions, no side effects at import: ``build_demo_scene()`` replaces the open file's data with
the scene and returns its parameters (object names, frame range) for the later demo steps.

Scene facts (Blender Z-up, metres, world space):

* Room ``Holodeck``: ``assets/holodeck/holodeck.obj`` is in centimetres; imported, scaled by 0.01
  and rotation + scale applied, so its mesh is in world metres with an identity matrix. Bounds
  x -0.81..7.5, y -2.5..2.5, z 0..3 (floor at z = 0). The original model is **closed** (no ray from
  its interior escapes), so the demo removes its ceiling panels (the faces at z = 3 m facing down,
  ``open_ceiling``): daylight from the courtyard sky and the sun enters from above, the walls occlude
  the low sky, and a warm point light ``Lamp`` hangs inside the room.
* Walker ``Cesium_Man`` (skinned mesh, armature ``Armature``, action ``Walk`` frames 0-48 made
  cyclic) under the glTF root ``Node_0``, parented to the empty ``Walker`` that moves linearly along
  +X on the floor (y = 0). The clip walks in place with the planted foot sliding back 0.035 m/frame
  (measured), so the empty travels ``WALK_DISTANCE`` = 1.7 m over frames 0-48 and the feet do not
  slide.
* World: Blender's bundled ``courtyard.exr`` (CC0, Poly Haven) as an Environment Texture, strength 1,
  packed into the .blend. Sun ``Sun``: strength 3 W/m^2, angle 20 degrees.
* Roles (``Object.shlight.role``): room STATIC, walker mesh DYNAMIC.
"""
import math
import os

import bpy

from _addon import select_only  # a sibling module: docs/examples is on sys.path wherever this one is imported

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
ASSETS = os.path.join(REPO, "assets")
ROOM_FILE = os.path.join("holodeck", "holodeck.obj")
WALKER_FILE = "CesiumMan_single_action.glb"

ROOM_UNIT_SCALE = 0.01      # holodeck.obj is in centimetres
ROOM_IS_CLOSED = False      # the ceiling is removed (open_ceiling) so the sky and the sun light the room
CEILING_HEIGHT = 3.0        # m: the holodeck's ceiling panels sit at this height, facing down
FRAME_START, FRAME_END, FPS = 0, 48, 24
WALK_START = (2.3, 0.0, 0.0)  # world position of the walker's root at FRAME_START (m)
WALK_DISTANCE = 1.7           # m along +X over FRAME_START..FRAME_END (matches the clip's stride)
CAMERA_LOCATION = (7.1, -2.2, 1.75)
CAMERA_TARGET = (3.0, 0.2, 0.75)
CAMERA_LENS_MM = 18.0
SUN_ANGLE_DEG = 20.0
SUN_STRENGTH = 3.0
LAMP_LOCATION = (3.6, 0.0, 2.6)
LAMP_POWER_W = 600.0
LAMP_COLOR = (1.0, 0.78, 0.55)  # warm (about 3000 K)


def courtyard_path():
    """Absolute path of Blender's bundled ``courtyard.exr`` studio-light HDRI."""
    folder = bpy.utils.system_resource("DATAFILES", path=os.path.join("studiolights", "world"))
    path = os.path.join(folder, "courtyard.exr") if folder else ""
    if not os.path.exists(path):
        raise FileNotFoundError("Blender's bundled courtyard.exr was not found (looked in %r)" % path)
    return path


def _log(progress, msg):
    if progress:
        progress(msg)




def _fcurves(action, obj=None):
    """F-curves of ``action`` (Blender 4.4+ layered actions: the slot ``obj`` uses; older: action.fcurves)."""
    try:
        from bpy_extras import anim_utils
        slots = [obj.animation_data.action_slot] if obj is not None and obj.animation_data else list(action.slots)
        curves = []
        for slot in slots:
            bag = anim_utils.action_get_channelbag_for_slot(action, slot)
            curves.extend(bag.fcurves if bag else ())
        return curves
    except (ImportError, AttributeError):
        return list(action.fcurves)


def import_room(assets=ASSETS):
    """Import the holodeck OBJ, scale to metres, apply rotation and scale; returns the object."""
    path = os.path.join(assets, ROOM_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError("demo room missing: %s" % path)
    before = set(bpy.data.objects)
    bpy.ops.wm.obj_import(filepath=path)
    new = [ob for ob in bpy.data.objects if ob not in before and ob.type == "MESH"]
    if len(new) != 1:
        raise RuntimeError("expected one mesh from %s, got %d" % (path, len(new)))
    room = new[0]
    room.name = room.data.name = "Holodeck"
    room.scale = (ROOM_UNIT_SCALE,) * 3
    select_only([room])
    bpy.ops.object.transform_apply(location=False, rotation=True, scale=True)
    room.shlight.role = "STATIC"
    return room


def import_walker(assets=ASSETS):
    """Import the walker glTF, drop the importer's bone-shape helper; returns ``(mesh, armature, root)``."""
    path = os.path.join(assets, WALKER_FILE)
    if not os.path.exists(path):
        raise FileNotFoundError("demo walker missing: %s" % path)
    before = set(bpy.data.objects)
    bpy.ops.import_scene.gltf(filepath=path)
    new = [ob for ob in bpy.data.objects if ob not in before]
    helpers = bpy.data.collections.get("glTF_not_exported")
    if helpers is not None:  # the Icosphere bone display shape: not part of the scene
        for ob in list(helpers.objects):
            if ob in new:
                new.remove(ob)
            mesh = ob.data if ob.type == "MESH" else None
            bpy.data.objects.remove(ob)
            if mesh is not None and mesh.users == 0:
                bpy.data.meshes.remove(mesh)
        bpy.data.collections.remove(helpers)
    meshes = [ob for ob in new if ob.type == "MESH"]
    arms = [ob for ob in new if ob.type == "ARMATURE"]
    if len(meshes) != 1 or len(arms) != 1:
        raise RuntimeError("expected one mesh and one armature from %s, got %d and %d"
                           % (path, len(meshes), len(arms)))
    mesh, arm = meshes[0], arms[0]
    root = arm
    while root.parent is not None:
        root = root.parent
    mesh.shlight.role = "DYNAMIC"
    return mesh, arm, root


def make_walk_cyclic(arm, frame_start=FRAME_START, frame_end=FRAME_END):
    """Give the armature's action a manual cyclic frame range and a Cycles modifier on every F-curve."""
    action = arm.animation_data.action if arm.animation_data else None
    if action is None:
        raise RuntimeError("the walker's armature has no active action")
    action.use_frame_range = True
    action.frame_start, action.frame_end = frame_start, frame_end
    action.use_cyclic = True
    for fc in _fcurves(action, arm):
        if not any(m.type == "CYCLES" for m in fc.modifiers):
            fc.modifiers.new("CYCLES")
    return action


def add_walk_path(root, start=WALK_START, distance=WALK_DISTANCE, frame_start=FRAME_START,
                  frame_end=FRAME_END):
    """Parent ``root`` to a new empty ``Walker`` keyed linearly from ``start`` to ``start + distance·x̂``."""
    walker = bpy.data.objects.new("Walker", None)
    walker.empty_display_type = "ARROWS"
    walker.empty_display_size = 0.5
    bpy.context.scene.collection.objects.link(walker)
    root.parent = walker
    root.matrix_parent_inverse.identity()
    walker.shlight.role = "IGNORE"
    for frame, x in ((frame_start, start[0]), (frame_end, start[0] + distance)):
        walker.location = (x, start[1], start[2])
        walker.keyframe_insert("location", frame=frame)
    for fc in _fcurves(walker.animation_data.action, walker):
        for kp in fc.keyframe_points:
            kp.interpolation = "LINEAR"
    return walker


def add_camera(location=CAMERA_LOCATION, target=CAMERA_TARGET, lens=CAMERA_LENS_MM):
    """A camera at ``location`` aimed at ``target`` (world, m); made the scene camera."""
    from mathutils import Vector
    cam_data = bpy.data.cameras.new("Camera")
    cam_data.lens = lens
    cam_data.clip_start, cam_data.clip_end = 0.05, 100.0
    cam = bpy.data.objects.new("Camera", cam_data)
    bpy.context.scene.collection.objects.link(cam)
    cam.location = location
    cam.rotation_euler = (Vector(target) - Vector(location)).to_track_quat("-Z", "Y").to_euler()
    cam.shlight.role = "IGNORE"
    bpy.context.scene.camera = cam
    return cam


def add_world(strength=1.0):
    """World = bundled courtyard.exr as an Environment Texture (packed) into Background(strength)."""
    world = bpy.data.worlds.new("Courtyard")
    if world.node_tree is None:  # Blender < 5.0 (5.0 gives every new world a node tree)
        world.use_nodes = True
    nodes, links = world.node_tree.nodes, world.node_tree.links
    nodes.clear()
    env = nodes.new("ShaderNodeTexEnvironment")
    env.image = bpy.data.images.load(courtyard_path(), check_existing=True)
    env.image.pack()
    bg = nodes.new("ShaderNodeBackground")
    bg.inputs["Strength"].default_value = strength
    out = nodes.new("ShaderNodeOutputWorld")
    links.new(env.outputs["Color"], bg.inputs["Color"])
    links.new(bg.outputs["Background"], out.inputs["Surface"])
    env.location, bg.location, out.location = (-400, 0), (-100, 0), (150, 0)
    bpy.context.scene.world = world
    return world


def open_ceiling(room, height=CEILING_HEIGHT):
    """Delete the ceiling panels (faces near ``height`` whose normal points down); returns how many."""
    import bmesh
    bm = bmesh.new()
    bm.from_mesh(room.data)
    ceiling = [f for f in bm.faces
               if f.calc_center_median().z > height - 0.05 and f.normal.z < -0.9]
    bmesh.ops.delete(bm, geom=ceiling, context="FACES")
    bm.to_mesh(room.data)
    bm.free()
    room.data.update()
    return len(ceiling)


def add_lights(room_closed=ROOM_IS_CLOSED):
    """The sun (angle >= 15 degrees) and a warm point lamp inside the room."""
    sun_data = bpy.data.lights.new("Sun", "SUN")
    sun_data.energy = SUN_STRENGTH
    sun_data.angle = math.radians(SUN_ANGLE_DEG)
    sun = bpy.data.objects.new("Sun", sun_data)
    sun.rotation_euler = (math.radians(40.0), 0.0, math.radians(35.0))
    sun.location = (3.5, 0.0, 6.0)
    bpy.context.scene.collection.objects.link(sun)
    sun.shlight.role = "IGNORE"
    lamp = None
    if True:  # the demo always has the warm lamp (issue 9), closed room or not
        lamp_data = bpy.data.lights.new("Lamp", "POINT")
        lamp_data.energy = LAMP_POWER_W
        lamp_data.color = LAMP_COLOR
        lamp_data.shadow_soft_size = 0.25
        lamp = bpy.data.objects.new("Lamp", lamp_data)
        lamp.location = LAMP_LOCATION
        bpy.context.scene.collection.objects.link(lamp)
        lamp.shlight.role = "IGNORE"
    return sun, lamp


def setup_render(scene, resolution=(960, 540)):
    """Workbench, textured studio lighting, frame range FRAME_START..FRAME_END at FPS."""
    scene.frame_start, scene.frame_end = FRAME_START, FRAME_END
    scene.render.fps, scene.render.fps_base = FPS, 1.0
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = resolution
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
    shading = scene.display.shading
    shading.light = "STUDIO"
    shading.color_type = "TEXTURE"
    shading.show_shadows = True
    shading.show_cavity = True


def build_demo_scene(assets=ASSETS, progress=print, reset=True):
    """Build the demo scene in the current Blender session (headless is fine).

    ``reset`` first empties the file with ``read_homefile(use_empty=True)`` (registered add-ons stay).
    Returns a dict: ``room``, ``walker`` (the skinned mesh), ``armature``, ``walker_root`` (the moving
    empty), ``camera``, ``sun``, ``lamp`` (the warm point light), ``action``, ``frame_start``,
    ``frame_end``, ``fps``, ``room_closed``, ``world``, ``world_image`` (path of courtyard.exr).
    """
    if reset:
        bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    _log(progress, "demo scene: importing the holodeck room (cm -> m)")
    room = import_room(assets)
    if not ROOM_IS_CLOSED:
        removed = open_ceiling(room)
        _log(progress, "demo scene: removed %d ceiling panels so daylight enters" % removed)
    _log(progress, "demo scene: importing the Cesium Man walker")
    mesh, arm, root = import_walker(assets)
    _log(progress, "demo scene: cyclic walk, path along +X (%.2f m over frames %d-%d)"
         % (WALK_DISTANCE, FRAME_START, FRAME_END))
    action = make_walk_cyclic(arm)
    walker = add_walk_path(root)
    _log(progress, "demo scene: camera, courtyard world, sun and warm lamp")
    cam = add_camera()
    world = add_world(1.0)
    sun, lamp = add_lights(ROOM_IS_CLOSED)
    setup_render(scene)
    scene.frame_set(FRAME_START)
    return {
        "room": room.name, "walker": mesh.name, "armature": arm.name, "walker_root": walker.name,
        "camera": cam.name, "sun": sun.name, "lamp": lamp.name if lamp else None, "action": action.name,
        "frame_start": FRAME_START, "frame_end": FRAME_END, "fps": FPS, "room_closed": ROOM_IS_CLOSED,
        "world": world.name, "world_image": courtyard_path(),
    }
