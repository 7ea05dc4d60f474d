"""refine_steps bakes each edge midpoint once across levels, and with_ends hands over the mean of each new
point's edge ends (checked against the points' positions: a linear field's end mean is its midpoint value)."""
import numpy as np

from shlight_addon.bake.refine import RefineOptions, refine, refine_steps
from test_refine_core import quad_floor, shadow_field


def test_no_midpoint_is_baked_twice():
    pts, nrm, tris = quad_floor()
    seen = []

    def bake(p, n):
        seen.append(np.round(p, 9))
        return shadow_field(p, n)
    mesh = refine(pts, nrm, tris, bake, RefineOptions(tolerance=0.02, min_edge=0.1))
    allp = np.concatenate(seen)
    assert len(np.unique(allp, axis=0)) == len(allp)          # every baked point is baked once
    assert mesh.baked == len(allp) and mesh.levels >= 3


def test_with_ends_yields_the_mean_of_each_points_edge_ends():
    pts, nrm, tris = quad_floor()
    linear = lambda p: np.stack([p[:, 0], p[:, 1], 2 * p[:, 0] - p[:, 1]], axis=1)   # noqa: E731
    gen = refine_steps(pts, nrm, tris, linear(pts), RefineOptions(tolerance=-1.0, min_edge=0.5), with_ends=True)
    checked = 0
    try:
        request = next(gen)
        while True:
            _level, p, _n, end_mean = request
            np.testing.assert_allclose(end_mean, linear(p), atol=1e-12)
            checked += len(p)
            request = gen.send(linear(p))
    except StopIteration:
        pass
    assert checked > 100
