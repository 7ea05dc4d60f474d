"""The draw callback's drawing code (viewport.draw_frame) offscreen over a played walk (GPU)."""
import bpy
import numpy as np
import pytest

from helpers import require_gpu
from shlight_addon.blender import viewport
from test_viewport_handler import _walker_scene, crowd_scene

W = H = 96


def _render(scene, view, proj, cull, theta_min=None, size=W):
    """``viewport.draw_frame`` into a ``size`` x ``size`` float offscreen: ``(rgba (size, size, 4), plan)``."""
    import gpu
    off = gpu.types.GPUOffScreen(size, size, format="RGBA32F")
    extra = () if theta_min is None else (theta_min,)
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=(0, 0, 0, 0), depth=1.0)
            plan = viewport.draw_frame(scene, bpy.context.evaluated_depsgraph_get(), view, proj, cull, *extra)
            rgba = np.array(fb.read_color(0, 0, size, size, 4, 0, "FLOAT").to_list(), dtype=np.float32)
    finally:
        off.free()
    return rgba.reshape(size, size, 4), plan


def _open_sky(scene, view, proj, size=W):
    """The unoccluded frame (every blocker disabled, left so): the reference the 1% budget is relative to."""
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    return _render(scene, view, proj, True, size=size)[0]


def _render_th(scene, view, proj, theta_deg):
    return _render(scene, view, proj, True, np.radians(theta_deg))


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
    view, proj = _top_camera(4.5)
    return scene, view, proj


def _add_lamp(scene):
    """A 400 W point light (0.15 m) among the 3 x 3 crowd's walkers."""
    pl = bpy.data.lights.new("Lamp", "POINT")
    pl.energy, pl.shadow_soft_size = 400.0, 0.15
    lamp_ob = bpy.data.objects.new("Lamp", pl)
    lamp_ob.location = (1.5, 1.4, 1.2)
    scene.collection.objects.link(lamp_ob)


def _top_camera(half=3.0):
    """Orthographic top view of a floor of half-size ``half`` (m): world (x, y) -> pixel column/row linearly."""
    view = np.eye(4)
    view[2, 3] = -10.0                     # camera at z = 10 looking down -Z
    proj = np.diag([1 / half, 1 / half, -2.0 / 19.9, 1.0])
    proj[2, 3] = -(20.0 + 0.1) / 19.9
    return view, proj


def test_shadow_follows_the_walker_and_culling_keeps_the_image(blank):
    require_gpu()
    floor, body, carrier = _walker_scene()
    scene = bpy.context.scene
    view, proj = _top_camera()
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    shadow_x, walker_x, frames = [], [], []
    for frame in (1, 13, 25):
        scene.frame_set(frame)
        culled, plan = _render(scene, view, proj, True)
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
        assert plan.mean_spheres_per_triangle() < len(plan.spheres)     # it culls
        dark = np.where(covered, 1.0 - culled[..., 1] / np.maximum(unocc, 1e-6), 0.0)
        w = np.where(dark > 0.5 * dark.max(), dark, 0.0)
        cols = (np.arange(W) + 0.5) / W * 6.0 - 3.0                      # pixel centre -> world x
        shadow_x.append(float((w.sum(axis=0) * cols).sum() / w.sum()))
        walker_x.append(float(plan.spheres.centers[:, 0].mean()))
        frames.append(culled[..., 1].copy())
    assert np.abs(frames[0] - frames[-1]).max() > 0.05                 # the image changes
    assert shadow_x[-1] - shadow_x[0] > 2.0, shadow_x
    np.testing.assert_allclose(shadow_x, walker_x, atol=0.4)


@pytest.mark.parametrize("light_model, lamp", [("CAPS", False), ("SH", False), ("CAPS", True), ("SH", True)])
def test_crowd_culled_frame_matches_unculled_within_one_percent(blank, monkeypatch, light_model, lamp):
    """3 x 3 walkers (144 spheres) on a 9 m floor, top view: culled (+ folded far spheres) vs unculled
    frames differ by < 1% of the unoccluded value at every covered pixel (max; mean printed), while a
    pixel loops over far fewer spheres; under both distant-light models (under CAPS the sun is a cap the
    shader occludes sphere by sphere, and the culling guards it). Under CAPS the floor's threshold follows
    the world's share of its value (``culling.fold_shares``): its lists are shorter than with the plain
    threshold while every sphere its sun loop tests stays."""
    require_gpu()
    scene = _crowd_3x3(light_model)
    if lamp:                       # a point light among the walkers: occluded sphere by sphere, like the suns
        _add_lamp(scene)
    scene.frame_set(9)
    view, proj = _top_camera(4.5)
    culled, plan = _render(scene, view, proj, True)
    full, _ = _render(scene, view, proj, False)
    with monkeypatch.context() as m:                   # the plain threshold everywhere
        m.setattr(viewport, "_fold_share", lambda *args: None)
        plain = viewport.prepare_frame(scene, bpy.context.evaluated_depsgraph_get(), True).by_name()["Floor"]
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    for b in blockers:
        b.shlight.blocker_enabled = False
    open_sky, _ = _render(scene, view, proj, True)
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    shadowed = full[..., 1][covered] < 0.9 * open_sky[..., 1][covered]
    fl = plan.by_name()["Floor"]
    floor_spt = float((fl.lists.counts * np.diff(fl.clusters.triangle_offsets)).sum() / len(fl.triangles))
    print("crowd GPU (%s) culled vs unculled: max %.3f%% mean %.4f%%, spheres per triangle %.1f (floor %.1f) of %d"
          % (light_model, 100 * rel.max(), 100 * rel.mean(), plan.mean_spheres_per_triangle(), floor_spt, len(plan.spheres)))
    assert shadowed.mean() > 0.02                      # there are shadows to get wrong
    assert rel.max() < 0.01
    # the floor under the crowd culls (less with a lamp among the walkers: spheres that may cover it stay)
    assert floor_spt < len(plan.spheres) / (1.5 if lamp else 3.0)
    if light_model == "CAPS":                          # and its sun loop tests only the spheres near the sun
        sun_spt = float((fl.lists.sun_counts * np.diff(fl.clusters.triangle_offsets)).sum() / len(fl.triangles))
        plain_spt = float((plain.lists.counts * np.diff(plain.clusters.triangle_offsets)).sum() / len(fl.triangles))
        print("floor sun loop: %.1f spheres per triangle; with the plain threshold %.1f per triangle"
              % (sun_spt, plain_spt))
        assert sun_spt < floor_spt
        np.testing.assert_array_equal(fl.lists.sun_counts, plain.lists.sun_counts)
        assert floor_spt < (0.9 if lamp else 0.5) * plain_spt   # a lamp among them: its guard keeps most


@pytest.mark.parametrize("lamp", [False, True])
def test_log_fold_shortens_the_walkers_lists_and_keeps_the_image(blank, monkeypatch, lamp):
    """Cap model, 3 x 3 crowd in perspective: with ``viewport.LOG_FOLD`` the walkers' clusters (curved) list only
    their near spheres and start each pixel's log sum with the far ones' (``SphereLists.pixel_log``): their
    lists are far shorter than with proxies, and the frame stays within 1% of the unoccluded value of the
    unculled one at every covered pixel (with a lamp among the walkers too: what may cover it stays listed).
    The SH light model (its distant SH holds the sun) does not fold into the log."""
    require_gpu()
    scene = _crowd_3x3("CAPS")
    if lamp:
        _add_lamp(scene)
    scene.frame_set(9)
    from mathutils import Matrix, Vector
    eye = Vector((0.0, -8.0, 5.0))
    rot = (Vector((0.0, 0.0, 0.5)) - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    view = np.array((Matrix.Translation(eye) @ rot).inverted())
    f, n, fa = 1.0 / np.tan(np.radians(30.0)), 0.1, 100.0
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]])

    def walker_spt(plan):
        rs = [r for r in plan.receivers if r.name != "Floor"]
        return float(sum((r.lists.counts * np.diff(r.clusters.triangle_offsets)).sum() for r in rs)
                     / sum(len(r.triangles) for r in rs))
    folded, plan = _render(scene, view, proj, True)
    walkers = [r for r in plan.receivers if r.name != "Floor"]
    assert all(r.lists.pixel_log is not None and np.any(r.lists.pixel_log != 0.0) for r in walkers)
    with monkeypatch.context() as m:
        m.setattr(viewport, "LOG_FOLD", False)
        proxied, plan_p = _render(scene, view, proj, True)
    full, _ = _render(scene, view, proj, False)
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    open_sky, _ = _render(scene, view, proj, True)
    covered = open_sky[..., 3] > 0.5
    rel = np.abs(folded[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    rel_p = np.abs(proxied[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    print("log fold%s: walker spheres per triangle %.1f (proxies %.1f); culled vs unculled max %.3f%% "
          "(proxies %.3f%%)" % (" with a lamp" if lamp else "", walker_spt(plan), walker_spt(plan_p),
                                100 * rel.max(), 100 * rel_p.max()))
    assert covered.mean() > 0.3
    assert rel.max() < 0.01
    # (a lamp among the walkers: the spheres that may cover it from a cluster stay listed, most of them here)
    assert walker_spt(plan) < (0.9 if lamp else 0.5) * walker_spt(plan_p)
    import types                                       # the panel says how many patches fold into the log
    monkeypatch.setitem(viewport._state, "last", plan)
    scene.shlight.viewport_enabled = True
    ctx = types.SimpleNamespace(scene=scene, view_layer=bpy.context.view_layer, space_data=None)
    n = sum(int(np.count_nonzero(np.any(r.lists.pixel_log != 0.0, axis=1))) for r in walkers)
    assert "%d curved patches sum their far spheres once per patch" % n in [t for _i, t in
                                                                           viewport.status_lines(ctx)]
    scene.shlight.light_model = "SH"
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = True
    sh_plan = viewport.prepare_frame(scene, bpy.context.evaluated_depsgraph_get(), True, view_matrix=view,
                                     projection_matrix=proj)
    assert all(r.lists.pixel_log is None for r in sh_plan.receivers)


@pytest.mark.parametrize("light_model, sun_below", [("CAPS", False), ("SH", False), ("CAPS", True)])
def test_floor_above_the_crowd_seen_from_below_keeps_its_shadows(blank, monkeypatch, light_model, sun_below):
    """A two-sided floor 2 m above the 3 x 3 crowd (a balcony), seen from below: the shader flips the back
    faces' normals, so the spheres under the floor shadow its underside. The culling must see those clusters
    with their cone flipped (before this it dropped those spheres as below the up-facing cone: 10% / 18% of the
    unoccluded value off under CAPS / SH): culled vs unculled < 1% at every covered pixel, with shadows. With
    the sun below the floor (shining up) the flipped clusters also fold by the world's share (< 1 there)."""
    require_gpu()
    scene = _crowd_3x3(light_model)
    scene.objects["Floor"].location.z += 2.0
    if sun_below:
        scene.objects["Sun"].rotation_euler = (np.pi, 0.0, 0.0)     # shining along +Z, onto the underside
    shares = []
    real = viewport._fold_share
    monkeypatch.setattr(viewport, "_fold_share", lambda *a: shares.append(real(*a)) or shares[-1])
    scene.frame_set(9)
    _view, proj = _top_camera(4.5)
    view = np.diag([-1.0, 1.0, -1.0, 1.0])            # at z = -10 looking up +Z (x mirrored)
    view[2, 3] = -10.0
    culled, plan = _render(scene, view, proj, True)
    full, _ = _render(scene, view, proj, False)
    open_sky = _open_sky(scene, view, proj)
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / open_sky[..., 1][covered]
    shadow = 1.0 - full[..., 1][covered] / open_sky[..., 1][covered]
    fl = plan.by_name()["Floor"]
    print("floor above the crowd from below (%s%s): max %.3f%%, shadow up to %.2f, %.1f spheres per floor cluster"
          % (light_model, ", sun below" if sun_below else "", 100 * rel.max(), shadow.max(), fl.lists.counts.mean()))
    assert shadow.max() > 0.05
    assert rel.max() < 0.01
    assert fl.lists.counts.mean() < len(plan.spheres)      # it still culls
    if sun_below:
        assert shares[0] is not None and shares[0].min() < 0.5   # the flipped floor clusters' world share


def test_world_share_is_used_only_where_the_floor_is_seen_from_its_front(blank, monkeypatch):
    """Under CAPS a two-sided floor folds by the world's share only when this frame's camera sees its front
    (its flipped back faces have the sun below their horizon): from above its shares are the world's (~0.1)
    and its lists shorter than with the plain threshold; from below, without a camera, or with more suns
    than the shader lights as caps (the rest are SH, folded like the world but not guarded) its shares are 1
    (CPU plan only)."""
    scene = _crowd_3x3("CAPS")
    scene.frame_set(9)
    dg = bpy.context.evaluated_depsgraph_get()
    top_view, proj = _top_camera(4.5)
    below_view = np.diag([1.0, -1.0, -1.0, 1.0])
    below_view[2, 3] = -10.0                           # at z = -10 looking up +Z
    real = viewport._fold_share
    got = {}

    def spy(*args):                                    # one call per part of the plan, in receiver order
        out = real(*args)
        got["share"].append(out)
        return out
    monkeypatch.setattr(viewport, "_fold_share", spy)

    def floor_plan(view=None):
        got["share"] = []
        plan = viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=None if view is None
                                      else proj)
        names = [rp.name for rp in plan.receivers]
        sizes = [len(rp.clusters) for rp in plan.receivers]
        k = names.index("Floor")
        share = (None if not got["share"] or any(x is None for x in got["share"])
                 else np.concatenate(got["share"]))
        rows = slice(sum(sizes[:k]), sum(sizes[:k + 1]))
        return plan.by_name()["Floor"].lists.counts, (None if share is None else share[rows])
    with monkeypatch.context() as m:
        m.setattr(viewport, "_fold_share", lambda *args: None)
        plain, _ = floor_plan(top_view)
    above, share_above = floor_plan(top_view)
    _below, share_below = floor_plan(below_view)
    _blind, share_blind = floor_plan()
    print("floor: plain %.1f spheres per cluster, by share %.1f; shares above %.3f, below %.3f, no camera %.3f"
          % (plain.mean(), above.mean(), share_above.max(), share_below.min(), share_blind.min()))
    assert share_above.max() < 0.15 and above.mean() < 0.6 * plain.mean()
    assert np.all(share_below == 1.0) and np.all(share_blind == 1.0)
    from shlight_addon.shading.shader_source import MAX_SUNS
    for k in range(MAX_SUNS):                          # one sun more than the caps: it goes into the SH part,
        sun = bpy.data.lights.new("Extra%d" % k, "SUN")  # which folding would occlude unguarded
        sun.energy = 0.2
        scene.collection.objects.link(bpy.data.objects.new("Extra%d" % k, sun))
    dg = bpy.context.evaluated_depsgraph_get()
    assert floor_plan(top_view)[1] is None


def test_cell_subsets_kept_across_frames_follow_a_lighting_change(blank, monkeypatch):
    """The world-cell subset blocks are reused by later frames while the lighting is the same
    (``draw._caps_subsets``); after the world turns orange and the sun dims, a frame drawn with the reused
    cache equals one drawn with all cells (and differs from the frame before the change)."""
    require_gpu()
    from shlight_addon.blender import draw
    scene = _crowd_3x3("CAPS")
    scene.frame_set(9)
    view, proj = _top_camera(4.5)
    before, _ = _render(scene, view, proj, True)
    assert draw._caps_subsets["ubos"]                  # the floor's groups used subsets, now cached
    scene.world.color = (0.3, 0.15, 0.02)
    scene.objects["Sun"].data.energy = 1.0
    after, _ = _render(scene, view, proj, True)
    monkeypatch.setattr(draw, "CELL_SUBSETS", False)
    full, _ = _render(scene, view, proj, True)
    covered = full[..., 3] > 0.5
    scale = float(full[..., 1][covered].max())
    assert np.abs(after[..., :3] - full[..., :3])[covered].max() / scale < 1e-5
    assert np.abs(before[..., :3] - full[..., :3])[covered].max() / scale > 0.05


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_unit_visibility_variant_draws_the_same_frame(blank, monkeypatch, light_model):
    """Receivers with no PRT bake that sample no volume (the floor and walkers here) are drawn with the
    ``unit_vs`` variant (V_s = 1: no visibility varyings, no static fractions of the suns and cells); the
    3 x 3 crowd's culled frame must equal the general variant's (float rounding only). Both frames are planned
    with real cones (``WIDE_CONES`` = pi: no skip on the second frame): with the log fold, cones of pi also fold
    a walker cluster's far spheres below its horizon, which the exact cones drop (~7e-5 of the brightest
    pixel here), and this test is about the variant."""
    require_gpu()
    from shlight_addon.blender import draw
    monkeypatch.setattr(viewport, "WIDE_CONES", np.pi)
    scene, view, proj = _crowd_top_view(light_model)
    used = []
    real = draw.get_shader

    def spy(*args, **kw):
        used.append(bool(kw.get("unit_vs")))
        return real(*args, **kw)
    monkeypatch.setattr(draw, "get_shader", spy)
    unit, _ = _render(scene, view, proj, True)
    assert any(used)
    monkeypatch.setattr(draw, "UNIT_VS_VARIANT", False)
    used.clear()
    general, _ = _render(scene, view, proj, True)
    assert not any(used)
    covered = general[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(unit[..., :3] - general[..., :3])[covered].max() / float(general[..., :3][covered].max())
    print("unit V_s variant (%s): max difference %.2e of the brightest pixel" % (light_model, rel))
    assert rel < 1e-5


def test_perspective_crowd_with_small_clusters_keeps_every_pixel(blank, monkeypatch):
    """The benchmark's crowd (16 walkers on a 15 m floor, perspective view, 512 x 512) with 0.5 m clusters:
    many small draw groups per walker (and a depth pre-pass per shader variant). Culled and unculled
    frames still differ by < 1% of the open-sky value at every covered pixel."""
    require_gpu()
    from mathutils import Matrix, Vector
    monkeypatch.setattr(viewport, "CLUSTER_CELL", 0.5)
    monkeypatch.setattr(viewport, "DEFORMING_CLUSTER_CELL", 0.5)
    viewport.clear_caches()
    gx, gy = np.meshgrid(np.arange(4) * 3.5 - 5.25, np.arange(4) * 3.5 - 5.25)
    crowd_scene(np.stack([gx.ravel(), gy.ravel()], 1), 96, 7.5)
    scene = bpy.context.scene
    scene.shlight.light_model = "SH"
    scene.frame_set(9)
    eye, target = Vector((0.0, -13.0, 11.0)), Vector((0.0, 0.0, 0.0))
    rot = (target - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
    view = np.array((Matrix.Translation(eye) @ rot).inverted())
    f, n, fa = 1.0 / np.tan(np.radians(25.0)), 0.1, 100.0
    proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]])
    size = 512
    culled, _ = _render(scene, view, proj, True, size=size)
    full, _ = _render(scene, view, proj, False, size=size)
    for b in [o for o in scene.objects if o.shlight.kind == "BLOCKER"]:
        b.shlight.blocker_enabled = False
    open_sky, _ = _render(scene, view, proj, False, size=size)
    covered = open_sky[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(culled[..., 1] - full[..., 1])[covered] / np.maximum(open_sky[..., 1][covered], 1e-6)
    assert rel.max() < 0.01, (rel.max(), int((rel > 0.01).sum()))



@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_one_opacity_table_block_gives_the_texture_path_image(blank, monkeypatch, light_model):
    """When every sphere of the frame has the same opacity the shader reads that opacity's table row from a
    uniform block (``SHD_TABLE_UBO``) instead of the row-set texture: the same samples and arithmetic, so
    the 3 x 3 crowd's culled frame must come out the same (float32 rounding only); with two opacities the
    texture path stays (and is held to the CPU reference by test_shading_gpu)."""
    require_gpu()
    from shlight_addon.blender import draw
    scene, view, proj = _crowd_top_view(light_model)
    monkeypatch.setattr(viewport, "WIDE_CONES", np.pi)   # both renders plan the walkers alike (real cones)
    used = []
    real = draw.blocker_table_ubo
    monkeypatch.setattr(draw, "blocker_table_ubo", lambda *a: used.append(1) or real(*a))
    monkeypatch.setattr(draw, "TABLE_UBO", False)
    texture, _ = _render(scene, view, proj, True)
    assert not used
    monkeypatch.setattr(draw, "TABLE_UBO", True)
    block, _ = _render(scene, view, proj, True)
    assert used                                          # the block path really ran
    covered = texture[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(block[..., :3] - texture[..., :3])[covered] / float(texture[..., 1][covered].max())
    assert rel.max() < 1e-6, rel.max()
    blockers = [o for o in scene.objects if o.shlight.kind == "BLOCKER"]
    blockers[0].shlight.opacity = 0.5                    # two opacities: back to the texture
    used.clear()
    _render(scene, view, proj, True)
    assert not used


@pytest.mark.parametrize("camera", ["top", "below", "perspective"])
def test_world_cell_subsets_keep_the_image(blank, monkeypatch, camera):
    """Cap model: a floor group whose pixels all face up (the camera strictly in front of all its triangles)
    loops over the world cells above its horizon only (the others add exactly zero): the frame must be the
    same as with all cells, and the subset really used. Seen from below (the two-sided floor's back faces,
    whose shading normal flips) the groups loop over the cells below the floor instead (the flipped cone),
    and the frame must again be the same. Every frame is planned with real cones (as in
    ``test_unit_visibility_variant_draws_the_same_frame``)."""
    require_gpu()
    from shlight_addon.blender import draw
    monkeypatch.setattr(viewport, "WIDE_CONES", np.pi)
    scene = _crowd_3x3("CAPS")
    scene.frame_set(9)
    view, proj = _top_camera(4.5)
    below = camera == "below"
    if below:                                   # camera at z = -10 looking up +Z (x mirrored)
        view = np.diag([-1.0, 1.0, -1.0, 1.0])
        view[2, 3] = -10.0
    elif camera == "perspective":
        from mathutils import Matrix, Vector
        eye = Vector((0.0, -7.0, 6.0))
        rot = (Vector((0.0, 0.0, 0.0)) - eye).to_track_quat("-Z", "Y").to_matrix().to_4x4()
        view = np.array((Matrix.Translation(eye) @ rot).inverted())
        f, n, fa = 1.0 / np.tan(np.radians(30.0)), 0.1, 100.0
        proj = np.array([[f, 0, 0, 0], [0, f, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)], [0, 0, -1, 0]])
    used = []
    real_cd = draw._cluster_draws

    def spy(entry, rp, *a, **k):                 # which receiver's groups got a cell subset
        out = real_cd(entry, rp, *a, **k)
        used.extend(rp.name == "Floor" and g[3] is not None for g in (out or ()))
        return out
    monkeypatch.setattr(draw, "_cluster_draws", spy)
    monkeypatch.setattr(draw, "CELL_SUBSETS", False)
    full, _ = _render(scene, view, proj, True)
    monkeypatch.setattr(draw, "CELL_SUBSETS", True)
    sub, _ = _render(scene, view, proj, True)
    covered = full[..., 3] > 0.5
    assert covered.mean() > 0.5
    rel = np.abs(sub[..., :3] - full[..., :3])[covered] / float(full[..., 1][covered].max())
    assert rel.max() < 1e-5, rel.max()
    assert any(used)                            # the floor's groups use a subset (from below: the flipped one)
    if camera == "top":                         # then from below with the caches of the view from above
        view = np.diag([-1.0, 1.0, -1.0, 1.0])
        view[2, 3] = -10.0
        used.clear()
        sub_below, _ = _render(scene, view, proj, True)
        monkeypatch.setattr(draw, "CELL_SUBSETS", False)
        full_below, _ = _render(scene, view, proj, True)
        cov = full_below[..., 3] > 0.5
        rel = np.abs(sub_below[..., :3] - full_below[..., :3])[cov] / float(full_below[..., 1][cov].max())
        assert rel.max() < 1e-5 and any(used)


@pytest.mark.parametrize("light_model", ["CAPS", "SH"])
def test_wide_coned_walkers_skip_the_cone_pass_and_keep_the_image(blank, monkeypatch, light_model):
    """Deforming receivers whose cluster cones were all wider than ``viewport.WIDE_CONES`` (bodies) take cones of
    pi on the next frames (``_skip_cones``: they drop no listed sphere; under the log fold they also fold the
    far spheres below a cluster's horizon, within the culling's budget): the walkers' second plan has them, the
    frame is the one with real cones (within the culling's own budget) and within 1% of the unculled frame,
    and a flat deforming receiver (a plane with a shape key) keeps making real cones."""
    require_gpu()
    scene = _crowd_3x3(light_model)
    bpy.ops.mesh.primitive_plane_add(size=1.0, location=(1.5, 1.5, 0.3))
    flag = bpy.context.active_object
    flag.shape_key_add(name="Basis")
    flag.shape_key_add(name="Lift").data[0].co.z += 0.01        # deforming, still (nearly) flat
    flag.data.shape_keys.key_blocks["Lift"].value = 1.0
    flag.shlight.role = "DYNAMIC"
    view, proj = _top_camera(4.5)
    cones = {}
    real = viewport.ReceiverPlan.__init__

    def spy(self, obj, arrays, clusters, lists, draw_mesh=None, cones_=None, *a, **k):
        cones.setdefault(obj.name, []).append(None if cones_ is None else cones_[1].copy())
        real(self, obj, arrays, clusters, lists, draw_mesh, cones_, *a, **k)
    monkeypatch.setattr(viewport.ReceiverPlan, "__init__", spy)
    frames = []
    for fr in (8, 9):
        scene.frame_set(fr)
        frames.append(_render(scene, view, proj, True)[0])
    walkers = [n for n in cones if n.startswith("Cesium")]
    assert len(walkers) == 9
    for n in walkers:
        first, second = cones[n][0], cones[n][1]
        assert first.min() > viewport.WIDE_CONES and np.all(first < np.pi)     # a real pass: all wide
        assert np.all(second == np.pi)                                          # then skipped
    assert np.all(cones[flag.name][1] < np.radians(5.0))                        # the flat one: real cones
    monkeypatch.setattr(viewport, "WIDE_CONES", np.pi)                          # never skip
    viewport.clear_caches()
    scene.frame_set(9)
    with_cones, _ = _render(scene, view, proj, True)
    full, _ = _render(scene, view, proj, False)
    open_sky = _open_sky(scene, view, proj)
    covered = open_sky[..., 3] > 0.5
    ref = open_sky[..., 1][covered]
    skipped = frames[1][..., 1][covered]
    assert (np.abs(skipped - full[..., 1][covered]) / ref).max() < 0.01
    assert (np.abs(skipped - with_cones[..., 1][covered]) / ref).max() < 0.01


def test_off_screen_receivers_are_left_out_and_the_frame_is_the_same(blank, monkeypatch):
    """Receivers whose evaluated bounds lie outside the view frustum are neither read nor culled nor drawn
    (``viewport.off_screen_bounds``), while their spheres still cast: three walkers under a sun from +X,
    one in view, one beside the view (its shadow falls into it) and one behind the camera. The plan leaves
    out exactly the two whose evaluated vertices all project outside the frustum (projected here), the
    frame equals the one drawn with the test off, the side walker's shadow is in it (the frame changes when
    its spheres are disabled), and the evaluated bounding box the test uses follows the skinning."""
    from test_draw_facing import _camera
    require_gpu()
    scene = bpy.context.scene
    crowd_scene([(0.0, 0.0), (4.0, 0.0), (0.0, -9.0)], 32, 4.0)
    sun = next(o for o in scene.objects if o.type == "LIGHT")
    sun.rotation_euler = (0.0, np.radians(50.0), 0.0)          # light travelling towards -X, 50 deg from zenith
    scene.frame_set(13)
    view, proj = _camera((0.0, -6.0, 4.0), (0.0, 0.0, 0.5))
    dg = bpy.context.evaluated_depsgraph_get()
    bodies = sorted((o for o in scene.objects if o.type == "MESH" and o.shlight.role == "DYNAMIC"),
                    key=lambda o: o.name)
    vp = np.asarray(proj) @ np.asarray(view)
    inside = {}
    for o in bodies:
        arrays, _dm = viewport.read_receiver(o, dg)
        clip = np.c_[arrays.vertices, np.ones(len(arrays.vertices))] @ vp.T
        ndc = clip[:, :3] / clip[:, 3:4]
        inside[o.name] = int(np.count_nonzero((clip[:, 3] > 0) & np.all(np.abs(ndc) <= 1.0, axis=1)))
        ev = o.evaluated_get(dg)                                  # the bounds follow the skinned vertices
        m = np.array(ev.matrix_world)
        box = np.array([tuple(c) for c in ev.bound_box]) @ m[:3, :3].T + m[:3, 3]
        np.testing.assert_allclose(box.min(axis=0), arrays.vertices.min(axis=0), atol=1e-4)
        np.testing.assert_allclose(box.max(axis=0), arrays.vertices.max(axis=0), atol=1e-4)
    expected_off = {n for n, k in inside.items() if k == 0}
    assert len(expected_off) == 2 and len(inside) == 3
    culled, plan = _render(scene, view, proj, True, size=128)
    assert plan.off_screen == expected_off
    assert {r.name for r in plan.receivers} == {"Floor"} | (set(inside) - expected_off)
    import types                                              # the panel says so
    monkeypatch.setitem(viewport._state, "last", plan)
    scene.shlight.viewport_enabled = True
    ctx = types.SimpleNamespace(scene=scene, view_layer=bpy.context.view_layer, space_data=None)
    assert "2 receivers outside the view (not drawn; their spheres still cast)" in [
        t for _i, t in viewport.status_lines(ctx)]
    monkeypatch.setattr(viewport, "FRUSTUM_CULLING", False)
    full, plan_all = _render(scene, view, proj, True, size=128)
    assert not plan_all.off_screen and len(plan_all.receivers) == 4
    covered = full[..., 3] > 0.5
    assert covered.mean() > 0.5
    np.testing.assert_allclose(culled, full, atol=1e-6 * float(full[..., :3].max()))
    side = next(n for n in expected_off if viewport.read_receiver(bpy.data.objects[n], dg)[0].vertices[:, 0].min() > 2.0)
    monkeypatch.setattr(viewport, "FRUSTUM_CULLING", True)
    for b in scene.objects:
        if b.shlight.kind == "BLOCKER" and b.shlight.proxy_source == side:
            b.shlight.blocker_enabled = False
    no_side, _ = _render(scene, view, proj, True, size=128)
    change = np.abs(no_side[..., 1] - culled[..., 1])[covered] / np.maximum(no_side[..., 1][covered], 1e-6)
    print("off screen: %s; the side walker's shadow changes %.1f%% of the in-view pixels by up to %.1f%%"
          % (sorted(expected_off), 100 * np.mean(change > 0.01), 100 * change.max()))
    assert change.max() > 0.05


def test_deferred_cull_gives_the_same_plan_and_frame(blank, monkeypatch):
    """``prepare_frame(defer=True)`` (what ``draw_frame`` uses: the cull runs once draw.py has queued the
    resolve's G-buffer pass) gives the same sphere lists, folded lighting and proxies as the eager plan, made
    on first use of a receiver's lists, with its time added to the plan's culling and CPU times; and the
    frame drawn that way is the eager frame, bit for bit. The deforming receivers' reads wait as well
    (``FramePlan.read_rest``)."""
    require_gpu()
    scene, view, proj = _crowd_top_view("CAPS")
    dg = bpy.context.evaluated_depsgraph_get()
    # a first plan settles what plans carry from frame to frame (the walkers' wide cones: viewport._skip_cones)
    viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj)
    eager = viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj)
    late = viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj, defer=True)
    assert late.pending and not eager.pending
    # the walkers (deforming) are read when the plan needs them (draw.py: once the floor's shading started)
    assert late.reads_pending and [r.name for r in late.by_name(read=False).values()] == ["Floor"]
    late.read_rest()
    assert not late.reads_pending and late.timings["staged_ms"] > 0.0 and late.pending
    before = dict(late.timings)
    floor = late.by_name()["Floor"]
    assert floor.lists is not None and not late.pending          # first use ran the cull
    assert late.timings["deferred_ms"] > 0.0
    assert late.timings["culling_ms"] == pytest.approx(before["culling_ms"] + late.timings["deferred_ms"])
    for a, b in zip(eager.receivers, late.receivers):
        assert a.name == b.name
        np.testing.assert_array_equal(a.lists.flat, b.lists.flat)
        np.testing.assert_array_equal(a.lists.offsets, b.lists.offsets)
        np.testing.assert_array_equal(a.lists.lighting, b.lists.lighting)
    np.testing.assert_array_equal(eager.draw_spheres.radii, late.draw_spheres.radii)
    assert len(late.draw_spheres) > len(late.spheres)            # the proxies came with the late cull
    monkeypatch.setattr(viewport, "DEFER_CULLING", False)
    frame_eager, p1 = _render(scene, view, proj, True, size=128)
    monkeypatch.setattr(viewport, "DEFER_CULLING", True)
    frame_late, p2 = _render(scene, view, proj, True, size=128)
    assert "deferred_ms" in p2.timings and "deferred_ms" not in p1.timings
    assert (frame_eager[..., 3] > 0.5).mean() > 0.5
    np.testing.assert_array_equal(frame_late, frame_eager)


def test_cull_in_parts_gives_the_plan_and_the_two_part_resolve_the_frame(blank, monkeypatch):
    """``FramePlan.finish(names)`` culls only those receivers' clusters (the others wait): culling the floor
    first and the walkers after gives exactly the lists (kept spheres, order, folded lighting, far logs, sun
    parts) and proxies of the one-pass cull; and ``draw.TWO_PART_RESOLVE`` (the floor culled, its groups'
    blocks made and its shading queued and started before the walkers are culled) draws the one-part frame
    bit for bit, in two parts, the second one's group depth over the walkers' rectangles only; the walkers'
    items and G-buffer draws come after the floor's shading has started (``draw._postponed``)."""
    require_gpu()
    from shlight_addon.blender import draw
    scene, view, proj = _crowd_top_view("CAPS")
    # a second receiver that does not deform (a box on the floor): the floor alone is a strict part of the
    # first part's rows
    bpy.ops.mesh.primitive_cube_add(size=0.6, location=(1.5, -1.5, 0.3))
    bpy.context.active_object.shlight.role = "STATIC_MOVING"
    dg = bpy.context.evaluated_depsgraph_get()
    viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj)   # (settle _skip_cones)
    whole = viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj)
    parts = viewport.prepare_frame(scene, dg, True, view_matrix=view, projection_matrix=proj, defer=True)
    parts.finish(["Floor"])
    assert parts.pending                                            # the box and the walkers wait
    assert parts.by_name(read=False)["Floor"]._lists is not None
    assert all(r._lists is None for r in parts.by_name(read=False).values() if r.name != "Floor")
    assert parts.reads_pending and "Cube" in parts.by_name(read=False)
    first_ms = parts.timings["deferred_ms"]
    parts.finish()
    assert not parts.pending and parts.timings["deferred_ms"] > first_ms
    for a, b in zip(whole.receivers, parts.receivers):
        assert a.name == b.name
        for field in ("flat", "offsets", "kept", "lighting", "far_log", "pixel_log", "sun"):
            x, y = getattr(a.lists, field), getattr(b.lists, field)
            assert (x is None) == (y is None), field
            if x is not None:
                np.testing.assert_array_equal(x, y)
    assert any(r.lists.pixel_log is not None and np.any(r.lists.pixel_log) for r in parts.receivers)
    np.testing.assert_array_equal(whole.draw_spheres.centers, parts.draw_spheres.centers)
    calls = []
    real = draw._ResolveShade.shade

    def spy(self, items):
        calls.append([it[0] for it in items])
        return real(self, items)
    monkeypatch.setattr(draw._ResolveShade, "shade", spy)
    gbuf_calls = []
    real_gb = draw._resolve_gbuffer

    def spy_gb(resolve, vp, gb, append=None):
        gbuf_calls.append((len(resolve), append is not None))
        return real_gb(resolve, vp, gb, append)
    monkeypatch.setattr(draw, "_resolve_gbuffer", spy_gb)
    monkeypatch.setattr(draw, "TWO_PART_RESOLVE", False)
    one, _ = _render(scene, view, proj, True)
    assert len(calls) == 1 and gbuf_calls == [(11, False)]
    calls.clear()
    gbuf_calls.clear()
    monkeypatch.setattr(draw, "TWO_PART_RESOLVE", True)
    two, plan = _render(scene, view, proj, True)
    assert len(calls) == 2 and len(calls[0]) == 2 and len(calls[1]) == 9  # floor and box, then the 9 walkers
    # the walkers (deforming, no bake, no volume) got their items and G-buffer draws after the floor's
    # shading had started: a second G-buffer pass appended to the first
    assert gbuf_calls == [(2, False), (9, True)]
    assert (one[..., 3] > 0.5).mean() > 0.5
    np.testing.assert_array_equal(two, one)
