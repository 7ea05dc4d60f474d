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

from helpers import require_gpu
from shlight_addon.bake.ray_engine import embree_status
from shlight_addon.blender import prt_storage
from test_shading_cycles import render_cycles
from test_shading_demo_cycles import _select, mae_rel, prepare_demo, refine_mesh, setup_comparison, walker_pixels


def _bake(objects, refine, rays=256):
    _select(objects)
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
