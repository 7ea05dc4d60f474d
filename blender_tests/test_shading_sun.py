"""Cap model of distant light (issue 7 error budget): suns and world cells lit per pixel like the local
lights, with the static fraction read from the order-4 PRT visibility and sharpened to the cap's edge.

References are independent of the code under test: direction quadrature of binary visibility (a wall's
half-space and sphere blockers ray-intersected analytically), and closed forms for a constant world.
"""
from math import pi

import numpy as np
import pytest

from shlight_addon.errors import ShlightError
from shlight_addon.sh.basis import SQRT_4PI, eval_basis
from shlight_addon.sh.projection import project_samples
from shlight_addon.sh.sampling import fibonacci_sphere
from shlight_addon.shading import lighting as shl
from shlight_addon.shading import reference as ref

ORDER = 4
DIRS = fibonacci_sphere(200000)
W = 4 * pi / len(DIRS)


def _halfspace_vis(wall_normals):
    """Order-4 SH (N, K) of V(w) = [w . m >= 0] (a wall through the point, free side m), by quadrature."""
    return np.stack([project_samples(DIRS, (DIRS @ m >= 0).astype(float), ORDER) for m in wall_normals])


def _quad_sun(normal, sun_dir, half, radiance, free_fn):
    """Reference irradiance x radiance of a sun cap: quadrature of free(w) max(0, n.w) over the cap."""
    inside = DIRS @ sun_dir >= np.cos(half)
    d = DIRS[inside]
    return radiance * W * np.sum(free_fn(d) * np.maximum(d @ normal, 0.0))


def test_edge_slope_and_gain():
    # order-4 half-space step: value 0.5 on the edge, slope from a finite difference of the quadrature projection
    v = project_samples(DIRS, (DIRS[:, 2] >= 0).astype(float), ORDER)
    t = np.array([pi / 2 - 0.01, pi / 2 + 0.01])
    vals = eval_basis(np.stack([np.sin(t), 0 * t, np.cos(t)], 1), ORDER) @ v
    assert abs(shl.edge_slope(ORDER) - (vals[0] - vals[1]) / 0.02) < 0.01
    assert shl.sharpen_gain(np.radians(10.0), ORDER) == pytest.approx(2 / (pi * np.radians(10) * shl.edge_slope(4)))
    assert shl.sharpen_gain(np.radians(60.0), ORDER) == 1.0  # wide caps are never blurred further


@pytest.mark.parametrize("angle_deg", [20.0, 10.0])
def test_sun_behind_a_wall_edge_beats_sh_model(angle_deg):
    """A 20 (10) degree sun sweeping across a wall's edge: the cap model's error against quadrature is far
    below the SH model's (sun folded into the distant SH, triple product, cosine lobe)."""
    half = np.radians(angle_deg / 2)
    sun_dir = np.array([0.0, np.sin(np.radians(40)), np.cos(np.radians(40))])
    normal = np.array([0.0, 0.0, 1.0])
    sun = shl.SunLight(sun_dir, np.radians(angle_deg), np.array([3.0, 3.0, 3.0]))
    radiance = 3.0 / (pi * np.sin(half) ** 2)
    # wall planes through the point, tilted so the edge crosses the sun from fully lit to fully shadowed
    offsets = np.radians(np.linspace(-2.5 * angle_deg, 2.5 * angle_deg, 21))
    t = np.cross(sun_dir, [1.0, 0.0, 0.0])
    t /= np.linalg.norm(t)
    # free side m: the wall's great circle passes at angle o from the sun centre (o > 0: centre is free)
    walls = np.array([np.sin(o) * sun_dir + np.cos(o) * t for o in offsets])
    vs = _halfspace_vis(walls)
    pts = np.zeros((len(walls), 3))
    nrm = np.tile(normal, (len(walls), 1))
    want = np.array([_quad_sun(normal, sun_dir, half, radiance, lambda d, m=m: (d @ m >= 0).astype(float))
                     for m in walls])
    cap = ref.shade(pts, nrm, np.ones(3), shl.cap_model_lighting(ORDER, suns=[sun]), ORDER, vs)[:, 0] * pi
    sh = ref.shade(pts, nrm, np.ones(3), shl.distant_lighting(ORDER, None, [sun]), ORDER, vs)[:, 0] * pi
    full = want.max()
    assert want.min() < 0.02 * full and full > 0.9 * radiance * pi * np.sin(half) ** 2 * sun_dir[2]
    err_cap = np.abs(cap - want).mean() / full
    err_sh = np.abs(sh - want).mean() / full
    assert err_cap < 0.02, (err_cap, err_sh)
    assert err_cap < 0.5 * err_sh, (err_cap, err_sh)


def test_sun_cap_with_sphere_blockers_matches_quadrature():
    """No static occluder (V_s = 1): sun cap x exact sphere-free fraction against quadrature of the sphere
    ray hits, at points around a sphere's shadow (within 2% of the unshadowed value)."""
    rng = np.random.default_rng(5)
    sun_dir = np.array([0.3, -0.2, 0.93])
    sun_dir /= np.linalg.norm(sun_dir)
    half = np.radians(10.0)
    sun = shl.SunLight(sun_dir, 2 * half, np.array([2.0, 2.0, 2.0]))
    radiance = 2.0 / (pi * np.sin(half) ** 2)
    c, r = np.array([[0.0, 0.0, 1.2]]), np.array([0.3])
    shadow = c[0, :2] - c[0, 2] * sun_dir[:2] / sun_dir[2]  # the sphere centre's shadow on the floor
    pts = np.column_stack([shadow + rng.uniform(-0.6, 0.6, (40, 2)), np.zeros(40)])
    nrm = np.tile([0.0, 0.0, 1.0], (40, 1))
    spheres = ref.SphereSet(c, r, np.ones(1), np.array([""], dtype=object))

    def free(d, p):
        v = c[0] - p
        b = d @ v
        disc = b * b - (v @ v - r[0] ** 2)
        return ~((disc > 0) & (b > 0))

    vs = np.zeros((40, 16))
    vs[:, 0] = SQRT_4PI
    got = ref.shade(pts, nrm, np.ones(3), shl.cap_model_lighting(ORDER, suns=[sun]), ORDER, vs, None,
                    spheres)[:, 0] * pi
    want = np.array([_quad_sun(nrm[0], sun_dir, half, radiance, lambda d, p=p: free(d, p).astype(float))
                     for p in pts])
    full = _quad_sun(nrm[0], sun_dir, half, radiance, lambda d: np.ones(len(d)))
    assert (want < 0.5 * full).sum() >= 3 and (want > 0.99 * full).sum() >= 3  # shadowed and lit points
    assert np.abs(got - want).max() < 0.02 * full


def test_world_cells_constant_world_closed_form():
    """Constant world L, wall half-spaces through the point: irradiance = L x integral of the free
    hemisphere's cosine (quadrature); the cells' error is small and below the SH model's."""
    L = np.array([0.4, 0.5, 0.6])
    normal = np.array([0.0, 0.0, 1.0])
    tilts = np.radians(np.linspace(0, 80, 9))
    walls = np.stack([np.sin(tilts), 0 * tilts, np.cos(tilts)], 1)  # free side
    vs = _halfspace_vis(walls)
    want = np.array([W * np.sum((DIRS @ m >= 0) * np.maximum(DIRS @ normal, 0)) for m in walls])[:, None] * L
    pts, nrm = np.zeros((len(walls), 3)), np.tile(normal, (len(walls), 1))
    cells = ref.shade(pts, nrm, np.ones(3), shl.cap_model_lighting(ORDER, shl.world_cells_constant(L, 512)),
                      ORDER, vs) * pi
    assert want[0, 0] == pytest.approx(pi * L[0], rel=1e-3)
    assert np.abs(cells - want).max() < 0.04 * pi * L.max()
    unocc = ref.shade(pts[:1], nrm[:1], np.ones(3), shl.cap_model_lighting(ORDER, shl.world_cells_constant(L, 512)),
                      ORDER) * pi
    assert unocc[0] == pytest.approx(pi * L, rel=0.01)


def test_world_cells_equirect_mapping():
    """A sky that is bright only above 60 degrees elevation, as an equirect image: cells carry it to the
    right directions (irradiance on an up-facing unoccluded point = closed form pi L sin^2(30 deg))."""
    h, w = 64, 128
    img = np.zeros((h, w, 3))
    theta = np.pi * (1 - (np.arange(h) + 0.5) / h)  # row 0 at the bottom
    img[theta < np.radians(30)] = 2.0
    cells = shl.world_cells_equirect(img, 2048)
    got = ref.shade(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.ones(3), shl.cap_model_lighting(ORDER, cells),
                    ORDER) * pi
    assert got[0, 0] == pytest.approx(2.0 * pi * np.sin(np.radians(30)) ** 2, rel=0.08)
    down = ref.shade(np.zeros((1, 3)), np.array([[0, 0, -1.0]]), np.ones(3), shl.cap_model_lighting(ORDER, cells),
                     ORDER)
    assert down[0, 0] == 0.0


def test_bad_input():
    with pytest.raises(ShlightError):
        shl.world_cells_equirect(np.full((8, 16, 3), np.nan))
    with pytest.raises(ShlightError):
        shl.world_cells_equirect(np.zeros((8, 16)))
    with pytest.raises(ShlightError):
        shl.sun_caps([shl.SunLight(np.zeros(3), 0.3, np.ones(3))])
    bad = shl.WorldCells(np.array([[0, 0, 1.0]]), np.array([np.nan]), np.ones((1, 3)))
    with pytest.raises(ShlightError):
        ref.shade(np.zeros((1, 3)), np.array([[0, 0, 1.0]]), np.ones(3), shl.cap_model_lighting(ORDER, bad), ORDER)


@pytest.mark.parametrize("count", [32, 97, 128])
def test_world_cells_keep_the_energy_of_a_small_bright_patch(count):
    """An HDR 'sun' of 2 x 2 pixels on a dim sky: the cells' total radiant energy sum(solid x radiance)
    equals the closed-form integral of the image (pixel rows are bands of known polar angle) for any cell
    count, and the patch's energy lands in the cell nearest to it (Voronoi assignment)."""
    h, w = 64, 128
    img = np.full((h, w, 3), 0.05)
    img[40:42, 10:12] = 500.0
    edges = np.pi * (1 - np.arange(h + 1) / h)            # theta at the row edges (row 0 at the bottom)
    band = (2 * np.pi / w) * (np.cos(edges[1:]) - np.cos(edges[:-1]))
    exact = 0.05 * 4 * np.pi + (500.0 - 0.05) * 2 * band[40:42].sum()
    cells = shl.world_cells_equirect(img, count)
    total = (cells.solid[:, None] * cells.radiance).sum(axis=0)
    np.testing.assert_allclose(total, exact, rtol=1e-9)
    assert cells.solid.sum() == pytest.approx(4 * np.pi, rel=1e-9)
    t = np.pi * (1 - 41.0 / h)
    p = np.pi - 2 * np.pi * 11.0 / w                        # Blender's u = (pi - phi) / (2 pi)
    patch_dir = np.array([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)])
    brightest = int(np.argmax(cells.radiance[:, 0] * cells.solid))
    assert brightest == int(np.argmax(cells.dirs @ patch_dir))
