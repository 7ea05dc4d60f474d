"""shading/draw_blocks: the draw layer's uniform blocks from one description each.

This is a refactor of hand-written struct text and packing; the layout rules themselves are checked on the
GPU by ``test_ubo_layout.py``, and the pictures by the draw's GPU tests. Here the new packers and structs
are compared with the hand-written ones they replace, kept below as they were (``_old_*``), for real
inputs: the demo scene's lighting under both light models (plus an area light and more point lights than
the block holds), a 3 x 3 crowd's 144 bone spheres (and 288, more than the block holds), SELF-rotated,
plain, mirrored and zero-scale objects, the cap block at orders 2-4 (whole and cell subsets; 5 and 6 are
refused by both), the blocker-table block. Bytes must be identical, and the structs must declare the same
members in the same order.
"""
import re
from math import pi

import numpy as np
import pytest

from helpers import demo_module
from shlight_addon.errors import ShlightError
from shlight_addon.sh.basis import check_order, eval_basis
from shlight_addon.shading import draw_blocks, shader_source
from shlight_addon.shading.reference import SphereSet
from shlight_addon.small_linalg import inv3

MAX_SPHERES, MAX_POINT_LIGHTS, MAX_AREA_LIGHTS, MAX_SUNS, MAX_CELLS = 256, 16, 8, 4, 128


# -- the hand-written structs and packers as they were before draw_blocks (frozen reference) -------------
def _old_typedefs(order):
    return (
        "struct ShdScene {\n"
        "  vec4 light[%d];\n"
        "  vec4 open_light[%d];\n"
        "  vec4 point_pos[%d];\n  vec4 point_power[%d];\n"
        "  vec4 area_pos[%d];\n  vec4 area_nor[%d];\n  vec4 area_power[%d];\n"
        "  vec4 counts;\n"
        "  vec4 params;\n"
        "};\n"
        "struct ShdSpheres {\n  vec4 sphere[%d];\n  vec4 info[%d];\n};\n"
        "struct ShdObject {\n"
        "  vec4 albedo;\n"
        "  vec4 flags;\n"
        "  vec4 rot[21];\n"
        "  vec4 nmat[3];\n"
        "};\n" % (order * order, order * order, MAX_POINT_LIGHTS, MAX_POINT_LIGHTS, MAX_AREA_LIGHTS, MAX_AREA_LIGHTS,
                  MAX_AREA_LIGHTS, MAX_SPHERES, MAX_SPHERES))


def _old_table_typedef():
    return "struct ShdTable {\n  vec4 row[%d];\n};\n" % 1024


def _old_cell_vec4s(order):
    return -(-order * order // 4)


def _old_caps_typedef(order):
    return ("struct ShdCaps {\n  vec4 counts;\n  vec4 sun_dir[%d];\n  vec4 sun_rad[%d];\n"
            "  vec4 cell_dir[%d];\n  vec4 cell_rad[%d];\n  vec4 cell_y[%d];\n};\n"
            % (MAX_SUNS, MAX_SUNS, MAX_CELLS, MAX_CELLS, MAX_CELLS * _old_cell_vec4s(order)))


def _old_plain_sun(light):
    lum = np.asarray(light.distant_full, np.float64)[:, :3] @ np.array([0.2126, 0.7152, 0.0722])
    if lum.shape[0] < 4:
        return 0.0, np.array([0.0, 0.0, 1.0])
    g = eval_basis(np.eye(3), 2)[:, 1:4] @ lum[1:4]
    n = float(np.linalg.norm(g))
    return (np.pi * n, g / n) if n > 0 else (0.0, np.array([0.0, 0.0, 1.0]))


def _old_scene(light, order, spheres_n, plain=False, strength=1.0):
    k = order * order
    arr = np.zeros((2 * k + 2 * MAX_POINT_LIGHTS + 3 * MAX_AREA_LIGHTS + 2, 4), np.float32)
    arr[:k, :3] = (light.distant_full if plain else light.distant)[:k]
    arr[k:2 * k, :3] = arr[:k, :3]
    arr[0, 3] = min(max(float(strength), 0.0), 1.0)
    pts = light.points[:MAX_POINT_LIGHTS]
    areas = light.areas[:MAX_AREA_LIGHTS]
    o = 2 * k
    for i, p in enumerate(pts):
        arr[o + i, :3] = p.position
        arr[o + i, 3] = p.radius
        arr[o + MAX_POINT_LIGHTS + i, :3] = p.power
    o += 2 * MAX_POINT_LIGHTS
    for i, a in enumerate(areas):
        arr[o + i, :3] = a.position
        arr[o + i, 3] = a.area
        arr[o + MAX_AREA_LIGHTS + i, :3] = a.normal
        arr[o + 2 * MAX_AREA_LIGHTS + i, :3] = a.power
    o += 3 * MAX_AREA_LIGHTS
    arr[o] = (spheres_n, len(pts), len(areas), spheres_n)
    e, d = _old_plain_sun(light)
    arr[o + 1] = (e, d[0], d[1], d[2])
    return arr.tobytes()


def _old_spheres(spheres, source_ids, rows=None):
    arr = np.zeros((2 * MAX_SPHERES, 4), np.float32)
    n = min(len(spheres), MAX_SPHERES)
    arr[:n, :3] = spheres.centers[:n]
    arr[:n, 3] = spheres.radii[:n]
    arr[MAX_SPHERES:MAX_SPHERES + n, 0] = spheres.opacity[:n]
    arr[MAX_SPHERES:MAX_SPHERES + n, 1] = [source_ids.get(s, -1.0) for s in spheres.source[:n]]
    if rows is not None:
        arr[MAX_SPHERES:MAX_SPHERES + n, 2] = np.asarray(rows, np.float32)[:n]
    return arr.tobytes()


def _old_object(albedo, use_tex, has_prt, receiver_id, rotation, order, use_volume=False, model=None):
    arr = np.zeros((26, 4), np.float32)
    m3 = np.eye(3) if model is None else np.asarray(model, np.float64)[:3, :3]
    try:
        nmat = inv3(m3).T
    except np.linalg.LinAlgError:
        nmat = np.eye(3)
    arr[23:26, :3] = nmat.T
    arr[0, :3] = albedo
    arr[0, 3] = 1.0 if use_tex else 0.0
    arr[1] = (1.0 if has_prt else 0.0, 1.0 if use_volume else 0.0, receiver_id,
              1.0 if rotation is not None else 0.0)
    if rotation is not None:
        from shlight_addon.sh.rotation import SHRotation
        rot = SHRotation(rotation, 4)
        flat = np.concatenate([rot.band_matrices[l].ravel() for l in range(1, 4)])
        arr[2:].reshape(-1)[:flat.size] = flat
    return arr.tobytes()


def _old_caps(lighting, order, cell_subset=None):
    from shlight_addon.shading.lighting import sharpen_gain, sun_caps
    order = check_order(order, 2, 4)
    nv = _old_cell_vec4s(order)
    rows = 1 + 2 * MAX_SUNS + 2 * MAX_CELLS + MAX_CELLS * nv
    arr = np.zeros((rows, 4), np.float64)
    caps = sun_caps(lighting.suns)
    if len(caps) > MAX_SUNS:
        raise ShlightError("%d suns: the shader lights at most %d as caps" % (len(caps), MAX_SUNS))
    cells = lighting.world_cells
    m = 0 if cells is None else len(cells.dirs)
    if m > MAX_CELLS:
        raise ShlightError("%d world cells: the shader takes at most %d" % (m, MAX_CELLS))
    arr[0, :2] = (len(caps), m)
    for i, (d, half, radiance) in enumerate(caps):
        arr[1 + i, :3], arr[1 + i, 3] = d, half
        arr[1 + MAX_SUNS + i, :3], arr[1 + MAX_SUNS + i, 3] = radiance, sharpen_gain(half, order)
    pick = np.arange(m) if cell_subset is None else np.asarray(cell_subset, np.int64).reshape(-1)
    m = len(pick)
    arr[0, 1] = m
    if m:
        dirs, solid, rad = (np.asarray(lighting.world_cells.dirs, float)[pick],
                            np.asarray(lighting.world_cells.solid, float)[pick],
                            np.asarray(lighting.world_cells.radiance, float)[pick])
        if not (np.all(np.isfinite(dirs)) and np.all(np.isfinite(solid)) and np.all(np.isfinite(rad))):
            raise ShlightError("world cells contain NaN or infinite values")
        alpha = np.arccos(np.clip(1.0 - solid / (2 * pi), -1.0, 1.0))
        o = 1 + 2 * MAX_SUNS
        arr[o:o + m, :3], arr[o:o + m, 3] = dirs, solid
        arr[o + MAX_CELLS:o + MAX_CELLS + m, :3] = rad
        arr[o + MAX_CELLS:o + MAX_CELLS + m, 3] = sharpen_gain(alpha, order)
        y = np.zeros((m, 4 * nv))
        y[:, :order * order] = eval_basis(dirs, order)
        o += 2 * MAX_CELLS
        arr[o:o + m * nv] = y.reshape(m * nv, 4)
    return arr.astype(np.float32).tobytes()


def _old_table(order, distinct):
    from shlight_addon.sh.glsl import blocker_table_texture
    return np.ascontiguousarray(blocker_table_texture(order, distinct), np.float32).tobytes()


# -- real inputs ---------------------------------------------------------------------------------------
def _demo_lightings():
    """``{name: Lighting}`` of the demo scene (courtyard world, sun, lamp) at orders 2-4 under both models,
    and the same with an area light and 18 point lights added (more than ShdScene holds)."""
    import bpy
    from shlight_addon.blender import lighting_arrays
    demo_module().build_demo_scene(progress=None)
    scene = bpy.context.scene
    out = {}

    def read(tag):
        dg = bpy.context.evaluated_depsgraph_get()
        for order in (2, 3, 4):
            for model in ("SH", "CAPS"):
                out["%s/%s/%d" % (tag, model, order)] = lighting_arrays.scene_lighting(scene, dg, order, model).lighting
    read("demo")
    area = bpy.data.lights.new("Panel", "AREA")
    area.energy, area.size = 250.0, 0.8
    ob = bpy.data.objects.new("Panel", area)
    ob.location, ob.rotation_euler = (0.4, -0.3, 2.2), (0.3, -0.2, 0.5)
    scene.collection.objects.link(ob)
    for i in range(18):
        pl = bpy.data.lights.new("P%d" % i, "POINT")
        pl.energy, pl.shadow_soft_size = 20.0 + i, 0.05 + 0.01 * i
        ob = bpy.data.objects.new("P%d" % i, pl)
        ob.location = (0.3 * i - 2.0, 0.1 * i, 1.5 + 0.05 * i)
        scene.collection.objects.link(ob)
    read("more")
    return out


@pytest.fixture(scope="module")
def demo_lightings():
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    return _demo_lightings()


def test_scene_block_packs_the_same_bytes_for_the_demo_lighting(demo_lightings):
    lightings = demo_lightings
    assert any(len(L.areas) == 1 and len(L.points) == 19 for L in lightings.values())
    assert any(L.cap_model for L in lightings.values()) and any(not L.cap_model for L in lightings.values())
    for name, L in lightings.items():
        order = int(name.rsplit("/", 1)[1])
        for plain, strength, count in ((False, 1.0, 24), (True, 0.6, 0), (False, 1.7, 256), (False, -0.5, 3)):
            new = draw_blocks.pack_scene(L, order, count, plain, strength)
            assert len(new) == draw_blocks.scene_block(order).size
            assert new == _old_scene(L, order, count, plain, strength), (name, plain, strength)


def test_caps_block_packs_the_same_bytes_at_orders_2_to_4(demo_lightings):
    lightings = {k: v for k, v in demo_lightings.items() if v.cap_model}
    assert len(lightings) == 6
    for name, L in lightings.items():
        order = int(name.rsplit("/", 1)[1])
        m = len(L.world_cells.dirs)
        assert m == 64 and len(L.suns) == 1
        new = draw_blocks.pack_caps(L, order)
        assert len(new) == draw_blocks.caps_block(order).size
        assert new == _old_caps(L, order), name
        np.testing.assert_array_equal(shader_source.caps_array(L, order).tobytes(), _old_caps(L, order))
    L = lightings["demo/CAPS/4"]
    for order in (5, 6):                       # the shaders stop at order 4: both refuse
        with pytest.raises(ShlightError):
            _old_caps(L, order)
        with pytest.raises(ShlightError, match="order"):
            draw_blocks.pack_caps(L, order)
    from dataclasses import replace
    from shlight_addon.shading.lighting import Lighting, WorldCells
    with pytest.raises(ShlightError, match="suns"):
        draw_blocks.pack_caps(Lighting(4, np.zeros((16, 3)), suns=list(L.suns) * 5), 4)
    rad = L.world_cells.radiance.copy()
    rad[3, 1] = np.nan
    with pytest.raises(ShlightError, match="NaN"):
        draw_blocks.pack_caps(replace(L, world_cells=WorldCells(L.world_cells.dirs, L.world_cells.solid, rad)), 4)


def _crowd_spheres():
    """The 3 x 3 crowd's spheres at frame 9 with varied opacities, and the receiver ids of their sources."""
    import bpy
    from shlight_addon.blender import draw
    from test_viewport_gpu import _crowd_3x3
    scene = _crowd_3x3("CAPS")
    scene.frame_set(9)
    dg = bpy.context.evaluated_depsgraph_get()
    spheres = draw.scene_spheres(scene, dg)
    source_ids = {ob.original.name: float(i) for i, ob in enumerate(draw.receivers(dg))}
    return spheres, source_ids


def test_spheres_block_packs_the_same_bytes_for_a_crowd(blank):
    spheres, source_ids = _crowd_spheres()
    assert len(spheres) == 144 and len(set(spheres.source)) == 9
    assert set(spheres.source) <= set(source_ids)
    opacity = np.round(np.linspace(0.2, 1.0, len(spheres)), 1)
    varied = SphereSet(spheres.centers, spheres.radii, opacity, spheres.source)
    distinct = np.unique(opacity.astype(np.float32))
    rows = np.minimum(np.searchsorted(distinct, opacity.astype(np.float32)), len(distinct) - 1).astype(np.float32)
    twice = SphereSet(np.concatenate([spheres.centers, spheres.centers + 0.5]), np.tile(spheres.radii, 2),
                      np.tile(opacity, 2), np.concatenate([spheres.source, np.array(["other"] * 144, object)]))
    for s, ids, r in ((spheres, source_ids, None), (varied, source_ids, rows), (varied, {}, rows),
                      (twice, source_ids, np.tile(rows, 2)), (SphereSet.empty(), source_ids, None)):
        new = draw_blocks.pack_spheres(s, ids, r)
        assert len(new) == draw_blocks.SPHERES.size
        assert new == _old_spheres(s, ids, r)


def test_object_block_packs_the_same_bytes_for_self_rotated_and_plain_objects():
    from shlight_addon.sh.sampling import random_rotations
    rots = random_rotations(3, np.random.default_rng(5))
    cases = [((0.8, 0.8, 0.8), False, True, 0.0, None, False, np.eye(4)),            # a Static room, SCENE bake
             ((0.2, 0.5, 0.9), True, False, 3.0, None, True, None),                  # a walker: volume, texture
             ((0.7, 0.6, 0.5), False, False, 7.0, None, False, np.diag([0.0, 1.0, 1.0, 1.0]))]  # zero scale
    for j, r in enumerate(rots):                                                     # SELF bakes, rotated
        model = np.eye(4)
        model[:3, :3] = r @ np.diag([1.5, 0.5, 2.0 + j])
        model[:3, 3] = (1.0 + j, -2.0, 0.3)
        cases.append(((0.9, 0.3, 0.1), j % 2 == 0, True, 10.0 + j, r, True, model))
    mirrored = np.diag([-1.0, 2.0, 1.0, 1.0])
    cases.append(((0.5, 0.5, 0.5), False, True, 20.0, None, False, mirrored))
    for albedo, tex, prt, rid, rot, vol, model in cases:
        new = draw_blocks.pack_object(albedo, tex, prt, rid, rot, vol, model)
        assert len(new) == draw_blocks.OBJECT.size
        assert new == _old_object(albedo, tex, prt, rid, rot, 4, vol, model)
    # the packed rotation blocks turn SH as the rotation turns directions (an independent check of rot[])
    from shlight_addon.sh.basis import eval_basis as basis
    r = rots[0]
    rot = np.frombuffer(draw_blocks.pack_object((1, 1, 1), False, True, 0.0, r, False, None), np.float32)
    flat = rot[8:8 + 84]
    d = np.random.default_rng(1).normal(size=(6, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    y, yr = basis(d, 4), basis(d @ r, 4)         # world function f(w) = f_object(R^T w): y(d) D = y(R^T d)
    o = 0
    for l in range(1, 4):
        n = 2 * l + 1
        m = flat[o:o + n * n].reshape(n, n)
        np.testing.assert_allclose(y[:, l * l:l * l + n] @ m, yr[:, l * l:l * l + n], atol=1e-5)
        o += n * n


def test_table_block_packs_the_same_bytes():
    for order in (2, 3, 4):
        for o in (1.0, 0.5, 0.37):
            distinct = np.array([o], np.float32)
            new = draw_blocks.pack_table(order, distinct)
            assert len(new) == draw_blocks.TABLE.size
            assert new == _old_table(order, distinct)


def _members(text):
    """``{struct name: [(type, name, length)]}`` of GLSL struct text (comments dropped)."""
    text = re.sub(r"//[^\n]*|/\*.*?\*/", "", text, flags=re.S)
    out = {}
    for name, body in re.findall(r"struct\s+(\w+)\s*\{(.*?)\};", text, flags=re.S):
        out[name] = [(t, n, int(k) if k else None) for t, n, k in
                     re.findall(r"(\w+)\s+(\w+)\s*(?:\[(\d+)\])?\s*;", body)]
    return out


def test_structs_declare_the_same_members():
    for order in (2, 3, 4):
        assert _members(shader_source.typedefs(order)) == _members(_old_typedefs(order))
        assert _members(shader_source.caps_typedef(order)) == _members(_old_caps_typedef(order))
        with_caps = _members(shader_source.typedefs(order, volume=True, caps=True))
        assert set(with_caps) == {"ShdScene", "ShdSpheres", "ShdObject", "ShdCaps", "ShlVolumeBlock"}
    assert _members(shader_source.table_typedef()) == _members(_old_table_typedef())
    for block in (draw_blocks.scene_block(3), draw_blocks.SPHERES, draw_blocks.OBJECT, draw_blocks.caps_block(4),
                  draw_blocks.TABLE):
        assert _members(block.glsl())[block.name] == [(f.type, f.name, f.length) for f in block.fields]


def test_objects_packed_together_match_the_old_block_of_each():
    """``pack_objects`` (the frame's receivers in one numpy pass) row for row against the hand-written block of
    each receiver: plain, textured, zero-scale, SELF-rotated, mirrored and translated-sheared models."""
    from shlight_addon.sh.sampling import random_rotations
    rots = random_rotations(3, np.random.default_rng(7))
    rng = np.random.default_rng(8)
    cases = [((0.8, 0.8, 0.8), False, True, 0.0, None, False, np.eye(4)),
             ((0.2, 0.5, 0.9), True, False, 3.0, None, True, np.eye(4)),
             ((0.7, 0.6, 0.5), False, False, 7.0, None, False, np.diag([0.0, 1.0, 1.0, 1.0])),
             ((0.5, 0.5, 0.5), False, True, 20.0, None, False, np.diag([-1.0, 2.0, 1.0, 1.0]))]
    for j, r in enumerate(rots):
        model = np.eye(4)
        model[:3, :3] = r @ np.diag([1.5, 0.5, 2.0 + j])
        model[:3, 3] = (1.0 + j, -2.0, 0.3)
        cases.append(((0.9, 0.3, 0.1), j % 2 == 0, True, 10.0 + j, r, True, model))
    sheared = np.eye(4)
    sheared[:3, :] = rng.normal(size=(3, 4))
    cases.append(((0.1, 0.2, 0.3), True, False, 30.0, None, True, sheared))
    cols = list(zip(*cases))
    rotations = {i: c[4] for i, c in enumerate(cases) if c[4] is not None}
    got = draw_blocks.pack_objects(np.array(cols[0]), np.array(cols[1], float), np.array(cols[2], float),
                                   np.array(cols[3]), np.array(cols[6]), np.array(cols[5], float), rotations)
    assert got.shape == (len(cases), draw_blocks.OBJECT.size // 4) and got.dtype == np.float32
    for i, (albedo, tex, prt, rid, rot, vol, model) in enumerate(cases):
        old = np.frombuffer(_old_object(albedo, tex, prt, rid, rot, 4, vol, model), np.float32)
        np.testing.assert_allclose(got[i], old, rtol=1e-6, atol=1e-6, err_msg=str(i))
