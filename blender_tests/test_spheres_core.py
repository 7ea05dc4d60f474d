"""Sphere-set fitting core (proxies/): fits against closed forms and an independent Monte-Carlo evaluator."""
from math import pi, sqrt

import numpy as np
import pytest
import trimesh

from shlight_addon.errors import InvalidGeometryError
from shlight_addon.proxies.solid_sampling import (boundary_loops, build_solid, close_holes, sample_surface,
                                                  signed_volume)
from shlight_addon.proxies.sphere_fit import fit_spheres, kmeans_baseline
from shlight_addon.proxies.sphere_metrics import evaluate_spheres, grid_errors, in_union


def _box(ext=(2.0, 1.0, 0.6)):
    m = trimesh.creation.box(extents=ext)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def _cube_points():
    return _box((2.0, 2.0, 2.0))


def test_evaluators_match_closed_forms():
    """Cube [-1,1]^3 with the inscribed and the circumscribed sphere: exact volumes known."""
    v, t = _cube_points()
    solid = build_solid(v, t, target_cells=30000)
    assert solid.volume == pytest.approx(8.0, rel=0.05)  # midpoint rule on cell centres
    c = np.zeros((1, 3))
    inscribed = 1.0 - (4.0 / 3.0 * pi) / 8.0
    outside_circ = (4.0 / 3.0 * pi * 3.0 * sqrt(3.0) - 8.0) / 8.0
    mc = evaluate_spheres(v, t, c, np.array([1.0]), n_volume=120000)
    assert mc["uncovered"] == pytest.approx(inscribed, abs=0.01)
    assert mc["outside_volume"] == pytest.approx(0.0, abs=1e-9)
    assert mc["max_protrusion"] == pytest.approx(0.0, abs=1e-9)
    mc = evaluate_spheres(v, t, c, np.array([sqrt(3.0)]), n_volume=120000)
    assert mc["outside_volume"] == pytest.approx(outside_circ, rel=0.03)
    assert mc["uncovered"] == 0.0
    # farthest sphere point from the cube: distance sqrt(3) - 1 along an axis
    assert mc["max_protrusion"] == pytest.approx(sqrt(3.0) - 1.0, rel=0.05)
    g = grid_errors(solid, c, np.array([sqrt(3.0)]))
    assert g["outside_volume"] == pytest.approx(outside_circ, rel=0.06)
    g = grid_errors(solid, c, np.array([1.0]))
    assert g["uncovered"] == pytest.approx(inscribed, abs=0.03)


def test_sphere_mesh_fitted_by_one_sphere():
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    v, t = np.asarray(m.vertices) + [0.3, -0.2, 0.5], np.asarray(m.faces)
    fit = fit_spheres(v, t, 1)
    assert np.allclose(fit.centers[0], [0.3, -0.2, 0.5], atol=0.01)
    assert fit.radii[0] == pytest.approx(1.0, abs=0.01)
    mc = evaluate_spheres(v, t, fit.centers, fit.radii)
    assert mc["outside_volume"] < 0.03
    assert mc["uncovered"] < 1e-3
    assert fit.errors["solid_method"] in ("ray_vote", "winding")


def test_capsule_three_spheres_cover_every_surface_sample():
    m = trimesh.creation.capsule(height=2.0, radius=0.5, count=[24, 24])
    v, t = np.asarray(m.vertices), np.asarray(m.faces)
    fit = fit_spheres(v, t, 3)
    pts, _ = sample_surface(v, t, 50000, np.random.default_rng(2024))
    size = float(np.linalg.norm(np.ptp(v, axis=0)))
    d = np.linalg.norm(pts[:, None, :] - fit.centers[None], axis=2) - fit.radii[None]
    assert d.min(axis=1).max() <= 1e-3 * size
    mc = evaluate_spheres(v, t, fit.centers, fit.radii)
    # strictly outside (by less than the tolerance above) only in slivers between two spheres
    assert mc["surface_uncovered"] < 1e-3
    # three spheres along the axis: far tighter than one sphere around the capsule
    one = evaluate_spheres(v, t, np.zeros((1, 3)), np.array([1.5]))
    assert mc["outside_volume"] < 0.5 * one["outside_volume"]


def test_box_outside_volume_falls_with_count():
    m = trimesh.creation.box(extents=(2.0, 1.0, 0.6)).subdivide().subdivide()  # 32 spheres need 32+ vertices
    v, t = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    solid = build_solid(v, t)
    ovs = []
    for n in (4, 8, 16, 32):
        fit = fit_spheres(v, t, n, solid=solid, max_teleports=4)
        mc = evaluate_spheres(v, t, fit.centers, fit.radii, n_volume=60000)
        assert mc["uncovered"] < 2e-3
        ovs.append(mc["outside_volume"])
    assert all(a > b for a, b in zip(ovs, ovs[1:])), ovs


def test_fit_is_deterministic_per_seed():
    v, t = _box()
    a = fit_spheres(v, t, 6, seed=3, max_teleports=2)
    b = fit_spheres(v, t, 6, seed=3, max_teleports=2)
    assert np.array_equal(a.centers, b.centers) and np.array_equal(a.radii, b.radii)


def test_open_mesh_still_gives_the_solid():
    """A unit box with a hole (4 triangles of its top face missing): the ray vote still fills it and
    the spheres cover the closed box."""
    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0)).subdivide().subdivide()
    v, t = np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
    cen = v[t].mean(1)
    top = np.nonzero(np.isclose(cen[:, 2], 0.5))[0]
    hole = top[np.argsort(np.linalg.norm(cen[top, :2], axis=1))[:4]]
    open_t = np.delete(t, hole, axis=0)
    assert not trimesh.Trimesh(v, open_t).is_watertight
    solid = build_solid(v, open_t)
    assert solid.volume == pytest.approx(1.0, rel=0.05)
    fit = fit_spheres(v, open_t, 8, solid=solid, max_teleports=2)
    mc = evaluate_spheres(v, t, fit.centers, fit.radii, n_volume=60000)  # against the closed box
    assert mc["uncovered"] < 0.01


def test_winding_number_fallback_agrees():
    m = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
    v, t = np.asarray(m.vertices), np.asarray(m.faces)
    a = build_solid(v, t, target_cells=3000, method="winding")
    b = build_solid(v, t, target_cells=3000, method="ray_vote")
    assert a.method == "winding" and b.method == "ray_vote"
    assert a.volume == pytest.approx(signed_volume(v, t), rel=0.05)
    assert np.mean(a.occupancy != b.occupancy) < 0.01


def test_close_holes_makes_bunny_watertight(bunny=None):
    from helpers import shared_asset
    m = trimesh.load(shared_asset("meshes", "stanford-bunny.obj"), force="mesh", process=False)
    v, t = np.asarray(m.vertices), np.asarray(m.faces)
    assert len(boundary_loops(t)) >= 1
    v2, t2 = close_holes(v, t)
    assert boundary_loops(t2) == []
    assert trimesh.Trimesh(v2, t2, process=False).is_watertight
    assert signed_volume(v2, t2) > 0


def test_bad_input_messages():
    plane = trimesh.creation.box(extents=(1, 1, 1e-9))
    with pytest.raises(InvalidGeometryError, match="volume"):
        fit_spheres(plane.vertices, plane.faces, 2)
    quad_v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.0], [0, 1, 0]])
    with pytest.raises(InvalidGeometryError, match="volume"):
        fit_spheres(quad_v, np.array([[0, 1, 2], [0, 2, 3]]), 1)
    v, t = _box()
    with pytest.raises(InvalidGeometryError, match="only 8 vertices"):
        fit_spheres(v, t, 9)
    with pytest.raises(InvalidGeometryError, match="no faces"):
        fit_spheres(v, np.zeros((0, 3), int), 1)
    bad = v.copy()
    bad[0, 0] = np.nan
    with pytest.raises(InvalidGeometryError, match="NaN"):
        fit_spheres(bad, t, 2)
    with pytest.raises(InvalidGeometryError, match="at least 1"):
        fit_spheres(v, t, 0)


def test_in_union_matches_brute_force():
    rng = np.random.default_rng(1)
    p, c, r = rng.normal(size=(500, 3)), rng.normal(size=(7, 3)), rng.random(7)
    ref = (np.linalg.norm(p[:, None] - c[None], axis=2) <= r[None]).any(1)
    assert np.array_equal(in_union(p, c, r, chunk=50), ref)
