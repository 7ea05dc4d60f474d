"""Culling core (shading/culling.py) against brute force, quadrature and the CPU reference shading."""
from math import pi

import numpy as np
import pytest

from shlight_addon.errors import InvalidGeometryError
from shlight_addon.sh.basis import eval_basis
from shlight_addon.sh.sampling import fibonacci_sphere
from shlight_addon.shading import culling
from shlight_addon.shading.lighting import constant_sh, sun_sh


def grid_floor(n, half, z=0.0):
    x, y = np.meshgrid(np.linspace(-half, half, n + 1), np.linspace(-half, half, n + 1))
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()
    t = np.concatenate([np.stack([i, i + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + n + 1], 1)])
    return v, t


def walker_columns(positions, rng, count=16):
    """Sphere stacks shaped like standing people (0.1-1.5 m high) at ``positions`` (W, 2)."""
    centres, radii = [], []
    for x, y in positions:
        z = np.linspace(0.12, 1.45, count)
        centres.append(np.stack([x + rng.normal(0, 0.06, count), y + rng.normal(0, 0.06, count), z], 1))
        radii.append(rng.uniform(0.06, 0.15, count))
    return np.concatenate(centres), np.concatenate(radii)


def sky_and_sun(order=4):
    return (sun_sh(np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0]), np.radians(20.0),
                   np.array([3.0, 2.8, 2.6]), order)
            + constant_sh(np.array([0.25, 0.3, 0.4]), order))


def test_clusters_partition_the_triangles_and_bound_their_vertices():
    v, t = grid_floor(20, 3.0)
    cl = culling.cluster_receivers(v, t, target_clusters=16)
    assert 8 <= len(cl) <= 16
    assert np.array_equal(np.sort(cl.triangle_order), np.arange(len(t)))   # a partition
    moved = v + np.array([0.5, -1.0, 0.25])
    centres, radii = cl.bounds(moved)
    for c in range(len(cl)):
        pts = moved[t[cl.triangles_of(c)].ravel()]
        assert np.all(np.linalg.norm(pts - centres[c], axis=1) <= radii[c])
    axes, half = cl.normal_cones(np.tile([0.0, 0.0, 1.0], (len(v), 1)))
    np.testing.assert_allclose(axes, np.tile([0, 0, 1.0], (len(cl), 1)), atol=1e-12)
    np.testing.assert_allclose(half, 0.0, atol=1e-6)


def test_clusters_reject_bad_input():
    with pytest.raises(InvalidGeometryError):
        culling.cluster_receivers(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(InvalidGeometryError):
        culling.cluster_receivers(np.full((3, 3), np.nan), [[0, 1, 2]])
    v, t = grid_floor(4, 1.0)
    cl = culling.cluster_receivers(v, t, 4)
    bad = v.copy()
    bad[3, 1] = np.inf
    with pytest.raises(InvalidGeometryError):
        cl.bounds(bad)
    with pytest.raises(ValueError):
        culling.influence_distance([1.0], 0.0)


def test_within_influence_is_conservative_against_brute_force():
    rng = np.random.default_rng(3)
    theta = np.radians(4.0)
    for trial in range(5):
        pts = rng.normal(size=(40, 3)) * rng.uniform(0.1, 1.0) + rng.uniform(-3, 3, 3)
        centre = pts.mean(axis=0)
        rho = np.linalg.norm(pts - centre, axis=1).max()
        sc = rng.uniform(-8, 8, (300, 3))
        sr = rng.uniform(0.02, 0.4, 300)
        kept = culling.within_influence(centre[None], [rho], sc, sr, theta)[0]
        dist = np.linalg.norm(pts[:, None, :] - sc[None], axis=-1)          # (P, S)
        reach = sr / np.sin(theta)
        truly = np.any(dist <= reach[None], axis=0)   # some point of the cluster within the influence
        assert np.all(kept[truly])                    # never drops a sphere that reaches the cluster
        # and is not wildly conservative: everything kept is within reach + the cluster diameter
        assert np.all(dist.min(axis=0)[kept] <= reach[kept] + 2 * rho + 1e-9)
        # angular-radius bound holds at every point
        alpha = culling.max_angular_radius(centre[None], [rho], sc, sr)[0]
        true_alpha = np.arcsin(np.clip(sr[None] / dist, 0, 1)).max(axis=0)
        assert np.all(true_alpha <= alpha + 1e-12)
        np.testing.assert_allclose(culling.influence_distance(sr, theta), reach)


def _first_order_effect(points, normal, sc, sr, light, order, ndir=4000):
    """Independent quadrature of ``|integral_cap G|`` per point and sphere, G = P_n(L * H_n(n . w)),
    relative to the unoccluded value: ``(P, S)``."""
    from shlight_addon.sh.zonal import clamped_cosine_zonal
    dirs = fibonacci_sphere(20000)
    w = 4 * pi / len(dirs)
    y = eval_basis(dirs, order)
    z = clamped_cosine_zonal(order)
    l = np.concatenate([[ll] * (2 * ll + 1) for ll in range(order)])
    hrot = eval_basis(normal[None], order)[0] * np.sqrt(4 * pi / (2 * l + 1)) * z[l]
    h = y @ hrot                                  # H_n at every direction
    rad = y @ light[:, 0]
    g_coef = (y * (w * rad * h)[:, None]).sum(axis=0)
    g = y @ g_coef
    e0 = float(hrot @ light[:, 0])
    out = np.zeros((len(points), len(sc)))
    for i, p in enumerate(points):
        v = sc - p
        d = np.linalg.norm(v, axis=1)
        cos_a = np.sqrt(np.maximum(0.0, 1.0 - np.minimum(1.0, sr / d) ** 2))
        inside = (dirs @ (v / d[:, None]).T) >= cos_a[None]            # (Ndir, S)
        out[i] = np.abs((g[:, None] * inside).sum(axis=0) * w) / e0
    return out


def test_contribution_bound_holds_against_quadrature():
    rng = np.random.default_rng(5)
    v, t = grid_floor(12, 2.0)
    cl = culling.cluster_receivers(v, t, 9)
    centres, radii = cl.bounds(v)
    axes, half = cl.normal_cones(np.tile([0.0, 0.0, 1.0], (len(v), 1)))
    sc, sr = walker_columns(rng.uniform(-3, 3, (3, 2)), rng, 8)
    light = np.repeat(sky_and_sun()[:, :1], 3, axis=1)
    bound = culling.contribution_bounds(centres, radii, axes, half, sc, sr, np.ones(len(sr)), light, 4)
    for c in range(len(cl)):
        pts = v[np.unique(t[cl.triangles_of(c)])][::3]
        exact = _first_order_effect(pts, np.array([0, 0, 1.0]), sc, sr, light, 4).max(axis=0)
        ok = np.isfinite(bound[c])
        assert np.all(exact[ok] <= bound[c][ok] * 1.02 + 1e-6), c


def test_culled_shading_matches_unculled_within_one_percent():
    """The cluster lists change the CPU reference shading by < 1% of the unoccluded value, and cull."""
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(11)
    v, t = grid_floor(24, 4.0)
    cl = culling.cluster_receivers(v, t, 36)
    centres, radii = cl.bounds(v)
    up = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    axes, half = cl.normal_cones(up)
    walkers = np.array([[-2.5, -2.5], [2.5, -2.0], [-2.0, 2.5], [2.5, 2.5]])
    sc, sr = walker_columns(walkers, rng, 12)
    light = sky_and_sun()
    lists = culling.cull_spheres(centres, radii, axes, half, sc, sr, np.ones(len(sr)), light, 4)
    assert lists.counts.mean() < 0.8 * len(sr)        # it does cull
    spheres = SphereSet(sc, sr, np.ones(len(sr)), np.array([""] * len(sr), dtype=object))
    worst = 0.0
    for c in range(0, len(cl), 3):
        idx = np.unique(t[cl.triangles_of(c)])[::4]
        p, n = v[idx], up[idx]
        full = shade(p, n, np.ones(3), light, 4, spheres=spheres)
        keep = lists.of(c)
        sub = SphereSet(sc[keep], sr[keep], np.ones(len(keep)), spheres.source[keep])
        culled = shade(p, n, np.ones(3), light, 4, spheres=sub)
        open_sky = shade(p, n, np.ones(3), light, 4)
        worst = max(worst, float(np.max(np.abs(full - culled) / open_sky)))
    print("worst culled vs unculled", worst, "kept", lists.counts.mean(), "of", len(sr))
    assert worst < 0.01, worst


def test_excluded_and_transparent_spheres_are_dropped():
    v, t = grid_floor(4, 1.0)
    cl = culling.cluster_receivers(v, t, 4)
    centres, radii = cl.bounds(v)
    axes, half = cl.normal_cones(np.tile([0.0, 0.0, 1.0], (len(v), 1)))
    sc = np.array([[0.0, 0.0, 0.5], [0.2, 0.0, 0.4], [0.0, 0.3, 0.6]])
    sr = np.array([0.2, 0.2, 0.2])
    exclude = np.zeros((len(cl), 3), bool)
    exclude[:, 1] = True
    lists = culling.cull_spheres(centres, radii, axes, half, sc, sr, [1.0, 1.0, 0.0], sky_and_sun(), 4,
                                 exclude=exclude)
    for c in range(len(cl)):
        assert list(lists.of(c)) == [0]       # close opaque sphere kept, own and transparent ones dropped
    every = culling.keep_all(len(cl), 3, exclude)
    assert all(list(every.of(c)) == [0, 2] for c in range(len(cl)))
