"""Shadow Strength (``Scene.shlight.shadow_strength``): the GPU picture mixed towards the unshadowed one.

Against the numpy reference of ``test_shading_gpu`` (Embree camera rays, ``reference.shade``): at strength
``s`` every pixel must be ``unshadowed + s (shadowed - unshadowed)``, where *unshadowed* is the reference
with no baked visibility, no volume and no spheres; strength 0 is that unshadowed picture and strength 1
today's shadowed one. Both the forward pass (PRT floor, volume-sampling ball) and the screen-space resolve
(no visibility: shaded from the G-buffer) are checked, under both Sun and Sky models.
"""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from shlight_addon.blender import draw, lighting_arrays, offscreen
from shlight_addon.shading import reference
from test_shading_gpu import W, H, _build_scene, _cpu_reference, camera_hits


def _gpu(scene, light_model, strength):
    dg = bpy.context.evaluated_depsgraph_get()
    view, proj = offscreen.camera_matrices(scene, dg, W, H)
    settings = draw.DrawSettings(4, "HDE", "SHADED", light_model, strength)
    rgba, depth, _report = offscreen.render_offscreen(dg, view, proj, W, H, settings)
    return dg, view, proj, rgba, depth


def _check(rgba, depth, pix, zref, expected, unocc):
    same = np.abs(depth.reshape(-1)[pix] - zref) < 2e-5
    assert same.mean() > 0.95, same.mean()
    err = np.abs(rgba.reshape(-1, 4)[pix, :3] - expected)[same] / np.maximum(unocc[same], 1e-3)
    assert np.percentile(err, 99.9) < 1e-3 and err.max() < 1e-2, (err.max(), np.percentile(err, 99.9))


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_strength_mixes_towards_the_unshadowed_picture(blank, light_model):
    require_gpu()
    scene = blank
    _build_scene(scene)
    scene.shlight.light_model = light_model
    scene.shlight.order = 4
    ref = None
    for strength in (1.0, 0.0, 0.4):
        dg, view, proj, rgba, depth = _gpu(scene, light_model, strength)
        if ref is None:
            ref = _cpu_reference(scene, dg, view, proj, "HDE", 4)
        pix, col, unocc, zref = ref
        assert ((col < 0.9 * unocc).any(axis=1)).mean() > 0.1      # there are shadows to weaken
        _check(rgba, depth, pix, zref, unocc + strength * (col - unocc), unocc)


def test_strength_in_the_screen_space_resolve(blank):
    require_gpu()
    scene = blank
    _build_scene(scene, static_visibility=False)
    scene.shlight.order = 4
    objs = [bpy.data.objects["Floor"], bpy.data.objects["Ball"]]
    for strength in (0.0, 0.7):
        dg, view, proj, rgba, depth = _gpu(scene, "CAPS", strength)
        hits = camera_hits(objs, view, proj, W, H)
        own = hits["own"]
        albedo = np.stack([np.array(lighting_arrays.material_albedo(ob.active_material).color) for ob in objs])[own]
        lit = lighting_arrays.scene_lighting(scene, dg, 4).lighting
        names = np.array(["Floor", "Ball"], dtype=object)[own]
        col = reference.shade(hits["pts"], hits["nrm"], albedo, lit, 4, None, names, draw.scene_spheres(scene))
        unocc = reference.shade(hits["pts"], hits["nrm"], albedo, lit, 4)
        assert ((col < 0.9 * unocc).any(axis=1)).mean() > 0.1
        _check(rgba, depth, hits["pix"], hits["depth"], unocc + strength * (col - unocc), unocc)


def test_reference_strength_and_scene_setting(blank):
    """The CPU reference's ``strength`` is the same mix; the scene setting reaches the draw settings."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1, 1, (50, 3)) * [2, 2, 0]
    nrm = np.tile([0.0, 0.0, 1.0], (50, 1))
    light = np.zeros((16, 3))
    light[0] = 1.0
    light[2] = 0.8
    spheres = reference.SphereSet(np.array([[0.0, 0.0, 1.0]]), np.array([0.6]), np.array([1.0]),
                                  np.array(["x"], dtype=object))
    shadowed = reference.shade(pts, nrm, 0.5, light, 4, spheres=spheres)
    open_ = reference.shade(pts, nrm, 0.5, light, 4)
    assert (shadowed < 0.9 * open_).any()
    assert np.allclose(reference.shade(pts, nrm, 0.5, light, 4, spheres=spheres, strength=0.25),
                       open_ + 0.25 * (shadowed - open_))
    assert np.allclose(reference.shade(pts, nrm, 0.5, light, 4, spheres=spheres, strength=0.0), open_)
    assert blank.shlight.shadow_strength == 1.0
    blank.shlight.shadow_strength = 0.3
    assert draw.DrawSettings.from_scene(blank).shadow_strength == pytest.approx(0.3)
