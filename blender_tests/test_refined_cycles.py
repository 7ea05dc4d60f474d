"""Refined PRT bakes (issue 19) against Cycles, direct light only.

(a) The demo room as it comes (2,085 vertices, large faces), baked with the defaults (refined copy), against
    the same room with every edge split to 0.25 m first and baked per vertex (what the demo did before):
    one Cycles render serves both (the split changes the mesh, not its shape).
(b) A stepped terrain of 1 m blocks under a sun and a sky: the refined bake, a per-vertex bake as it
    comes, and a per-vertex bake of a copy with every edge split to 0.25 m.
Metric: mean absolute error over pixels both cover, relative to Cycles' mean pixel
(``test_shading_demo_cycles.mae_rel``).
"""
import bpy
import numpy as np

from helpers import require_gpu, select_only
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.blender import prt_storage
from test_shading_cycles import render_cycles
from test_shading_demo_cycles import mae_rel, prepare_demo, refine_mesh, setup_comparison, walker_pixels


def _bake(objects, refine, rays=256):
    select_only(objects)
    assert bpy.ops.shlight.bake_visibility(order=4, rays=rays, refine=refine) == {"FINISHED"}


def test_demo_room_refined_matches_the_edge_split_bake(blank, tmp_path):
    """The room baked as it comes with the defaults is within 1 point of the 0.25 m edge-split per-vertex bake."""
    require_gpu()
    ok, why = embree_status()
    assert ok, why
    info = prepare_demo(max_edge=1e9)                # no edge splitting: the room as it comes
    room = bpy.data.objects[info["room"]]
    assert info["room_vertices"] == len(room.data.vertices) == 2085
    _bake([room], refine=True)                      # the panel's Bake Scene, default settings
    copy = room.data.shl_refined
    assert copy is not None and prt_storage.bake_status(room, 4)[0]
    meshes = setup_comparison(info)
    scene = bpy.context.scene
    cyc = render_cycles(scene, str(tmp_path / "demo.exr"), samples=64, seed=0)
    own = walker_pixels(info, 160, 90)
    refined = mae_rel(scene, cyc, 4, own, light_model="CAPS")[0]
    as_is_vertices = len(room.data.vertices)
    refined_vertices = len(copy.vertices)
    split_vertices = refine_mesh(room, 0.25)
    _bake([room], refine=False)
    assert room.data.shl_refined is None                # a per-vertex bake replaces the copy
    split = mae_rel(scene, cyc, 4, own, light_model="CAPS")[0]
    print("demo room vs Cycles 64 spp: refined %.4f (%d -> %d vertices), 0.25 m edge split per vertex %.4f "
          "(%d vertices)" % (refined, as_is_vertices, refined_vertices, split, split_vertices))
    assert len(meshes) == 24
    assert refined <= split + 0.01, (refined, split)


def blocky_terrain(n=10, seed=4):
    """A stepped terrain of 1 m cubes on an ``n`` x ``n`` grid (columns 1 to 3 cubes high), one mesh with flat
    faces, as imported: every edge 1 m."""
    from helpers import make_mesh_object
    rng = np.random.default_rng(seed)
    steps = 1 + ((np.arange(n)[:, None] // 2 + np.arange(n)[None, :] // 3) % 3)
    steps = np.clip(steps + (rng.random((n, n)) < 0.15), 1, 3)
    cube_v = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    cube_f = np.array([(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    verts, faces = [], []
    for i in range(n):
        for j in range(n):
            for k in range(int(steps[i, j])):
                faces.append(cube_f + len(verts) * 8)
                verts.append(cube_v + [i - n / 2, j - n / 2, k])
    return make_mesh_object("Terrain", np.concatenate(verts), np.concatenate(faces))


def terrain_scene(width=160, height=90):
    from demo_reference import white_diffuse
    scene = bpy.context.scene
    terrain = blocky_terrain()
    terrain.shlight.role = "STATIC"
    terrain.data.materials.append(white_diffuse())
    world = bpy.data.worlds.new("Sky")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.25, 0.3, 0.35, 1)
    scene.world = world
    sun = bpy.data.objects.new("Sun", bpy.data.lights.new("Sun", "SUN"))
    sun.data.energy = 2.5
    sun.data.angle = np.radians(15.0)
    sun.rotation_euler = (0.75, 0.3, 0.4)
    scene.collection.objects.link(sun)
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    cam.location = (1.0, -11.0, 9.0)
    cam.rotation_euler = (np.radians(50), 0, np.radians(5))
    scene.collection.objects.link(cam)
    scene.camera = cam
    scene.render.resolution_x, scene.render.resolution_y = width, height
    scene.render.resolution_percentage = 100
    scene.view_settings.view_transform = "Standard"
    return terrain


def test_blocky_terrain_refined_matches_the_edge_split_bake(blank, tmp_path):
    """The refined bake of the terrain as it comes is within 1 point of a per-vertex bake of a 0.25 m edge-split
    copy and at least 2 points better than a per-vertex bake as it comes, with fewer vertices (memory) than the
    split copy (bake times: ``benchmarks/bench_bake.py``)."""
    require_gpu()
    ok, why = embree_status()
    assert ok, why
    terrain = terrain_scene()
    scene = bpy.context.scene
    cyc = render_cycles(scene, str(tmp_path / "terrain.exr"), samples=64, seed=0)
    n_as_is = len(terrain.data.vertices)
    _bake([terrain], refine=True)
    copy = terrain.data.shl_refined
    assert copy is not None
    refined = mae_rel(scene, cyc, 4, light_model="CAPS")[0]
    refined_vertices, refined_s = len(copy.vertices), prt_storage.read_meta(copy)["seconds"]
    from shlight_addon.blender.prt_refined import memory_bytes
    refined_mb = memory_bytes(refined_vertices, len(copy.polygons), 4, len(copy.uv_layers)) / 2 ** 20
    _bake([terrain], refine=False)
    assert terrain.data.shl_refined is None
    as_is = mae_rel(scene, cyc, 4, light_model="CAPS")[0]
    split_vertices = refine_mesh(terrain, 0.25)
    _bake([terrain], refine=False)
    split = mae_rel(scene, cyc, 4, light_model="CAPS")[0]
    split_s = prt_storage.read_meta(terrain.data)["seconds"]
    nt = len(terrain.data.polygons)
    split_mb = memory_bytes(split_vertices, nt, 4, len(terrain.data.uv_layers)) / 2 ** 20
    print("blocky terrain vs Cycles 64 spp: refined %.4f (%d vertices, %.1f MB, %.2f s), per vertex as it comes "
          "%.4f (%d vertices), per vertex split to 0.25 m %.4f (%d vertices, %.1f MB, %.2f s)"
          % (refined, refined_vertices, refined_mb, refined_s, as_is, n_as_is, split, split_vertices, split_mb,
             split_s))
    assert refined <= split + 0.01, (refined, split)
    assert refined <= as_is - 0.02, (refined, as_is)
    assert refined_vertices < split_vertices and refined_mb < split_mb
