"""Shadow Strength in the live viewport (the handler's frame, ``gpu_frame.draw_frame`` with the tile cull).

The tile cull folds far spheres into each tile's log; the strength's unshadowed term must not use it, so the
live viewport honours ``Scene.shlight.shadow_strength`` as the offscreen render (which keeps every sphere)
does. On the 3 x 3 crowd of ``test_viewport_gpu`` (top view, perspective under the cap model, a lamp among
the walkers):

* strength 0 equals the unshadowed picture, the same frame with every sphere disabled (nothing to cull or
  fold; the floor and walkers have no baked visibility), within 1e-3 of that unoccluded value;
* strength 0.5 equals the midpoint of the strength-0 and strength-1 culled pictures (float rounding), and
  the midpoint of the unshadowed and the unculled (every sphere kept) pictures within the culling's 1%
  budget (``test_crowd_culled_frame_matches_unculled_within_one_percent``).
"""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from test_viewport_gpu import _add_lamp, _crowd_3x3, _render, _top_camera


def _perspective():
    from mathutils import Matrix, Vector
    eye = Vector((0.0, -8.0, 5.0))
    rot = (Vector((0.0, 0.0, 0.5)) - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    view = np.array((Matrix.Translation(eye) @ rot).inverted())
    f, n, fa = 1.0 / np.tan(np.radians(30.0)), 0.1, 100.0
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]])
    return view, proj


@pytest.mark.parametrize("light_model, camera, lamp", [("CAPS", "top", False), ("SH", "top", False),
                                                       ("CAPS", "top", True), ("CAPS", "perspective", False)])
def test_live_viewport_strength_uses_the_unshadowed_light(blank, light_model, camera, lamp):
    require_gpu()
    scene = _crowd_3x3(light_model)
    if lamp:
        _add_lamp(scene)
    scene.frame_set(9)
    view, proj = _top_camera(4.5) if camera == "top" else _perspective()
    pics = {}
    for s in (0.0, 0.5, 1.0):
        scene.shlight.shadow_strength = s
        pics[s], rep = _render(scene, view, proj, True)
        assert rep.culling == "TILES"
    counts, _suns, _idx = rep.tile_lists.read_lists()
    assert (counts[counts > 0] < rep.spheres).any()     # the tile cull left spheres out of some lists
    scene.shlight.shadow_strength = 1.0
    full, _ = _render(scene, view, proj, False)         # every sphere kept
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    open_sky, _ = _render(scene, view, proj, True)
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.3
    unocc = open_sky[..., :3][covered]
    den = np.maximum(unocc, 1e-4)
    shadowed = (pics[1.0][..., :3][covered] < 0.9 * unocc).any(axis=1)
    assert shadowed.mean() > 0.02                       # there are shadows to weaken

    err0 = np.abs(pics[0.0][..., :3][covered] - unocc) / den
    mid = 0.5 * (pics[0.0] + pics[1.0])[..., :3][covered]
    err_mid = np.abs(pics[0.5][..., :3][covered] - mid) / den
    mid_ref = 0.5 * (unocc + full[..., :3][covered])
    err_ref = np.abs(pics[0.5][..., :3][covered] - mid_ref) / den
    print("strength in the live viewport (%s, %s%s): strength 0 vs unshadowed max %.2e (mean %.2e); "
          "0.5 vs midpoint of 0 and 1 max %.2e; vs midpoint of unshadowed and unculled max %.4f"
          % (light_model, camera, ", lamp" if lamp else "", err0.max(), err0.mean(), err_mid.max(), err_ref.max()))
    assert err0.max() < 1e-3
    assert err_mid.max() < 1e-3
    assert err_ref.max() < 0.01
