"""Mesh instances (collection instances, geometry-nodes instances) in the bakes and the draw.

* A geometry-nodes instance (Instance on Points of an Object Info) of a Static box casts in the floor's PRT
  scene bake as a real box there would: the floor's open fraction beside it matches Embree rays cast from the
  floor vertices against a box built here in numpy at the instance's place (ray-traced ground truth).
* The volume bake's caster soup holds the instances (triangle count and bounds of a collection instance), and
  the probes of a volume baked around a collection instance match ray-traced truth with the box there (and not
  the floor alone).
* Each Static instance gets a scene bake of its own place, stored on its instancer: two instances of one box,
  one against a wall and one in the open, differ on the wall side as the ground truth says; moving an
  instance after the bake makes the draw report it and drop that bake.
"""
import bpy
import numpy as np
import pytest
from mathutils import Vector

from helpers import make_mesh_object, select_only
from scene_fixtures_invariance import add_crate, crate_mesh, render, to_collection_instance
from shlight_addon.bake.ray_engine import RayScene, embree_status
from shlight_addon.blender import instance_storage, prt_refined, prt_storage
from shlight_addon.blender.scene_arrays import instance_parts, static_caster_arrays
from shlight_addon.sh.basis import SQRT_4PI
from shlight_addon.sh.sampling import hemisphere_fibonacci

pytestmark = pytest.mark.skipif(not embree_status()[0], reason="embreex missing")

BOX = 0.5          # crate edge (m), standing on z = 0


def _floor(n=20, half=2.0):
    xs = np.linspace(-half, half, n + 1)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    verts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    quads = np.stack([idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]], -1).reshape(-1, 4)
    floor = make_mesh_object("Floor", verts, quads)
    floor.shlight.role = "STATIC"
    return floor


def _box_triangles(center_xy, size=BOX):
    """12 triangles of an axis-aligned box standing on z = 0 (numpy only)."""
    c = np.array([center_xy[0], center_xy[1], size / 2])
    corners = c + size / 2 * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    tris = [t for a, b, cc, d in quads for t in ((a, b, cc), (a, cc, d))]
    return corners, np.array(tris)


def _open_fraction(scene, points, rays=4096):
    """Fraction of the upper hemisphere open from each point (ray-traced ground truth)."""
    dirs = hemisphere_fibonacci(np.array([0.0, 0.0, 1.0]), rays)
    out = []
    for p in points:
        o = np.repeat(p[None] + [0, 0, 1e-4], rays, 0)
        out.append(1.0 - scene.occluded_batch(o, dirs).mean())
    return np.array(out)


def _geometry_nodes_instancer(name, source, location):
    """A one-vertex mesh object whose Geometry Nodes modifier instances ``source`` on its point."""
    ob = make_mesh_object(name, [(0.0, 0.0, 0.0)], [])
    ob.location = location
    tree = bpy.data.node_groups.new(name + " nodes", "GeometryNodeTree")
    tree.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    tree.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = tree.nodes, tree.links
    gin, gout = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    pts = nodes.new("GeometryNodeMeshToPoints")
    inst = nodes.new("GeometryNodeInstanceOnPoints")
    info = nodes.new("GeometryNodeObjectInfo")
    info.inputs["Object"].default_value = source
    links.new(gin.outputs[0], pts.inputs["Mesh"])
    links.new(pts.outputs["Points"], inst.inputs["Points"])
    links.new(info.outputs["Geometry"], inst.inputs["Instance"])
    links.new(inst.outputs["Instances"], gout.inputs[0])
    mod = ob.modifiers.new("Scatter", "NODES")
    mod.node_group = tree
    ob.shlight.role = "STATIC"
    bpy.context.view_layer.update()
    return ob


def _hidden_source():
    """The box ``Src`` (Static) in a collection excluded from the view layer (only its instances show)."""
    col = bpy.data.collections.new("Sources")
    bpy.context.scene.collection.children.link(col)
    src = add_crate("Src", (0.0, 0.0, 0.0), crate_mesh("SrcMesh", BOX), collection=col)
    bpy.context.view_layer.layer_collection.children[col.name].exclude = True
    return src


def test_geometry_nodes_instance_casts_in_the_prt_bake(blank):
    floor = _floor()
    src = _hidden_source()
    _geometry_nodes_instancer("Scatter", src, (0.6, 0.0, 0.0))
    parts, _skipped = instance_parts(bpy.context.evaluated_depsgraph_get())
    assert len(parts) == 1 and np.allclose(parts[0].vertices.min(0), [0.35, -0.25, 0.0], atol=1e-6)
    select_only([floor])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256) == {"FINISHED"}
    held = prt_refined.drawn_copy(floor) or floor.data   # the box stands on the floor: Contacts may refine it
    vis = prt_storage.read_visibility(held)
    co = np.array([v.co for v in held.vertices])
    # floor vertices beside the box (outside it, up to 0.6 m away) and far away
    dx = np.maximum(np.abs(co[:, 0] - 0.6) - BOX / 2, 0)
    dy = np.maximum(np.abs(co[:, 1]) - BOX / 2, 0)
    gap = np.hypot(dx, dy)
    near = (gap > 0.05) & (gap < 0.6) & (np.abs(co[:, 0]) < 1.8) & (np.abs(co[:, 1]) < 1.8)
    fv, ft = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float), np.array([[0, 1, 2], [0, 2, 3]])
    bv, bt = _box_triangles((0.6, 0.0))
    truth = RayScene(np.concatenate([fv, bv]), np.concatenate([ft, bt + 4]))
    expected = _open_fraction(truth, co[near])
    baked = 2.0 * vis[near, 0] / SQRT_4PI          # DC -> open fraction of the upper hemisphere
    assert expected.min() < 0.85                    # the box does shadow these vertices
    err = np.abs(baked - expected)
    assert np.mean(err) < 0.02 and np.max(err) < 0.08, (np.mean(err), np.max(err))


def test_volume_caster_soup_holds_collection_instances(blank):
    _floor()
    src = add_crate("Crate", (1.0, 0.5, 0.0), crate_mesh("CrateMesh", BOX))
    n_crate = sum(len(p.vertices) - 2 for p in src.data.polygons)
    to_collection_instance(src)
    v, t, owner, objects, _skipped = static_caster_arrays(bpy.context.scene, bpy.context.evaluated_depsgraph_get())
    assert [o.name for o in objects] == ["Floor"]
    inst = t[owner >= len(objects)]
    assert len(inst) == n_crate
    pts = v[np.unique(inst)]
    assert np.allclose(pts.min(0), [0.75, 0.25, 0.0], atol=1e-6) and np.allclose(pts.max(0), [1.25, 0.75, BOX])


def test_each_instance_bakes_its_own_place(blank):
    _floor()
    y = BOX / 2 + 0.04
    wall = make_mesh_object("Wall", [(-2, y, 0), (2, y, 0), (2, y, 2), (-2, y, 2)], [(0, 3, 2, 1)])
    wall.shlight.role = "STATIC"
    src = _hidden_source()
    a = _geometry_nodes_instancer("AtWall", src, (0.0, 0.0, 0.0))
    b = _geometry_nodes_instancer("InOpen", src, (1.2, -1.2, 0.0))
    select_only([])
    assert bpy.ops.shlight.bake_visibility(order=4, rays=256) == {"FINISHED"}
    depsgraph = bpy.context.evaluated_depsgraph_get()
    parts, _s, keys = instance_parts(depsgraph, with_keys=True)
    by_holder = {holder: (part, key) for part, (holder, key) in zip(parts, keys)}
    # the +y face's inner vertices of each instance against the ray-traced truth of its own surroundings
    fv, ft = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float), np.array([[0, 1, 2], [0, 2, 3]])
    wv, wt = np.array([[-2, y, 0], [2, y, 0], [2, y, 2], [-2, y, 2]], float), np.array([[0, 1, 2], [0, 2, 3]])
    for holder, centre in (("AtWall", (0.0, 0.0)), ("InOpen", (1.2, -1.2))):
        part, key = by_holder[holder]
        sides, _id = instance_storage.read_instance_bake(bpy.data.objects[holder], key, 4, len(part.vertices),
                                                          part.matrix)
        assert sides is not None
        coeffs = sides[0]
        local = part.vertices - [centre[0], centre[1], BOX / 2]
        face = np.isclose(local[:, 1], BOX / 2, atol=1e-6) & np.all(np.abs(local[:, [0, 2]]) < BOX / 2 - 1e-4, 1)
        assert face.sum() == 4
        bv, bt = _box_triangles(centre)
        truth = RayScene(np.concatenate([fv, wv, bv]), np.concatenate([ft, wt + 4, bt + 8]))
        pts = part.vertices[face] + [0, 1e-4, 0]
        dirs = hemisphere_fibonacci(np.array([0.0, 1.0, 0.0]), 4096)
        expected = np.array([1 - truth.occluded_batch(np.repeat(p[None], len(dirs), 0), dirs).mean() for p in pts])
        baked = 2.0 * coeffs[face, 0] / SQRT_4PI
        assert np.max(np.abs(baked - expected)) < 0.06, (holder, baked, expected)
    # moved after the bake: reported, its bake dropped
    b.location.x += 0.3
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (3.0, -4.0, 2.5)
    cam.rotation_euler = (Vector((0.5, 0.0, 0.2)) - cam.location).to_track_quat("-Z", "Y").to_euler()
    bpy.context.scene.collection.objects.link(cam)
    bpy.context.scene.camera = cam
    bpy.context.view_layer.update()
    _img, report = render(48, 32)
    assert any("InOpen: instances moved since their PRT bake" in w for w in report.warnings), report.warnings


def test_volume_bake_sees_collection_instances(blank):
    """The probes of an SH volume around a collection instance of a box (its source hidden) against ray-traced
    truth: the full-sphere open fraction at each valid probe, from Embree rays against the floor and a box built
    in numpy at the instance's place."""
    from shlight_addon.bake.probe_volume import probe_positions
    from shlight_addon.blender.volume_storage import read_grid
    from shlight_addon.sh.sampling import fibonacci_sphere
    _floor()
    src = add_crate("Crate", (0.0, 0.0, 0.0), crate_mesh("CrateMesh", BOX))
    empty = to_collection_instance(src)
    empty.location = (0.4, -0.3, 0.0)              # the instance stands away from where its source was
    bpy.context.view_layer.update()
    select_only([])
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    vol = bpy.context.view_layer.objects.active
    vol.location, vol.scale = (0.4, -0.3, 0.4), (0.6, 0.6, 0.35)
    vol.shlight.volume_resolution = (9, 9, 4)
    bpy.context.view_layer.update()
    select_only([vol])
    assert bpy.ops.shlight.bake_volume(order=4, rays=512) == {"FINISHED"}
    grid = read_grid(vol)
    pos = probe_positions(grid.matrix, grid.resolution).reshape(-1, 3)
    valid = grid.valid.reshape(-1)
    dc = grid.coeffs.reshape(-1, grid.coeffs.shape[-1])[:, 0] / SQRT_4PI
    fv, ft = np.array([[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0]], float), np.array([[0, 1, 2], [0, 2, 3]])
    bv, bt = _box_triangles((0.4, -0.3))
    truth = RayScene(np.concatenate([fv, bv]), np.concatenate([ft, bt + 4]))
    dirs = fibonacci_sphere(4096)
    expected = np.array([1 - truth.occluded_batch(np.repeat(p[None], len(dirs), 0), dirs).mean() for p in pos[valid]])
    floor_only = RayScene(fv, ft)
    without = np.array([1 - floor_only.occluded_batch(np.repeat(p[None], len(dirs), 0), dirs).mean()
                        for p in pos[valid]])
    assert valid.sum() >= 0.6 * len(valid)
    assert np.max(without - expected) > 0.1         # the box matters at the probes beside it
    err = np.abs(dc[valid] - expected)
    assert np.mean(err) < 0.5 * np.mean(np.abs(dc[valid] - without))
    assert np.mean(err) < 0.02 and np.max(err) < 0.08, (np.mean(err), np.max(err))
