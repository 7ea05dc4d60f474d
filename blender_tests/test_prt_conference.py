"""PRT visibility on a real asset (the conference room, 331k triangles, x 0.003 to metres) against direct ray casts.

The room is imported once per module (bpy OBJ importer), turned into world-space arrays, and a random subset
of its vertices is baked with the core function. A second variant without the ceiling (the triangles within
5 cm of the top) lets the sky in, so visibility is not almost all zero.
"""
from math import pi, sqrt

import bpy
import numpy as np
import pytest

from helpers import shared_asset
from shlight_addon.bake.ray_engine import RayScene
from shlight_addon.bake.visibility_bake import bake_vertex_visibility
from shlight_addon.blender.scene_arrays import evaluated_mesh_arrays
from shlight_addon.sh.basis import eval_basis
from shlight_addon.sh.sampling import stratified_sphere

RAYS = 256
N_VERTS = 300
N_DIRS = 64


@pytest.fixture(scope="module")
def room():
    path = shared_asset("scenes", "conference_room", "conference.obj")
    bpy.ops.wm.read_homefile(use_empty=True)
    bpy.ops.wm.obj_import(filepath=path)
    obj = [o for o in bpy.context.scene.objects if o.type == "MESH"][0]
    arrays = evaluated_mesh_arrays(obj, bpy.context.evaluated_depsgraph_get(), "WORLD")
    bpy.ops.wm.read_homefile(use_empty=True)
    verts = arrays.vertices * 0.003
    tris = arrays.triangles
    top = verts[:, 2].max()
    open_tris = tris[~np.all(verts[tris][:, :, 2] > top - 0.05, axis=1)]
    return {"verts": verts, "normals": arrays.normals, "closed": (RayScene(verts, tris), tris),
            "open": (RayScene(verts, open_tris), open_tris)}


def _sample(room, variant, seed):
    scene, tris = room[variant]
    rng = np.random.default_rng(seed)
    used = np.unique(tris)
    idx = rng.choice(used, N_VERTS, replace=False)
    pts, nrm = room["verts"][idx], room["normals"][idx]
    good = np.linalg.norm(nrm, axis=1) > 0.5
    return scene, pts[good], nrm[good], rng


def _direct_casts(scene, pts, nrm, rng):
    """Random directions above each vertex's tangent plane and their first-hit visibility (independent casts)."""
    d = rng.normal(size=(len(pts), N_DIRS, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    d = np.where(np.einsum("vdj,vj->vd", d, nrm)[..., None] < 0, -d, d)
    origins = np.repeat(pts + nrm * scene.ray_epsilon(), N_DIRS, axis=0)
    prim, _, _ = scene.intersect(origins, d.reshape(-1, 3))
    return d, (prim < 0).reshape(len(pts), N_DIRS).astype(float)


@pytest.mark.parametrize("variant", ["open", "closed"])
def test_baked_vector_agrees_with_direct_casts_on_average(room, variant):
    scene, pts, nrm, rng = _sample(room, variant, seed=1)
    coeffs = bake_vertex_visibility(scene, pts, nrm, 4, RAYS, seed=4)
    dirs, vis = _direct_casts(scene, pts, nrm, rng)
    baked = np.einsum("vdk,vk->vd", eval_basis(dirs.reshape(-1, 3), 4).reshape(len(pts), N_DIRS, 16), coeffs)
    # the mean over all (vertex, direction) pairs: binomial noise of the casts plus the order-4 truncation
    # (measured ~0.002 on this room); allowed 0.01 + 4 sigma
    p = vis.mean()
    sigma = sqrt(max(p * (1 - p), 1e-4) / vis.size)
    assert abs(baked.mean() - p) < 0.01 + 4 * sigma
    if variant == "open":
        assert p > 0.02  # the sky is really seen through the open top
        assert np.corrcoef(baked.ravel(), vis.ravel())[0, 1] > 0.7


def test_dc_matches_independent_visible_solid_angle(room):
    scene, pts, nrm, rng = _sample(room, "open", seed=2)
    coeffs = bake_vertex_visibility(scene, pts, nrm, 4, RAYS, seed=9)
    n_ref = 2048
    dirs = stratified_sphere(n_ref, rng)
    up = dirs @ nrm.T > 0  # (n_ref, V)
    col, row = np.nonzero(up.T)
    origins = pts[col] + nrm[col] * scene.ray_epsilon()
    prim, _, _ = scene.intersect(origins, dirs[row])
    visible = np.zeros(len(pts))
    np.add.at(visible, col, prim < 0)
    omega_ref = 4 * pi * visible / n_ref
    omega_bake = coeffs[:, 0] * sqrt(4 * pi)
    frac = np.clip(omega_ref / (4 * pi), 0.0, 1.0)
    # both estimates are binomial counts over the sphere: 4 pi sqrt(p (1 - p) / n) each
    sigma = 4 * pi * np.sqrt(np.maximum(frac * (1 - frac), 1e-3) * (1 / (2 * RAYS) + 1 / n_ref))
    assert np.mean(np.abs(omega_bake - omega_ref) < 4 * sigma) > 0.99
    assert abs(omega_bake.mean() - omega_ref.mean()) < 4 * sigma.mean() / sqrt(len(pts))
