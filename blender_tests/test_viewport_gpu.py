"""The viewport's frame (``gpu_frame.draw_frame`` as the draw handler draws it, ``viewport.draw_view``)
offscreen over a played walk and a crowd (GPU): the tile-culled frame against every sphere at every pixel,
the draw options that give the same picture, and static receivers' cached buffers after an edit."""
import bpy
import numpy as np
import pytest

from helpers import make_mesh_object, require_gpu
from shlight_addon.blender import draw, gpu_frame, offscreen
from test_viewport_handler import _walker_scene, crowd_scene, draw_view, grid_floor, top_camera

W = H = 96
_top_camera = top_camera


def _render(scene, view, proj, cull, theta_min=None, size=W):
    """The handler's frame into a ``size`` x ``size`` float offscreen: ``(rgba (size, size, 4), FrameReport)``;
    ``cull`` the GPU tile cull (else every sphere at every pixel)."""
    options = gpu_frame.FrameOptions("TILES" if cull else "NONE")
    if theta_min is not None:
        options.theta_min = theta_min
    return draw_view(scene, view, proj, size, options)


def _open_sky(scene, view, proj, size=W):
    """The unoccluded frame (every blocker disabled, left so): the reference the 1% budget is relative to."""
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    return _render(scene, view, proj, True, size=size)[0]


def _crowd_3x3(light_model):
    """3 x 3 walkers 3 m apart (144 spheres) on a 9 m floor of 48 x 48 squares, under ``light_model``."""
    g = np.array([-3.0, 0.0, 3.0])
    gx, gy = np.meshgrid(g, g)
    crowd_scene(np.stack([gx.ravel(), gy.ravel()], 1), 48, 4.5)
    scene = bpy.context.scene
    scene.shlight.light_model = light_model
    return scene


def _crowd_top_view(light_model):
    """The 3 x 3 crowd at frame 9 and the orthographic top view of its floor: ``(scene, view, proj)``."""
    scene = _crowd_3x3(light_model)
    scene.frame_set(9)
    view, proj = top_camera(4.5)
    return scene, view, proj


def _add_lamp(scene):
    """A 400 W point light (0.15 m) among the 3 x 3 crowd's walkers."""
    pl = bpy.data.lights.new("Lamp", "POINT")
    pl.energy, pl.shadow_soft_size = 400.0, 0.15
    lamp_ob = bpy.data.objects.new("Lamp", pl)
    lamp_ob.location = (1.5, 1.4, 1.2)
    scene.collection.objects.link(lamp_ob)


def _spheres_centre_x(scene):
    dg = bpy.context.evaluated_depsgraph_get()
    return float(draw.scene_spheres(scene, dg).centers[:, 0].mean())


def test_shadow_follows_the_walker_and_culling_keeps_the_image(blank):
    """The walker crosses the floor under a sun from above: the shadow's centroid follows the spheres' (about
    3 m over the walk), and the tile-culled frame stays within 1% of the unoccluded value of every sphere at
    every pixel, while the tiles list fewer spheres than the frame has."""
    require_gpu()
    _walker_scene()
    scene = bpy.context.scene
    view, proj = top_camera()
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    shadow_x, walker_x, frames = [], [], []
    for frame in (1, 13, 25):
        scene.frame_set(frame)
        culled, rep = _render(scene, view, proj, True)
        counts, _suns, _idx = rep.tile_lists.read_lists()
        full, _ = _render(scene, view, proj, False)
        for b in blockers:
            b.shlight.blocker_enabled = False
        open_sky, _ = _render(scene, view, proj, True)
        for b in blockers:
            b.shlight.blocker_enabled = True
        covered = open_sky[..., 3] > 0.5
        assert covered.mean() > 0.5
        unocc = open_sky[..., 1]
        assert np.max(np.abs(culled[..., 1] - full[..., 1])[covered] / unocc[covered]) < 0.01
        assert counts.min() < rep.spheres == len(blockers)               # it culls
        dark = np.where(covered, 1.0 - culled[..., 1] / np.maximum(unocc, 1e-6), 0.0)
        w = np.where(dark > 0.5 * dark.max(), dark, 0.0)
        cols = (np.arange(W) + 0.5) / W * 6.0 - 3.0                      # pixel centre -> world x
        shadow_x.append(float((w.sum(axis=0) * cols).sum() / w.sum()))
        walker_x.append(_spheres_centre_x(scene))
        frames.append(culled[..., 1].copy())
    assert np.abs(frames[0] - frames[-1]).max() > 0.05                 # the image changes
    assert shadow_x[-1] - shadow_x[0] > 2.0, shadow_x
    np.testing.assert_allclose(shadow_x, walker_x, atol=0.4)


@pytest.mark.parametrize("light_model, sun_below", [
    ("CAPS", False),
    ("SH", False),
    ("CAPS", True)])
def test_floor_above_the_crowd_seen_from_below_keeps_its_shadows(blank, light_model, sun_below):
    """A two-sided floor 2 m above the 3 x 3 crowd (a balcony), seen from below: the shader flips the back
    faces' normals, so the spheres under the floor shadow its underside, and the tile cull must keep them
    (the tile's normals point down there): culled vs every sphere at every pixel < 1% of the unoccluded value
    at every covered pixel, with shadows; also with the sun below the floor (shining up)."""
    require_gpu()
    scene = _crowd_3x3(light_model)
    scene.objects["Floor"].location.z += 2.0
    if sun_below:
        scene.objects["Sun"].rotation_euler = (np.pi, 0.0, 0.0)     # shining along +Z, onto the underside
    scene.frame_set(9)
    _view, proj = top_camera(4.5)
    view = np.diag([-1.0, 1.0, -1.0, 1.0])            # at z = -10 looking up +Z (x mirrored)
    view[2, 3] = -10.0
    culled, rep = _render(scene, view, proj, True)
    counts, _suns, _idx = rep.tile_lists.read_lists()
    full, _ = _render(scene, view, proj, False)
    open_sky = _open_sky(scene, view, proj)
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    shadow = 1.0 - full[..., 1][covered] / open_sky[..., 1][covered]
    print("floor above the crowd from below (%s%s): max %.3f%%, shadow up to %.2f, %.1f spheres per tile"
          % (light_model, ", sun below" if sun_below else "", 100 * rel.max(), shadow.max(), counts[counts > 0].mean()))
    assert shadow.max() > 0.05
    assert rel.max() < 0.01
    assert counts[counts > 0].mean() < rep.spheres      # it still culls (lists of the tiles' receiver layers)


def _frame(scene, view, proj, **options):
    """The tile-culled frame drawn offscreen with ``DrawSettings`` options: ``(rgba, DrawReport)``."""
    settings = draw.DrawSettings.from_scene(scene)
    settings.culling = "TILES"
    for k, v in options.items():
        setattr(settings, k, v)
    rgba, _depth, report = offscreen.render_offscreen(bpy.context.evaluated_depsgraph_get(), view, proj, W, H,
                                                      settings)
    return rgba, report


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_unit_visibility_variant_draws_the_same_frame(blank, light_model):
    """Receivers with no PRT bake that sample no volume (the floor and walkers here) are drawn with the
    ``unit_vs`` variant (``DrawSettings.unit_vs_variant``; V_s = 1: no visibility varyings, no static fractions
    of the suns and cells); the 3 x 3 crowd's frame must equal the general variant's (float rounding only)."""
    require_gpu()
    scene, view, proj = _crowd_top_view(light_model)
    unit, rep_unit = _frame(scene, view, proj, unit_vs_variant=True)
    general, rep_general = _frame(scene, view, proj, unit_vs_variant=False)
    assert rep_unit.unit_vs_draws == rep_unit.draws == 10 and rep_general.unit_vs_draws == 0
    covered = general[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(unit[..., :3] - general[..., :3])[covered].max() / float(general[..., :3][covered].max())
    print("unit V_s variant (%s): max difference %.2e of the brightest pixel" % (light_model, rel))
    assert rel < 1e-5


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_one_opacity_table_block_gives_the_texture_path_image(blank, light_model):
    """When every sphere of the frame has the same opacity the shader reads that opacity's table row from a
    uniform block (``DrawSettings.table_ubo``, ``SHD_TABLE_UBO``) instead of the row-set texture: the same
    samples and arithmetic, so the 3 x 3 crowd's frame must come out the same (float32 rounding only); with
    two opacities the texture path stays (and is held to the CPU reference by test_shading_gpu)."""
    require_gpu()
    scene, view, proj = _crowd_top_view(light_model)
    texture, rep_tex = _frame(scene, view, proj, table_ubo=False)
    block, rep_block = _frame(scene, view, proj, table_ubo=True)
    assert rep_block.table_block and not rep_tex.table_block
    covered = texture[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(block[..., :3] - texture[..., :3])[covered] / float(texture[..., 1][covered].max())
    assert rel.max() < 1e-6, rel.max()
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    blockers[0].shlight.opacity = 0.5                    # two opacities: back to the texture
    assert not _frame(scene, view, proj, table_ubo=True)[1].table_block


def test_static_receiver_buffers_are_kept_until_an_edit(blank):
    """A static floor's buffers are made once and drawn from the cache while nothing changes; moving one of its
    vertices (an edit of the mesh: the depsgraph handler drops its buffers) draws the moved floor, the same
    picture as a draw with every cache dropped, and a wave modifier (it deforms) is drawn as it deforms."""
    require_gpu()
    from shlight_addon.blender import receiver_cache
    v, t = grid_floor(8, 2.0)
    floor = make_mesh_object("Floor", v, t)
    floor.shlight.role = "STATIC"
    e = bpy.data.objects.new("S", None)
    bpy.context.scene.collection.objects.link(e)
    e.empty_display_type, e.empty_display_size, e.location = "SPHERE", 0.4, (0.3, 0.2, 0.6)
    e.shlight.kind = "BLOCKER"
    scene = bpy.context.scene
    view, proj = top_camera(2.5)
    side = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, -10.0], [0, 0, 0, 1.0]])   # from -Y

    def fresh():
        draw.clear_caches()
        return _render(scene, side, proj, False)[0]
    first, _ = _render(scene, side, proj, False)
    entry = receiver_cache.entries()[("Floor", floor.session_uid)]
    again, _ = _render(scene, side, proj, False)
    assert receiver_cache.entries()[("Floor", floor.session_uid)] is entry and entry.batch is not None
    assert np.array_equal(first, again)
    centre = int(np.argmin(np.linalg.norm(v - [0.0, 0.0, 0.0], axis=1)))
    floor.data.vertices[centre].co.z += 0.8                 # a peak in the middle of the floor
    floor.data.update()
    edited, _ = _render(scene, side, proj, False)
    assert np.abs(edited[..., 3] - first[..., 3]).sum() > 5     # the peak is seen from the side
    np.testing.assert_array_equal(edited, fresh())
    floor.modifiers.new("Wave", "WAVE")
    scene.frame_set(3)
    wave3, _ = _render(scene, side, proj, False)
    np.testing.assert_array_equal(wave3, fresh())
    scene.frame_set(9)
    wave9, _ = _render(scene, side, proj, False)
    assert np.abs(wave9 - wave3).max() > 0.01
    np.testing.assert_array_equal(wave9, fresh())
