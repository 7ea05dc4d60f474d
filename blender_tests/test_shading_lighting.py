"""Lighting to SH in Blender's units, checked against closed forms and direct quadrature."""
from math import pi

import numpy as np
import pytest

from shlight_addon.errors import ShlightError
from shlight_addon.sh.basis import eval_basis
from shlight_addon.sh.sampling import fibonacci_sphere
from shlight_addon.shading import lighting

DIRS = fibonacci_sphere(200_000)
W = 4.0 * pi / len(DIRS)


def _project(values, order):
    return (eval_basis(DIRS, order) * W).T @ values


def test_sun_cap_matches_quadrature_and_irradiance():
    d = np.array([0.3, -0.5, 0.8]); d /= np.linalg.norm(d)
    angle = np.radians(20.0)
    e = np.array([3.0, 2.0, 1.0])
    sh = lighting.sun_sh(d, angle, e, 4)
    inside = (DIRS @ d) > np.cos(angle / 2)
    radiance = e / (pi * np.sin(angle / 2) ** 2)
    ref = _project(inside[:, None] * radiance[None], 4)
    np.testing.assert_allclose(sh, ref, atol=5e-3 * np.abs(ref).max())  # quadrature of a sharp cap edge
    # the true (untruncated) cap gives irradiance E on a surface facing the sun
    irr = W * np.sum((inside * np.maximum(0, DIRS @ d))[:, None] * radiance[None], axis=0)
    np.testing.assert_allclose(irr, e, rtol=5e-3)


def test_point_light_irradiance_inverse_square():
    light = lighting.PointLight(np.array([0.0, 0.0, 2.0]), 0.25, np.array([100.0, 100.0, 100.0]))
    p = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    sh = lighting.local_lights_sh(p, [light], [], 4)
    for i in range(2):
        v = light.position - p[i]
        dist = np.linalg.norm(v)
        w = v / dist
        inside = (DIRS @ w) > np.cos(np.arcsin(0.25 / dist))
        rad = 100.0 / (4 * pi * pi * 0.25 ** 2)
        ref = _project(inside * rad, 4)
        np.testing.assert_allclose(sh[i, :, 0], ref, atol=3e-3 * np.abs(ref).max())
        # facing irradiance of the true sphere light = P / (4 pi d^2)
        e = W * np.sum(inside * np.maximum(0, DIRS @ w)) * rad
        assert abs(e - 100.0 / (4 * pi * dist * dist)) < 1e-2 * e


def test_constant_world_and_equirect_projection():
    col = np.array([0.2, 0.5, 1.0])
    sh = lighting.constant_sh(col, 3)
    ref = _project(np.ones(len(DIRS))[:, None] * col[None], 3)
    np.testing.assert_allclose(sh, ref, atol=1e-4)
    # an image f(w) = 1 + 0.5 x + z^2 in Blender's equirect mapping (row 0 bottom, centre = +x)
    h, w = 256, 512
    v = (np.arange(h) + 0.5) / h
    u = (np.arange(w) + 0.5) / w
    elev = (v - 0.5) * pi
    phi = pi - 2 * pi * u
    x = np.cos(elev)[:, None] * np.cos(phi)[None]
    z = np.broadcast_to(np.sin(elev)[:, None], (h, w))
    img = np.stack([1 + 0.5 * x + z * z] * 3 + [np.ones((h, w))], axis=-1)
    got = lighting.project_blender_equirect(img, 4, max_height=64)
    fref = 1 + 0.5 * DIRS[:, 0] + DIRS[:, 2] ** 2
    ref = _project(fref, 4)
    np.testing.assert_allclose(got[:, 1], ref, atol=2e-2)
    with pytest.raises(ShlightError):
        lighting.project_blender_equirect(np.full((4, 8, 3), np.nan), 2)


def test_area_light_cap_solid_angle():
    light = lighting.AreaLight(np.array([0, 0, 3.0]), np.array([0, 0, -1.0]), 0.04, np.array([50.0] * 3))
    sh = lighting.local_lights_sh(np.zeros((1, 3)), [], [light], 4)
    # DC = radiance x solid angle / sqrt(4 pi); behind the emitter nothing
    rad = 50.0 / (pi * 0.04)  # Cycles: radiance P / (pi A) (test_shading_cycles measures it)
    np.testing.assert_allclose(sh[0, 0, 0], rad * 0.04 / 9.0 / np.sqrt(4 * pi), rtol=1e-3)
    behind = lighting.local_lights_sh(np.array([[0, 0, 4.0]]), [], [light], 4)
    assert np.abs(behind).max() < 1e-12


@pytest.mark.parametrize("theta_deg, alpha", [(0, 0.1), (60, 0.3), (85, 0.2), (95, 0.2), (100, 0.5), (30, 1.2),
                                              (90, 1.5), (120, 0.3)])
def test_cap_irradiance_matches_quadrature(theta_deg, alpha):
    """Exact cap irradiance (horizon clipped) against brute-force quadrature of cap x max(0, n.w)."""
    t = np.radians(theta_deg)
    centre = np.array([np.sin(t), 0.0, np.cos(t)])
    inside = DIRS @ centre > np.cos(alpha)
    ref = float((np.maximum(DIRS[:, 2], 0.0) * inside).sum() * W)
    got = float(lighting.cap_irradiance(np.cos(t), alpha))
    assert abs(got - ref) < 2e-3 * max(ref, 0.05) + 1e-4, (got, ref)


@pytest.mark.parametrize("d, a1, a2", [(0.3, 0.2, 0.25), (0.1, 0.5, 0.1), (1.0, 0.6, 0.6), (0.5, 0.05, 0.5),
                                       (2.0, 1.2, 1.0), (0.4, 0.1, 0.1), (0.09, 0.07, 0.1)])
def test_cap_overlap_matches_quadrature(d, a1, a2):
    """Cap-cap intersection solid angle (local-light occlusion by spheres) against quadrature."""
    from shlight_addon.shading.reference import cap_overlap
    c2 = np.array([np.sin(d), 0.0, np.cos(d)])
    ref = float(((DIRS[:, 2] > np.cos(a1)) & (DIRS @ c2 > np.cos(a2))).sum() * W)
    got = float(cap_overlap(d, a1, a2))
    assert abs(got - ref) < 5e-3 * max(ref, 0.01) + 2e-4, (got, ref)


def test_scene_lighting_models_and_too_many_suns(blank):
    """Blender scene -> Lighting under both models: the SH model puts world + suns in ``distant``; the cap
    model keeps at most MAX_SUNS suns as caps (the rest in ``distant``, with a warning), the world as cells
    whose energy is the world's (constant colour: sum of solid x radiance = 4 pi C), and ``distant_full``
    equal to the SH model's distant light."""
    import bpy
    from shlight_addon.blender import lighting_arrays
    from shlight_addon.shading.shader_source import MAX_SUNS, caps_array
    scene = blank
    world = bpy.data.worlds.new("W")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Color"].default_value = (0.2, 0.3, 0.4, 1)
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 1.5
    scene.world = world
    for i in range(MAX_SUNS + 1):
        ob = bpy.data.objects.new("Sun%d" % i, bpy.data.lights.new("Sun%d" % i, "SUN"))
        ob.data.energy = 1.0 + i
        ob.rotation_euler = (0.3 * i, 0.2, 0.0)
        scene.collection.objects.link(ob)
    dg = bpy.context.evaluated_depsgraph_get()
    sh = lighting_arrays.scene_lighting(scene, dg, 4, "SH")
    caps = lighting_arrays.scene_lighting(scene, dg, 4, "CAPS")
    assert not sh.lighting.cap_model and caps.lighting.cap_model
    assert len(caps.lighting.suns) == MAX_SUNS
    assert any("suns" in w for w in caps.warnings) and not sh.warnings
    np.testing.assert_allclose(caps.lighting.distant_full, sh.lighting.distant, atol=1e-12)
    extra = caps.lighting.distant                 # only the fifth sun: its irradiance on a facing plane
    d = np.asarray(dg.objects["Sun%d" % MAX_SUNS].matrix_world)[:3, 2]
    cos = np.maximum(DIRS @ (d / np.linalg.norm(d)), 0.0)
    irr = (eval_basis(DIRS, 4) @ extra[:, 0] * cos).sum() * W
    assert irr == pytest.approx(1.0 + MAX_SUNS, rel=0.08)      # order-4 cosine lobe: within 8%
    cells = caps.lighting.world_cells
    np.testing.assert_allclose((cells.solid[:, None] * cells.radiance).sum(0),
                               4 * pi * 1.5 * np.array([0.2, 0.3, 0.4]), rtol=1e-6)  # float32 colour
    arr = caps_array(caps.lighting, 4)            # the UBO holds what the shader reads
    assert arr[0, 0] == MAX_SUNS and arr[0, 1] == len(cells.dirs)
    bad = lighting.Lighting(4, np.zeros((16, 3)), suns=caps.lighting.suns * 2)
    with pytest.raises(ShlightError):
        caps_array(bad, 4)
    with pytest.raises(ShlightError):
        lighting_arrays.scene_lighting(scene, dg, 4, "NOPE")
