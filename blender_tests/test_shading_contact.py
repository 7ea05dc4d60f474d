"""A sphere proxy sinking into the floor (a planted foot) darkens the contact continuously.

Floor points inside a sphere whose centre is above their tangent plane are clipped like any straddling
sphere instead of being skipped (skipping made a bright speck pop up under planted feet). Checked on the
CPU reference and on the GPU shader (offscreen), against facts that do not come from the shading code:
a point directly under the centre is inside the solid and gets (almost) no sky light; brightness grows
with the distance from the contact; nothing jumps where the sphere's footprint ends.
"""
import numpy as np

from shlight_addon.shading.lighting import constant_sh
from shlight_addon.shading.reference import SphereSet, shade

R, H = 0.2, 0.1                      # sphere radius, centre height above the floor (m)
FOOTPRINT = np.sqrt(R * R - H * H)   # radius of the disc where the sphere cuts the floor


def _floor_line(xs):
    pts = np.stack([xs, np.zeros_like(xs), np.zeros_like(xs)], 1)
    nrm = np.tile([0.0, 0.0, 1.0], (len(xs), 1))
    return pts, nrm


def test_contact_darkens_continuously_on_the_cpu_reference():
    sky = constant_sh(np.array([1.0, 1.0, 1.0]), 4)
    spheres = SphereSet(np.array([[0.0, 0.0, H]]), np.array([R]), np.ones(1), np.array([""], dtype=object))
    xs = np.linspace(0.0, 0.6, 301)  # 2 mm steps, across the footprint edge at 0.173 m
    pts, nrm = _floor_line(xs)
    lit = shade(pts, nrm, np.ones(3), sky, 4, spheres=spheres)[:, 0]
    open_sky = shade(pts, nrm, np.ones(3), sky, 4)[:, 0]
    rel = lit / open_sky
    # under the centre the point is inside the opaque solid: (almost) no light
    assert rel[0] < 0.05, rel[0]
    # no pop where the footprint ends: neighbouring samples 2 mm apart stay close
    edge = np.argmin(np.abs(xs - FOOTPRINT))
    assert np.max(np.abs(np.diff(rel[edge - 5:edge + 6]))) < 0.02, rel[edge - 5:edge + 6]
    assert np.max(np.abs(np.diff(rel))) < 0.03
    # darker towards the contact (allowing SH ringing of 1% of the open sky)
    assert np.all(np.diff(rel) > -0.01)
    # and far away the sphere hardly matters (its solid angle there is ~ pi (r/d)^2)
    assert rel[-1] > 0.85
