"""Refinement at contacts (``refine_steps(seeds=)``, ``prt_refined`` Contacts) and winding-independent refined copies.

* Core, against an analytic field: a fine grid (10 cm cells, no edge over Max Edge) whose field has a sharp step
  everywhere along a line; with seeds on a few vertices only the triangles with a seed corner are refined (every
  refined triangle's parent has a seed corner), and there the interpolation error of the step drops against the
  per-vertex grid; without seeds the whole line is refined.
* Blender: the corner-split mesh a refined copy starts from, and its bake axes, are the same whatever the faces'
  winding (flat shading: each face's corner normals follow its winding).
* Panel: an instancer says how many instances it holds bakes of, and how many on refined copies.
"""
import bpy
import numpy as np

from helpers import select_only
from scene_fixtures_twosided import box_mesh, flip_random_half, grid_mesh, set_flat
from shlight_addon.bake.refine import RefineOptions, refine_steps
from shlight_addon.blender import instance_storage, prt_refined


def _grid(n=21, size=2.0):
    xs = np.linspace(-size / 2, size / 2, n)
    x, y = np.meshgrid(xs, xs, indexing="ij")
    pts = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), tris


def step_field(points):
    """Open (1) for x > 0.03, else 0.2: a shadow edge between grid lines, in open-hemisphere units."""
    v = np.where(points[:, 0] > 0.03, 1.0, 0.2)
    return np.sqrt(2 * np.pi) * v[:, None]


def _run(seeds, options):
    pts, nrm, tris = _grid()
    gen = refine_steps(pts, nrm, tris, step_field(pts), options, seeds=seeds)
    try:
        request = next(gen)
        while True:
            request = gen.send(step_field(request[1]))
    except StopIteration as stop:
        return pts, tris, stop.value


def _step_error(mesh, y_lo, y_hi):
    """Mean |interpolated - field| over the step's band x in [-0.05, 0.1], y in [y_lo, y_hi] (centroid samples)."""
    c = mesh.points[mesh.triangles].mean(axis=1)
    band = (c[:, 0] > -0.05) & (c[:, 0] < 0.1) & (c[:, 1] > y_lo) & (c[:, 1] < y_hi)
    interp = mesh.coeffs[mesh.triangles][band].mean(axis=1)
    return float(np.abs(interp - step_field(c[band])).mean() / np.sqrt(2 * np.pi))


def test_seeds_refine_only_the_faces_at_them():
    options = RefineOptions(max_edge=1.0, min_edge=0.3, min_edge_fraction=0.3, tolerance=0.06)
    pts, tris, plain = _run(None, RefineOptions(max_edge=1.0, min_edge=0.3))
    assert plain.levels == 0 and len(plain.points) == len(pts)      # 10 cm cells: nothing under min_edge
    seeds = (np.abs(pts[:, 0]) < 0.11) & (pts[:, 1] > 0.45) & (pts[:, 1] < 0.75)   # a contact near y = 0.6
    pts, tris, seeded = _run(seeds, options)
    assert seeded.levels >= 1 and len(seeded.points) > len(pts)
    # every new vertex lies on a face with a seed corner (neighbours are only split along those faces' edges)
    seed_tris = tris[seeds[tris].any(axis=1)]
    new = seeded.points[len(pts):, :2]
    a, b, c = (pts[seed_tris[:, k], :2] for k in range(3))
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    w0 = ((b[:, 1] - c[:, 1])[None] * (new[:, :1] - c[None, :, 0]) + (c[:, 0] - b[:, 0])[None] * (new[:, 1:] - c[None, :, 1])) / den
    w1 = ((c[:, 1] - a[:, 1])[None] * (new[:, :1] - c[None, :, 0]) + (a[:, 0] - c[:, 0])[None] * (new[:, 1:] - c[None, :, 1])) / den
    inside = (w0 >= -1e-9) & (w1 >= -1e-9) & (1 - w0 - w1 >= -1e-9)
    assert inside.any(axis=1).all(), "a vertex was added outside the faces at the seeds"
    _p, _t, everywhere = _run(None, options)                       # no seeds: the whole step line
    assert len(everywhere.points) > 2 * len(seeded.points) - len(pts)
    base = _run(None, RefineOptions(max_edge=1.0, min_edge=0.3))[2]
    near = _step_error(seeded, 0.5, 0.7)
    assert near < 0.6 * _step_error(base, 0.5, 0.7), (near, _step_error(base, 0.5, 0.7))
    assert abs(_step_error(seeded, -0.9, -0.3) - _step_error(base, -0.9, -0.3)) < 1e-9   # untouched away from it


def test_refined_copy_start_is_independent_of_the_winding(blank):
    floor = grid_mesh("Floor", 9, 4.0)
    box = box_mesh("Box", (-0.6, -0.6, -0.2), (0.6, 0.6, 0.5))
    for o in (floor, box):
        set_flat(o)
    dg = bpy.context.evaluated_depsgraph_get()
    options = RefineOptions(max_edge=0.4, min_edge=0.1)
    before = {o.name: prt_refined.gather_source(o, dg, "SCENE", options) for o in (floor, box)}
    for i, o in enumerate((floor, box)):
        flip_random_half(o, seed=7 + i)
    dg = bpy.context.evaluated_depsgraph_get()
    for o in (floor, box):
        after = prt_refined.gather_source(o, dg, "SCENE", options)
        b = before[o.name]
        assert len(after.points) == len(b.points), o.name
        order_b = np.lexsort(np.round(b.points, 6).T)
        order_a = np.lexsort(np.round(after.points, 6).T)
        assert np.allclose(after.points[order_a], b.points[order_b])
        # the axes (the bake's "normals") agree up to a sign, and the two ends of every edge alike (so the
        # refinement's midpoints, the unit mean of their ends' axes, are the same whatever each face's winding)
        dots = np.empty(len(b.points))
        dots[order_a] = np.einsum("ij,ij->i", after.normals[order_a], b.normals[order_b])
        assert np.all(np.abs(np.abs(dots) - 1.0) < 1e-6), o.name
        per_tri = np.sign(dots[after.triangles])
        assert np.all(per_tri == per_tri[:, :1]), o.name


def test_instancer_panel_line_says_refined_or_per_vertex(blank):
    from scene_fixtures_invariance import crate_mesh, to_collection_instance, add_crate
    floor = grid_mesh("Floor", 3, 6.0)
    floor.shlight.role = "STATIC"
    crate = add_crate("Crate", (0.0, 0.0, 0.0), crate_mesh("C"))
    empty = to_collection_instance(crate)
    select_only([])
    assert instance_storage.describe_instances(empty) is None
    blank.shl_refine.all_meshes = True
    blank.shl_refine.tolerance = 0.02
    assert bpy.ops.shlight.bake_visibility(order=2, rays=64, mode="SCENE") == {"FINISHED"}
    line = instance_storage.describe_instances(empty)
    assert line == "Instances: 1 baked here (1 on refined copies, 0 per vertex)", line
    blank.shl_refine.enabled = False
    assert bpy.ops.shlight.bake_visibility(order=2, rays=64, mode="SCENE") == {"FINISHED"}
    assert instance_storage.describe_instances(empty) == "Instances: 1 baked here (0 on refined copies, 1 per vertex)"
    assert not [m for m in bpy.data.meshes if m.name.startswith("C.shl_refined") and m.users == 0]
