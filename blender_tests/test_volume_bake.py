"""Probe bake against closed forms: closed box (inside, invalid), half-space (hemisphere), sphere (cap)."""
from math import asin, pi, sqrt

import numpy as np
import pytest
from numpy.polynomial import legendre

from shlight_addon.bake.probe_volume import bake_probes, bake_probes_steps, probe_positions
from shlight_addon.bake.ray_engine import RayScene
from shlight_addon.errors import CancelledError, InvalidGeometryError, InvalidSettingsError


def box_mesh(half=1.0, centre=(0.0, 0.0, 0.0), inward=False):
    """Closed cube, outward-facing counter-clockwise triangles (or inward when ``inward``)."""
    v = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * half + centre
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = []
    for a, b, c, d in quads:
        f += [(a, b, c), (a, c, d)]
    f = np.array(f)
    # orient outward: flip triangles whose normal points to the centre
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.einsum("ij,ij->i", n, v[f].mean(axis=1) - centre) > 0
    f = np.where(out[:, None], f, f[:, ::-1])
    return v, (f[:, ::-1] if inward else f)


def icosphere(radius, centre, subdivisions=5):
    import trimesh
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(s.vertices) + centre, np.asarray(s.faces)


def test_centre_of_closed_box_is_dark_and_invalid():
    v, f = box_mesh(1.0)
    scene = RayScene(v, f)
    pts = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 0.5], [3.0, 0.0, 0.0]])
    coeffs, valid, back = bake_probes(scene, pts, 4, 256)
    assert coeffs.shape == (3, 16) and valid.shape == (3,)
    np.testing.assert_allclose(coeffs[:2], 0.0, atol=1e-6)  # every ray blocked
    np.testing.assert_allclose(back[:2], 1.0)               # ... by back faces
    assert not valid[0] and not valid[1]
    # outside the box: valid, sees the cube as a blocker, no back faces
    assert valid[2] and back[2] == 0.0 and 0.0 < coeffs[2, 0] < sqrt(4 * pi)


def test_inside_an_inward_facing_room_is_valid():
    """A room modelled with normals facing inwards: rays hit front faces, the probe is valid (and dark)."""
    v, f = box_mesh(1.0, inward=True)
    coeffs, valid, back = bake_probes(RayScene(v, f), np.zeros((1, 3)), 3, 128)
    assert valid[0] and back[0] == 0.0
    np.testing.assert_allclose(coeffs[0], 0.0, atol=1e-6)


def test_probe_under_large_plane_sees_lower_hemisphere():
    h, half = 0.05, 500.0
    v = np.array([[-half, -half, h], [half, -half, h], [half, half, h], [-half, half, h]])
    f = np.array([[0, 1, 2], [0, 2, 3]])  # normal +z: seen from below it is a back face
    coeffs, valid, back = bake_probes(RayScene(v, f), np.zeros((1, 3)), 4, 4096, seed=3)
    c = coeffs[0]
    # closed form: V = 1 for z < 0. DC = 2 pi Y00 = sqrt(pi); z-coefficient = sqrt(3/4pi) * 2pi * int_-1^0 t dt
    np.testing.assert_allclose(c[0], sqrt(pi), rtol=3e-3)
    np.testing.assert_allclose(c[2], -sqrt(3 * pi) / 2.0, rtol=3e-3)
    # odd symmetry about z: all other l=1 and every m != 0 vanish; l=2 (even in z) zonal vanishes too
    np.testing.assert_allclose(c[[1, 3, 4, 5, 6, 7, 8]], 0.0, atol=1e-2)
    # half the rays hit the plane's back face: below the inside threshold (0.5) only just, so check it
    np.testing.assert_allclose(back[0], 0.5, atol=0.01)


def cap_zonal_reference(alpha, order):
    """Zonal SH of a cap of half-angle alpha about +z: z_0 = sqrt(pi)(1-c), z_l = sqrt(pi/(2l+1))(P_{l-1}-P_{l+1})."""
    c = np.cos(alpha)
    p = [legendre.legval(c, np.eye(order + 1)[l]) for l in range(order + 1)]
    z = [sqrt(pi) * (1 - c)]
    for l in range(1, order):
        z.append(sqrt(pi / (2 * l + 1)) * (p[l - 1] - p[l + 1]))
    return np.array(z)


@pytest.mark.parametrize("axis", ["z", "x"])
def test_probe_beside_sphere_matches_closed_form_cap(axis):
    r, d = 0.5, 1.25
    centre = np.array([0.0, 0.0, d]) if axis == "z" else np.array([d, 0.0, 0.0])
    v, f = icosphere(r, centre)
    coeffs, valid, _ = bake_probes(RayScene(v, f), np.zeros((1, 3)), 4, 8192, seed=1)
    cap = cap_zonal_reference(asin(r / d), 4)
    c = coeffs[0].astype(float)
    assert valid[0]
    if axis == "z":
        # zonal about +z: f_l0 = z_l * sqrt(4pi/(2l+1)) * y_l0(+z) = z_l; visibility = 1 - cap
        expect = np.zeros(16)
        expect[0] = sqrt(4 * pi) - cap[0]
        for l in range(1, 4):
            expect[l * l + l] = -cap[l]
    else:
        # cap about +x: l=0 as above; l=1: y_1,1 = -sqrt(3/4pi) x  ->  f_11 = sqrt(4pi/3) (-cap_1)(-sqrt(3/4pi)) = cap_1
        # l=2: y_2,2 = (1/4) sqrt(15/pi)(x^2-y^2), y_2,0 = (1/4) sqrt(5/pi)(3z^2-1) at +x
        expect = np.zeros(16)
        expect[0] = sqrt(4 * pi) - cap[0]
        expect[3] = cap[1]
        s = sqrt(4 * pi / 5) * -cap[2]
        expect[8] = s * 0.25 * sqrt(15 / pi)
        expect[6] = s * 0.25 * sqrt(5 / pi) * -1.0
        c = c[:9]
        expect = expect[:9]
    # tolerance: the polygonal sphere (subdivision 5) and 8192-ray quadrature, both ~1e-3 of the cap
    np.testing.assert_allclose(c, expect, atol=6e-3)


def test_probe_positions_span_box_faces():
    m = np.diag([2.0, 1.0, 0.5, 1.0])
    m[:3, 3] = (1.0, 2.0, 3.0)
    p = probe_positions(m, (3, 2, 5))
    assert p.shape == (3, 2, 5, 3)
    np.testing.assert_allclose(p[0, 0, 0], (-1.0, 1.0, 2.5))
    np.testing.assert_allclose(p[-1, -1, -1], (3.0, 3.0, 3.5))
    np.testing.assert_allclose(p[1, 0, 2], (1.0, 1.0, 3.0))


def test_bad_settings_raise_specific_errors():
    v, f = box_mesh(1.0)
    scene = RayScene(v, f)
    with pytest.raises(InvalidSettingsError, match="MB"):
        probe_positions(np.eye(4), (129, 4, 4))
    with pytest.raises(InvalidSettingsError):
        probe_positions(np.eye(4), (1, 4, 4))
    with pytest.raises(InvalidGeometryError, match="zero size"):
        probe_positions(np.diag([1.0, 0.0, 1.0, 1.0]), (4, 4, 4))
    with pytest.raises(InvalidGeometryError, match="NaN"):
        bake_probes(scene, np.array([[0.0, np.nan, 0.0]]), 4, 64)
    with pytest.raises(InvalidSettingsError):
        bake_probes(scene, np.zeros((1, 3)), 4, 0)


def test_generator_progress_and_cancel():
    v, f = box_mesh(1.0, centre=(5.0, 0.0, 0.0))
    scene = RayScene(v, f, batch=512)
    pts = np.random.default_rng(0).uniform(-1, 1, (200, 3))
    fracs = []
    gen = bake_probes_steps(scene, pts, 3, 64)
    try:
        while True:
            fracs.append(next(gen))
    except StopIteration as stop:
        coeffs, valid, back = stop.value
    assert fracs[0] == 0.0 and fracs[-1] == 1.0 and np.all(np.diff(fracs) > 0)
    assert coeffs.shape == (200, 9)
    with pytest.raises(CancelledError):
        bake_probes(scene, pts, 3, 64, progress=lambda frac: frac > 0.3)


def test_hit_backface_batch_agrees_with_intersect():
    """The lean kernel the bake uses classifies rays exactly as the full intersect query (float64 normals)."""
    v, f = icosphere(1.0, np.zeros(3), subdivisions=3)
    scene = RayScene(v, f)
    rng = np.random.default_rng(5)
    o = rng.uniform(-2, 2, (5000, 3))
    d = rng.normal(size=(5000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    hit, back = scene.hit_backface_batch(o, d)
    prim, _, back_ref = scene.intersect_batch(o, d)
    np.testing.assert_array_equal(hit, prim >= 0)
    np.testing.assert_array_equal(back, back_ref)
    inside = np.linalg.norm(o, axis=1) < 0.95
    assert back[inside].all() and not back[np.linalg.norm(o, axis=1) > 1.05].any()
