"""Trilinear lookup of probe grids: exact at probes, reproduces affine fields, continuous, ignores invalid probes."""
from math import pi, sqrt

import numpy as np
import pytest

from shlight_addon.bake.probe_volume import ProbeGrid, nearest_valid_index, probe_positions, sample_volumes


def box_matrix(centre, half, angle=0.0):
    """Box-to-world matrix: rotation about z by ``angle``, half extents ``half``, translation ``centre``."""
    c, s = np.cos(angle), np.sin(angle)
    m = np.eye(4)
    m[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag(half)
    m[:3, 3] = centre
    return m


def affine_grid(matrix, res, order=2, valid=None, seed=0):
    """A grid whose coefficients are an affine function of world position: ``A p + b`` (A (K,3), b (K,))."""
    rng = np.random.default_rng(seed)
    k = order * order
    a, b = rng.normal(size=(k, 3)), rng.normal(size=k)
    pos = probe_positions(matrix, res)
    coeffs = pos @ a.T + b
    if valid is None:
        valid = np.ones(tuple(res), bool)
    return ProbeGrid(matrix, res, order, coeffs, valid), a, b


def inside_points(matrix, n, rng):
    local = rng.uniform(-1, 1, (n, 3))
    return local @ matrix[:3, :3].T + matrix[:3, 3]


def test_exact_at_probes_and_affine_fields_reproduced():
    m = box_matrix((1.0, -2.0, 0.5), (2.0, 1.0, 0.75), angle=0.4)
    grid, a, b = affine_grid(m, (5, 4, 3))
    pos = grid.positions().reshape(-1, 3)
    c, inside = sample_volumes([grid], pos)
    assert inside.all()
    np.testing.assert_allclose(c, grid.coeffs.reshape(-1, 4), atol=1e-5)
    pts = inside_points(m, 500, np.random.default_rng(1))
    c, inside = sample_volumes([grid], pts)
    assert inside.all()
    # trilinear interpolation is exact for affine functions: an independent reference
    np.testing.assert_allclose(c, pts @ a.T + b, atol=1e-4)


def test_continuous_across_cell_boundaries():
    m = box_matrix((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    res = (4, 4, 4)
    rng = np.random.default_rng(2)
    grid = ProbeGrid(m, res, 2, rng.normal(size=(4, 4, 4, 4)), np.ones(res, bool))
    # cell boundary planes x = -1 + 2i/3; approach from both sides
    for i in (1, 2):
        x = -1.0 + 2.0 * i / 3.0
        yz = rng.uniform(-1, 1, (50, 2))
        left = np.column_stack([np.full(50, x - 1e-7), yz])
        right = np.column_stack([np.full(50, x + 1e-7), yz])
        cl, _ = sample_volumes([grid], left)
        cr, _ = sample_volumes([grid], right)
        np.testing.assert_allclose(cl, cr, atol=1e-5)
        # and the jump over a larger step is not zero (the test can fail)
        far, _ = sample_volumes([grid], right + [0.3, 0, 0])
        assert np.abs(far - cr).max() > 1e-2


def test_invalid_probes_never_contribute():
    m = box_matrix((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    res = (5, 5, 5)
    grid, a, b = affine_grid(m, res)
    valid = np.ones(res, bool)
    valid[2, 2, 2] = valid[0, 1, 3] = valid[4, 4, 0] = False
    coeffs = grid.coeffs.copy()
    coeffs[~valid] = 1e6  # garbage where invalid: any leak shows up
    g2 = ProbeGrid(m, res, 2, coeffs, valid)
    pts = inside_points(m, 2000, np.random.default_rng(3))
    c, _ = sample_volumes([g2], pts)
    assert np.abs(c).max() < 100.0
    # renormalised weights over the valid corners keep a constant field exactly constant
    const = np.zeros((5, 5, 5, 4))
    const[..., 0] = 2.5
    const[~valid] = -7.0
    cc, _ = sample_volumes([ProbeGrid(m, res, 2, const, valid)], pts)
    np.testing.assert_allclose(cc[:, 0], 2.5, atol=1e-5)
    np.testing.assert_allclose(cc[:, 1:], 0.0, atol=1e-6)


def test_cell_with_no_valid_corner_falls_back_to_nearest_valid_probes():
    m = box_matrix((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    res = (5, 5, 5)
    valid = np.zeros(res, bool)
    valid[0, 0, 0] = True   # at (-1,-1,-1)
    valid[4, 4, 4] = True   # at (1,1,1)
    coeffs = np.zeros(res + (1,))
    coeffs[0, 0, 0, 0] = 1.0
    coeffs[4, 4, 4, 0] = 3.0
    coeffs[~valid] = 1e6
    grid = ProbeGrid(m, res, 1, coeffs, valid)
    # cells [-0.5, 0]^3 and [.5,1]x[0,.5]x[.5,1]: all corners invalid, nearest to (-1,-1,-1) / (1,1,1);
    # the last point has the valid corner (1,1,1) and uses it alone (renormalised)
    c, inside = sample_volumes([grid], np.array([[-0.3, -0.4, -0.2], [0.7, 0.2, 0.8], [0.9, 0.9, 0.9]]))
    assert inside.all()
    np.testing.assert_allclose(c[:, 0], [1.0, 3.0, 3.0], atol=1e-6)


def test_nearest_valid_index_matches_brute_force():
    rng = np.random.default_rng(4)
    m = box_matrix((0.0, 0.0, 0.0), (2.0, 1.0, 0.5), angle=0.3)
    res = (7, 6, 5)
    valid = rng.random(res) < 0.15
    pos = probe_positions(m, res).reshape(-1, 3)
    src = nearest_valid_index(valid, pos.reshape(res + (3,)))
    vidx = np.nonzero(valid.reshape(-1))[0]
    d_all = np.linalg.norm(pos[:, None] - pos[vidx][None], axis=2)
    best = d_all.min(axis=1)
    got = np.linalg.norm(pos - pos[src], axis=1)
    assert valid.reshape(-1)[src].all()
    np.testing.assert_allclose(got, best, rtol=1e-9, atol=1e-12)


def test_smallest_volume_wins_and_outside_is_unshadowed():
    big_m = box_matrix((0.0, 0.0, 0.0), (4.0, 4.0, 4.0))
    small_m = box_matrix((1.0, 1.0, 1.0), (0.5, 0.5, 0.5), angle=0.7)
    big = ProbeGrid(big_m, (3, 3, 3), 2, np.tile([1.0, 0, 0, 0], (27, 1)), np.ones(27, bool))
    small = ProbeGrid(small_m, (2, 2, 2), 3, np.tile(np.r_[2.0, np.zeros(8)], (8, 1)), np.ones(8, bool))
    pts = np.array([[1.0, 1.0, 1.0], [-3.0, 0.0, 0.0], [10.0, 0.0, 0.0], [np.nan, 0, 0]])
    for order_of_list in ([big, small], [small, big]):
        c, inside = sample_volumes(order_of_list, pts)
        assert c.shape == (4, 9)
        np.testing.assert_array_equal(inside, [True, True, False, False])
        np.testing.assert_allclose(c[:, 0], [2.0, 1.0, sqrt(4 * pi), sqrt(4 * pi)], rtol=1e-6)
        np.testing.assert_allclose(c[:, 1:], 0.0)
    c, inside = sample_volumes([], pts[:2])
    assert not inside.any() and np.allclose(c[:, 0], sqrt(4 * pi))
    # order argument truncates / pads
    c, _ = sample_volumes([big, small], pts, order=2)
    assert c.shape == (4, 4)


def test_grid_shape_mismatch_is_reported():
    from shlight_addon.errors import BakeDataError
    with pytest.raises(BakeDataError):
        ProbeGrid(np.eye(4), (2, 2, 2), 2, np.zeros((8, 9)), np.ones(8, bool))
