"""Culling core (shading/culling.py) against brute force, quadrature and the CPU reference shading."""
from math import pi

import numpy as np
import pytest

from shlight_addon.errors import InvalidGeometryError
from shlight_addon.sh.basis import eval_basis
from shlight_addon.sh.sampling import fibonacci_sphere
from shlight_addon.shading import culling
from shlight_addon.shading.lighting import constant_sh, sun_sh


def grid_floor(n, half, z=0.0):
    x, y = np.meshgrid(np.linspace(-half, half, n + 1), np.linspace(-half, half, n + 1))
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()
    t = np.concatenate([np.stack([i, i + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + n + 1], 1)])
    return v, t


def walker_columns(positions, rng, count=16):
    """Sphere stacks shaped like standing people (0.1-1.5 m high) at ``positions`` (W, 2)."""
    centres, radii = [], []
    for x, y in positions:
        z = np.linspace(0.12, 1.45, count)
        centres.append(np.stack([x + rng.normal(0, 0.06, count), y + rng.normal(0, 0.06, count), z], 1))
        radii.append(rng.uniform(0.06, 0.15, count))
    return np.concatenate(centres), np.concatenate(radii)


def sky_and_sun(order=4):
    return (sun_sh(np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0]), np.radians(20.0),
                   np.array([3.0, 2.8, 2.6]), order)
            + constant_sh(np.array([0.25, 0.3, 0.4]), order))


def test_clusters_partition_the_triangles_and_bound_their_vertices():
    v, t = grid_floor(20, 3.0)
    cl = culling.cluster_receivers(v, t, target_clusters=16)
    assert 8 <= len(cl) <= 16
    assert np.array_equal(np.sort(cl.triangle_order), np.arange(len(t)))   # a partition
    moved = v + np.array([0.5, -1.0, 0.25])
    centres, radii = cl.bounds(moved)
    for c in range(len(cl)):
        pts = moved[t[cl.triangles_of(c)].ravel()]
        assert np.all(np.linalg.norm(pts - centres[c], axis=1) <= radii[c])
    axes, half = cl.normal_cones(np.tile([0.0, 0.0, 1.0], (len(v), 1)))
    np.testing.assert_allclose(axes, np.tile([0, 0, 1.0], (len(cl), 1)), atol=1e-12)
    np.testing.assert_allclose(half, 0.0, atol=1e-6)


def test_clusters_reject_bad_input():
    with pytest.raises(InvalidGeometryError):
        culling.cluster_receivers(np.zeros((3, 3)), np.zeros((0, 3), int))
    with pytest.raises(InvalidGeometryError):
        culling.cluster_receivers(np.full((3, 3), np.nan), [[0, 1, 2]])
    v, t = grid_floor(4, 1.0)
    cl = culling.cluster_receivers(v, t, 4)
    bad = v.copy()
    bad[3, 1] = np.inf
    with pytest.raises(InvalidGeometryError):
        cl.bounds(bad)
    with pytest.raises(ValueError):
        culling.influence_distance([1.0], 0.0)


def test_within_influence_is_conservative_against_brute_force():
    rng = np.random.default_rng(3)
    theta = np.radians(4.0)
    for trial in range(5):
        pts = rng.normal(size=(40, 3)) * rng.uniform(0.1, 1.0) + rng.uniform(-3, 3, 3)
        centre = pts.mean(axis=0)
        rho = np.linalg.norm(pts - centre, axis=1).max()
        sc = rng.uniform(-8, 8, (300, 3))
        sr = rng.uniform(0.02, 0.4, 300)
        kept = culling.within_influence(centre[None], [rho], sc, sr, theta)[0]
        dist = np.linalg.norm(pts[:, None, :] - sc[None], axis=-1)          # (P, S)
        reach = sr / np.sin(theta)
        truly = np.any(dist <= reach[None], axis=0)   # some point of the cluster within the influence
        assert np.all(kept[truly])                    # never drops a sphere that reaches the cluster
        # and is not wildly conservative: everything kept is within reach + the cluster diameter
        assert np.all(dist.min(axis=0)[kept] <= reach[kept] + 2 * rho + 1e-9)
        # angular-radius bound holds at every point
        alpha = culling.max_angular_radius(centre[None], [rho], sc, sr)[0]
        true_alpha = np.arcsin(np.clip(sr[None] / dist, 0, 1)).max(axis=0)
        assert np.all(true_alpha <= alpha + 1e-12)
        np.testing.assert_allclose(culling.influence_distance(sr, theta), reach)


def test_excluded_and_transparent_spheres_are_dropped():
    v, t = grid_floor(4, 1.0)
    cl = culling.cluster_receivers(v, t, 4)
    centres, radii = cl.bounds(v)
    axes, half = cl.normal_cones(np.tile([0.0, 0.0, 1.0], (len(v), 1)))
    sc = np.array([[0.0, 0.0, 0.5], [0.2, 0.0, 0.4], [0.0, 0.3, 0.6]])
    sr = np.array([0.2, 0.2, 0.2])
    exclude = np.zeros((len(cl), 3), bool)
    exclude[:, 1] = True
    lists = culling.cull_frame(centres, radii, sc, sr, [1.0, 1.0, 0.0], exclude=exclude,
                               distant_sh=sky_and_sun(), order=4)
    for c in range(len(cl)):
        assert list(lists.of(c)) == [0]       # close opaque sphere kept, own and transparent ones dropped
    every = culling.keep_all(len(cl), 3, exclude)
    assert all(list(every.of(c)) == [0, 2] for c in range(len(cl)))


# ---------------------------------------------------------------- frame-wide cull with folding

def _crowd(rng, spacing=3.5, n=3, count=16):
    g = (np.arange(n) - 0.5 * (n - 1)) * spacing
    gx, gy = np.meshgrid(g, g)
    return walker_columns(np.stack([gx.ravel(), gy.ravel()], 1), rng, count)


def _small_floor_and_crowd(seed):
    """A 6 m grid floor in 1 m clusters (vertices, triangles, clusters, their balls) and a 2 x 2 crowd of
    6-sphere columns 2.5 m apart (centres, radii)."""
    v, t = grid_floor(12, 3.0)
    cl = culling.cluster_receivers(v, t, cell_size=1.0)
    centres, radii = cl.bounds(v)
    sc, sr = _crowd(np.random.default_rng(seed), 2.5, 2, 6)
    return v, t, cl, centres, radii, sc, sr


def test_size_based_cluster_count():
    v, t = grid_floor(30, 7.5)                       # 15 m floor
    assert culling.size_based_cluster_count(v, 1.0) == 225
    walker = np.array([[0, 0, 0], [0.6, 0.4, 1.8]])
    assert culling.size_based_cluster_count(walker, 1.0) == 2
    assert culling.size_based_cluster_count(v, 0.1, max_clusters=256) == 256
    cl = culling.cluster_receivers(v, t, cell_size=1.0)
    assert 150 <= len(cl) <= 225
    with pytest.raises(ValueError):
        culling.size_based_cluster_count(v, 0.0)


def test_cull_frame_keeps_exactly_the_spheres_within_influence():
    """Against brute force over the cluster points: a sphere is kept iff some point of the cluster ball
    is within r / sin(theta); own and transparent spheres never are."""
    v, t, cl, centres, radii, sc, sr = _small_floor_and_crowd(7)
    so = np.ones(len(sr))
    so[3] = 0.0
    exclude = np.zeros((len(cl), len(sr)), bool)
    exclude[:, 5] = True
    theta = np.radians(3.0)
    lists = culling.cull_frame(centres, radii, sc, sr, so, theta, exclude, sky_and_sun(), None, 4)
    d = np.linalg.norm(centres[:, None] - sc[None], axis=-1)
    expect = (d - radii[:, None] <= sr[None] / np.sin(theta)) & (so[None] > 0) & ~exclude
    assert np.array_equal(lists.kept, expect)
    for c in range(len(cl)):
        assert list(lists.of(c)) == list(np.flatnonzero(expect[c]))
        pts = v[np.unique(t[cl.triangles_of(c)])]
        near = np.linalg.norm(pts[:, None] - sc[None], axis=-1).min(axis=0) <= sr / np.sin(theta)
        assert np.all(lists.kept[c][near & (so > 0) & ~exclude[c]])       # conservative
    assert lists.lighting.shape == (len(cl), 16, 3)


def test_folded_lighting_matches_quadrature_of_the_far_caps():
    """The occlusion folded into the light, ``<L - L_c, H_n(n)>``, equals the quadrature of
    ``sum_j cap_j(w) G(w)`` over the far spheres seen from the cluster centre (first order), with
    ``G = P_n(L H_n(n . w))`` (what any order-n visibility is integrated against), within 10%:
    independent of the log table, HDE and triple product."""
    from shlight_addon.sh.zonal import clamped_cosine_zonal
    rng = np.random.default_rng(2)
    sc, sr = _crowd(rng, 3.0, 3, 10)
    light = sky_and_sun()
    centre = np.array([[0.4, -1.6, 0.0]])
    lists = culling.cull_frame(centre, [0.01], sc, sr, np.ones(len(sr)), np.radians(3.0), None, light, None, 4)
    far = ~lists.kept[0]
    assert far.sum() > 20
    dirs = fibonacci_sphere(200000)
    w = 4 * pi / len(dirs)
    y = eval_basis(dirs, 4)
    covered = np.zeros(len(dirs))      # summed cap indicators: the log-SH pipeline adds the spheres'
    for c, r in zip(sc[far], sr[far]):  # logs, so overlapping caps count once each (as unculled)
        u = c - centre[0]
        d = np.linalg.norm(u)
        covered += dirs @ (u / d) >= np.sqrt(1 - (r / d) ** 2)
    l_band = np.concatenate([[ll] * (2 * ll + 1) for ll in range(4)])
    hz = np.sqrt(4 * pi / (2 * l_band + 1)) * clamped_cosine_zonal(4)[l_band]
    biggest = 0.0
    for normal in ([0, 0, 1.0], [0.6, 0, 0.8], [0, -0.8, 0.6]):
        n = np.array(normal) / np.linalg.norm(normal)
        h = eval_basis(n[None], 4)[0] * hz                 # H_n(n . w) coefficients
        hw = y @ h
        radiance = y @ light                                # (N, 3)
        e0 = (radiance * hw[:, None]).sum(0) * w
        # the SH pipeline integrates the visibility against G = P_n(L H_n) (both are band-limited)
        g = y @ (y.T @ (radiance * hw[:, None]) * w)        # (N, 3)
        occl_true = (covered[:, None] * g).sum(0) * w
        occl_sh = e0 - h @ lists.lighting[0]
        print("occlusion", occl_true / e0, occl_sh / e0)
        biggest = max(biggest, float(np.abs(occl_true / e0).max()))
        np.testing.assert_allclose(occl_sh / e0, occl_true / e0, rtol=0.10, atol=5e-4)
    assert biggest > 2e-3            # the far spheres matter (>0.2% of E0): folding is not a no-op


def test_planar_cluster_folds_far_straddlers_as_the_reference_clips_them():
    """A flat floor patch (one tangent plane at every pixel): far spheres sunk into it (centre above and
    below the plane) are not kept but folded as the sphere ``reference.clip_spheres`` makes of them, so the
    folded log-SH equals the reference's clipped log-SH at the cluster centre; a slightly tilted corner
    normal (no longer planar) keeps them for the shader to clip per pixel."""
    from shlight_addon.shading.reference import SphereSet, blocker_log_sum
    v, t = grid_floor(4, 0.5)
    cl = culling.cluster_receivers(v, t, target_clusters=1)
    centres, radii = cl.bounds(v)
    corner = np.tile([0.0, 0.0, 1.0], (3 * len(t), 1))
    sc = np.array([[3.0, 0.5, 0.03], [-2.5, 2.0, -0.04], [0.3, -3.2, 0.5], [2.0, 2.2, -0.5]])
    sr = np.array([0.08, 0.09, 0.1, 0.1])          # straddling, straddling, above, below
    light = sky_and_sun()

    def cull(cn):
        axes, half = cl.corner_cones(cn)
        return culling.cull_frame(centres, radii, sc, sr, np.ones(4), culling.DEFAULT_THETA_MIN, None, light,
                                  None, 4, cone_axes=axes, cone_half_angles=half, slabs=cl.slabs(v, centres, axes),
                                  exact_cones=True)
    lists = cull(corner)
    assert lists.kept.sum() == 0
    spheres = SphereSet(sc, sr, np.ones(4), np.array([""] * 4, dtype=object))
    ref = blocker_log_sum(centres, [[0.0, 0.0, 1.0]], None, spheres, 4)
    np.testing.assert_allclose(lists.far_log, ref, rtol=1e-6, atol=1e-9)
    tilted = corner.copy()
    tilted[0] = [0.0, np.sin(np.radians(2.0)), np.cos(np.radians(2.0))]
    lists = cull(tilted)
    assert list(lists.of(0)) == [0, 1]               # the straddlers are kept, the one below dropped
    only_above = SphereSet(sc[2:3], sr[2:3], np.ones(1), np.array([""], dtype=object))
    np.testing.assert_allclose(lists.far_log, blocker_log_sum(centres, [[0.0, 0.0, 1.0]], None, only_above, 4),
                               rtol=1e-6, atol=1e-9)


def test_fold_lighting_without_far_spheres_is_the_distant_light():
    light = sky_and_sun()
    out = culling.fold_lighting(np.zeros((3, 16)), light, None, 4)
    np.testing.assert_array_equal(out, np.repeat(light[None], 3, axis=0))


def test_cull_frame_rejects_bad_input():
    with pytest.raises(InvalidGeometryError):
        culling.cull_frame([[0, 0, np.nan]], [1.0], [[0, 0, 1.0]], [0.1], [1.0])
    with pytest.raises(ValueError):
        culling.cull_frame([[0, 0, 0]], [1.0], [[0, 0, 1.0]], [0.1], [1.0], theta_min=0.0)


def _shade_by_cluster(v, t, cl, lists, spheres, lighting_of):
    """CPU reference shading of an upward floor ``(v, t)`` cluster by cluster, each with its own kept spheres
    (``lists``) and lighting ``lighting_of(c)``: ``(shaded (V, 3), spheres per vertex (V,))``."""
    from shlight_addon.shading.reference import SphereSet, shade
    up = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    out = np.zeros((len(v), 3))
    count = np.zeros(len(v))
    for c in range(len(cl)):
        vid = np.unique(t[cl.triangles_of(c)])
        keep = lists.of(c)
        sub = SphereSet(spheres.centers[keep], spheres.radii[keep], spheres.opacity[keep], spheres.source[keep])
        out[vid] = shade(v[vid], up[vid], np.ones(3), lighting_of(c), 4, spheres=sub)
        count[vid] = len(keep)
    return out, count


def test_crowd_culled_and_folded_shading_within_one_percent():
    """A 3 x 3 crowd (144 spheres) on a floor: per-cluster lists + folded lighting change the CPU
    reference shading by < 1% of the unoccluded value (max over points; the mean is reported), and
    most spheres are culled."""
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(4)
    v, t = grid_floor(40, 5.0)
    cl = culling.cluster_receivers(v, t, cell_size=culling.DEFAULT_CELL)
    centres, radii = cl.bounds(v)
    sc, sr = _crowd(rng, 3.5, 3, 16)
    light = sky_and_sun()
    lists = culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, None,
                               light, None, 4)
    spheres = SphereSet(sc, sr, np.ones(len(sr)), np.array([""] * len(sr), dtype=object))
    up = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    full = shade(v, up, np.ones(3), light, 4, spheres=spheres)
    open_sky = shade(v, up, np.ones(3), light, 4)
    culled, count = _shade_by_cluster(v, t, cl, lists, spheres, lambda c: lists.lighting[c])
    err = np.abs(culled - full) / open_sky
    print("crowd culled+folded: max %.3f%% mean %.3f%%, spheres per point %.1f of %d"
          % (100 * err.max(), 100 * err.mean(), count.mean(), len(sr)))
    assert err.max() < 0.01
    assert count.mean() < 0.25 * len(sr)
    unfolded, _ = _shade_by_cluster(v, t, cl, lists, spheres, lambda c: light)   # folding makes it honest
    assert (np.abs(unfolded - full) / open_sky).max() > 0.01


def test_normal_cones_with_faces_contain_face_and_vertex_normals():
    """Against brute force: every vertex normal and face normal of a cluster lies in its cone; the
    face pass may be skipped only for cones already wider than ``only_below``."""
    rng = np.random.default_rng(9)
    v, t = grid_floor(10, 1.0)
    v = v + np.c_[np.zeros((len(v), 2)), rng.normal(0, 0.05, len(v))]      # a bumpy floor
    nrm = np.tile([0.0, 0.0, 1.0], (len(v), 1))                            # smooth normals all up
    cl = culling.cluster_receivers(v, t, cell_size=0.5, split_normals=True)
    axes, half = cl.normal_cones_with_faces(v, t, nrm)
    fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    for c in range(len(cl)):
        ang = np.arccos(np.clip(fn[cl.triangles_of(c)] @ axes[c], -1, 1))
        assert np.all(ang <= half[c] + 1e-9)
    assert half.max() > 0.05                    # the face normals widened the vertex cones (all zero)
    axes2, half2 = cl.normal_cones_with_faces(v, t, nrm, only_below=np.radians(20.0))
    np.testing.assert_allclose(half2, half)     # vertex cones are 0 here: every cluster gets the face pass


def test_horizon_classes_against_brute_force():
    """A sphere classed 'below' / 'above' is below / above the tangent plane of every vertex of the
    cluster for sampled normals of the cone."""
    rng = np.random.default_rng(12)
    v, t = grid_floor(6, 1.0)
    cl = culling.cluster_receivers(v, t, 4)
    centres, radii = cl.bounds(v)
    axes = np.tile([0.0, 0.0, 1.0], (len(cl), 1))
    half = np.full(len(cl), np.radians(10.0))
    slab = cl.slabs(v, centres, axes)
    sc = rng.uniform(-4, 4, (400, 3))
    sr = rng.uniform(0.05, 0.3, 400)
    below, above = culling.horizon_classes(radii, axes, half, slab, sc[None] - centres[:, None], sr)
    assert below.any() and above.any()
    tilt = np.radians(10.0)
    normals = np.array([[np.sin(tilt) * np.cos(p), np.sin(tilt) * np.sin(p), np.cos(tilt)]
                        for p in np.linspace(0, 2 * pi, 12, endpoint=False)] + [[0, 0, 1.0]])
    for c in range(len(cl)):
        pts = v[np.unique(t[cl.triangles_of(c)])]
        h = np.einsum("psk,nk->pns", sc[None] - pts[:, None], normals)    # (P, normals, S)
        assert np.all(h.max(axis=(0, 1))[below[c]] <= -sr[below[c]] + 1e-9)
        assert np.all(h.min(axis=(0, 1))[above[c]] >= sr[above[c]] - 1e-9)


@pytest.mark.parametrize("guard", [False, True])
def test_point_light_occlusion_is_folded_too(guard):
    """With a point light over a 2 x 2 crowd the folded per-cluster lighting (world + sun + the point
    light seen from the cluster centre) keeps culled shading within 1% of unculled (CPU reference,
    which evaluates the point light per shaded point). With the light guard (``light_spheres``, what the
    viewport passes) far spheres that may cover the lamp are kept and only the distant light is folded."""
    import dataclasses
    from shlight_addon.shading.lighting import Lighting, PointLight
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(21)
    v, t = grid_floor(24, 3.5)
    cl = culling.cluster_receivers(v, t, cell_size=culling.DEFAULT_CELL)
    centres, radii = cl.bounds(v)
    sc, sr = _crowd(rng, 3.5, 2, 16)
    light = Lighting(4, sky_and_sun(), [PointLight(np.array([0.5, 0.3, 3.0]), 0.2, np.array([300.0] * 3))])
    lamp = (np.array([[0.5, 0.3, 3.0]]), np.array([0.2])) if guard else None
    lists = culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, None,
                               light.distant, light.local_sh(centres), 4, light_spheres=lamp)
    spheres = SphereSet(sc, sr, np.ones(len(sr)), np.array([""] * len(sr), dtype=object))
    up = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    full = shade(v, up, np.ones(3), light, 4, spheres=spheres)
    open_sky = shade(v, up, np.ones(3), light, 4)
    culled = np.empty_like(full)
    for c in range(len(cl)):
        vid = np.unique(t[cl.triangles_of(c)])
        keep = lists.of(c)
        sub = SphereSet(sc[keep], sr[keep], np.ones(len(keep)), spheres.source[keep])
        culled[vid] = shade(v[vid], up[vid], np.ones(3), dataclasses.replace(light, distant=lists.lighting[c]),
                            4, spheres=sub)
    err = np.abs(culled - full) / open_sky
    print("point light culled+folded: max %.3f%% mean %.3f%%, kept %.1f of %d"
          % (100 * err.max(), 100 * err.mean(), lists.counts.mean(), len(sr)))
    assert err.max() < 0.01
    assert lists.counts.mean() < 0.5 * len(sr)


# ---------------------------------------------------------------- curved receivers (finer normal classes)

def _cylinder(x, y, radius=0.2, height=1.6, seg=24, rings=8):
    """A capped-less standing cylinder (a body stand-in): vertices, triangles, smooth outward vertex
    normals and the corner normals ``(3T, 3)`` (corner 3 t + k)."""
    phi = np.arange(seg) * (2 * pi / seg)
    z = np.linspace(0.05, height, rings + 1)
    pp, zz = np.meshgrid(phi, z)
    v = np.stack([x + radius * np.cos(pp.ravel()), y + radius * np.sin(pp.ravel()), zz.ravel()], 1)
    n = np.stack([np.cos(pp.ravel()), np.sin(pp.ravel()), np.zeros(pp.size)], 1)
    i = (np.arange(rings)[:, None] * seg + np.arange(seg)[None]).ravel()
    j = (np.arange(rings)[:, None] * seg + (np.arange(seg)[None] + 1) % seg).ravel()
    t = np.concatenate([np.stack([i, j, j + seg], 1), np.stack([i, j + seg, i + seg], 1)])
    return v, t, n, n[t.ravel()]


def test_corner_cones_contain_every_interpolated_normal():
    """Against brute force: random barycentric blends of each triangle's corner normals (what the
    shader interpolates) lie in their cluster's cone."""
    rng = np.random.default_rng(31)
    v, t, n, cn = _cylinder(0.0, 0.0)
    cn = cn + rng.normal(0, 0.1, cn.shape)                     # custom split normals, not the vertex ones
    for classes in (6, 14, 26, 40):
        cl = culling.cluster_receivers(v, t, cell_size=1.0, split_normals=classes,
                                       normals=cn.reshape(-1, 3, 3).sum(axis=1))
        axes, half = cl.corner_cones(cn)
        w = rng.dirichlet(np.ones(3), size=(len(t), 4))               # (T, 4, 3) barycentric
        unit = cn / np.linalg.norm(cn, axis=1, keepdims=True)
        blend = np.einsum("tsk,tkj->tsj", w, unit.reshape(-1, 3, 3))
        blend /= np.linalg.norm(blend, axis=-1, keepdims=True)
        for c in range(len(cl)):
            tri = cl.triangles_of(c)
            ang = np.arccos(np.clip(np.concatenate([unit.reshape(-1, 3, 3)[tri].reshape(-1, 3),
                                                    blend[tri].reshape(-1, 3)]) @ axes[c], -1, 1))
            assert np.all(ang <= half[c] + 1e-9)
    fine = culling.cluster_receivers(v, t, cell_size=1.0, split_normals=26, normals=cn.reshape(-1, 3, 3).sum(1))
    coarse = culling.cluster_receivers(v, t, cell_size=1.0, split_normals=True)
    assert np.median(fine.corner_cones(cn)[1]) < np.median(coarse.corner_cones(cn)[1])   # finer: narrower
    with pytest.raises(InvalidGeometryError):
        fine.corner_cones(cn[:-3])


def test_normal_classes_are_the_nearest_direction_and_separate_gets_its_own():
    rng = np.random.default_rng(32)
    for n in (6, 14, 26, 40):
        d = culling.normal_class_directions(n)
        assert d.shape == (n, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0)
        assert len(np.unique(np.round(d, 9), axis=0)) == n
    v, t = grid_floor(6, 1.0)
    normals = rng.normal(size=(len(t), 3))
    cl = culling.cluster_receivers(v, t, target_clusters=1, split_normals=26, normals=normals)
    d = culling.normal_class_directions(26)
    nearest = np.argmax(normals @ d.T, axis=1)
    for c in range(len(cl)):
        assert len(np.unique(nearest[cl.triangles_of(c)])) == 1           # one class per cluster
    assert len(cl) == len(np.unique(nearest))
    sep = np.zeros(len(t), bool)
    sep[::5] = True
    cl2 = culling.cluster_receivers(v, t, target_clusters=1, split_normals=26, normals=normals, separate=sep)
    for c in range(len(cl2)):
        s = sep[cl2.triangles_of(c)]
        assert s.all() or not s.any()
    with pytest.raises(ValueError):
        culling.normal_class_directions(1)


def test_cone_e0_range_closed_form_and_samples():
    """Constant sky c: E0 = pi c at every normal (closed form); with a sun the range brackets E0 at the
    axis and the sphere maximum is at least E0 of any direction sampled independently."""
    from shlight_addon.sh.zonal import clamped_cosine_zonal
    axes = np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0]])
    half = np.radians([10.0, 40.0, 80.0])
    lo, hi = culling.cone_e0_range(constant_sh(np.array([0.5, 0.2, 0.1]), 4), None, axes, half, 4)
    np.testing.assert_allclose(lo, np.tile(pi * np.array([0.5, 0.2, 0.1]), (3, 1)), rtol=1e-9)
    np.testing.assert_allclose(hi, lo, rtol=1e-9)
    light = sky_and_sun()
    lo, hi = culling.cone_e0_range(light, None, axes, half, 4)
    l_band = np.concatenate([[ll] * (2 * ll + 1) for ll in range(4)])
    hz = np.sqrt(4 * pi / (2 * l_band + 1)) * clamped_cosine_zonal(4)[l_band]
    e_axis = (eval_basis(axes, 4) * hz) @ light
    assert np.all(lo <= e_axis + 1e-12)
    e_any = (eval_basis(fibonacci_sphere(5000), 4) * hz) @ light
    assert np.all(hi[0] >= e_any.max(axis=0) * 0.98)
    assert np.all(lo[0] > lo[2])                      # facing the sun is brighter than facing away


def test_curved_receivers_cull_and_stay_within_one_percent():
    """Standing cylinders (bodies) in a 3 x 3 crowd of sphere columns, corner-normal cones, finer normal
    classes, exact below-horizon drop and folding gated by the unoccluded value: the CPU reference
    shading at interpolated pixel normals on the cylinders changes by < 1% of the unoccluded value (max
    and mean) against every sphere kept, and the lists are shorter than all spheres."""
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(33)
    sc, sr = _crowd(rng, 3.5, 3, 16)
    light = sky_and_sun()
    verts, tris, cns = [], [], []
    off = 0
    for x, y in ((0.0, -1.0), (3.5, 1.2), (-1.7, 1.75)):
        v, t, n, cn = _cylinder(x, y)
        verts.append(v)
        tris.append(t + off)
        cns.append(cn)
        off += len(v)
    v, t, cn = np.concatenate(verts), np.concatenate(tris), np.concatenate(cns)
    cl = culling.cluster_receivers(v, t, cell_size=1.0, split_normals=26, normals=cn.reshape(-1, 3, 3).sum(1))
    centres, radii = cl.bounds(v)
    axes, half = cl.corner_cones(cn)
    slabs = cl.slabs(v, centres, axes)
    lists = culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, None, light,
                               None, 4, cone_axes=axes, cone_half_angles=half, slabs=slabs,
                               fold_max_half=np.radians(60.0), fold_min_e0=0.05, exact_cones=True)
    spheres = SphereSet(sc, sr, np.ones(len(sr)), np.array([""] * len(sr), dtype=object))
    errs, count = [], []
    w = rng.dirichlet(np.ones(3), size=len(t))
    for c in range(len(cl)):
        tri = cl.triangles_of(c)
        p = np.einsum("tk,tkj->tj", w[tri], v[t[tri]])
        nn = np.einsum("tk,tkj->tj", w[tri], cn.reshape(-1, 3, 3)[tri])
        nn /= np.linalg.norm(nn, axis=1, keepdims=True)
        keep = lists.of(c)
        full = shade(p, nn, np.ones(3), light, 4, spheres=spheres)
        sub = SphereSet(sc[keep], sr[keep], np.ones(len(keep)), spheres.source[keep])
        culled = shade(p, nn, np.ones(3), lists.lighting[c], 4, spheres=sub)
        open_sky = shade(p, nn, np.ones(3), light, 4)
        errs.append((np.abs(culled - full) / open_sky).ravel())
        count.append(np.full(len(tri), len(keep)))
    err, count = np.concatenate(errs), np.concatenate(count)
    print("curved culled: max %.3f%% mean %.4f%%, spheres per triangle %.1f of %d"
          % (100 * err.max(), 100 * err.mean(), count.mean(), len(sr)))
    assert err.max() < 0.01 and err.mean() < 0.01
    assert count.mean() < 0.8 * len(sr)


def test_sphere_proxies_are_nested_halves_that_keep_the_summed_area():
    """Against brute force: each level partitions every source's spheres into nodes of consecutive ranks
    along the source's principal axis, parents contain their children, a node's ``o r^2`` is its members'
    sum, its opacity their largest and its extent ball contains every member sphere."""
    rng = np.random.default_rng(5)
    c = np.concatenate([rng.normal([0, 0, 0.8], [0.1, 0.1, 0.5], (13, 3)), rng.normal([3, 1, 0.8], 0.3, (16, 3)),
                        rng.normal([-2, 2, 1.0], 0.2, (1, 3))])
    r = rng.uniform(0.05, 0.15, len(c))
    o = rng.uniform(0.3, 1.0, len(c))
    src = np.array(["a"] * 13 + ["b"] * 16 + ["c"], dtype=object)
    px = culling.sphere_proxies(c, r, o, src, levels=4)
    members = []
    for L in range(4):
        a, b = px.level_offsets[L], px.level_offsets[L + 1]
        st = np.concatenate([px.starts[L], [len(c)]])
        level = [px.perm[st[i]:st[i + 1]] for i in range(b - a)]
        assert sorted(np.concatenate(level)) == list(range(len(c)))          # a partition
        for i, m in enumerate(level):
            g = a + i
            assert len(set(src[m])) == 1 and px.source[g] == src[m][0]
            np.testing.assert_allclose(px.opacity[g] * px.radii[g] ** 2, np.sum(o[m] * r[m] ** 2))
            assert px.opacity[g] == o[m].max()
            assert np.all(np.linalg.norm(c[m] - px.centres[g], axis=1) + r[m] <= px.extent[g] + 1e-12)
            if L:
                assert set(m) <= set(members[L - 1][px.parents[L][i]])
        members.append(level)
    for name, n in (("a", 13), ("b", 16)):                                  # principal-axis ranks
        idx = np.flatnonzero(src == name)
        d = c[idx] - c[idx].mean(0)
        axis = np.linalg.svd(d)[2][0]
        proj = dict(zip(idx, d @ axis))
        halves = [m for m in members[1] if src[m][0] == name]
        assert len(halves) == 2 and {len(h) for h in halves} <= {n // 2, n - n // 2}
        lo, hi = sorted(halves, key=lambda m: np.mean([proj[j] for j in m]))
        assert max(proj[j] for j in lo) <= min(proj[j] for j in hi) or \
            min(proj[j] for j in lo) >= max(proj[j] for j in hi)             # either sign of the axis


def test_proxy_cut_against_brute_force():
    """Per cluster the used nodes are exactly the coarsest ones with a small enough extent, every member
    replaceable, at least two counted, and no used ancestor (brute-force loop over the tree)."""
    rng = np.random.default_rng(8)
    sc, sr = _crowd(rng, 3.0, 3, 8)
    src = np.repeat(np.arange(9).astype(str), 8).astype(object)
    px = culling.sphere_proxies(sc, sr, np.ones(len(sr)), src, levels=3)
    cc = rng.uniform(-4, 4, (40, 3)) * [1, 1, 0.3]
    rho = rng.uniform(0.1, 0.8, 40)
    replaceable = rng.random((40, len(sr))) < 0.9
    counted = replaceable & (rng.random((40, len(sr))) < 0.8)
    angle = np.radians(10.0)
    used, replaced = culling.proxy_cut(px, cc, rho, replaceable, counted, angle)
    level_of = np.repeat(np.arange(3), np.diff(px.level_offsets))
    mem = []
    for L in range(3):
        st = np.concatenate([px.starts[L], [len(sr)]])
        mem += [px.perm[st[i]:st[i + 1]] for i in range(len(px.starts[L]))]
    for c in range(40):
        want = np.zeros(len(px), bool)
        for g in range(len(px)):
            ok = ((np.linalg.norm(px.centres[g] - cc[c]) - rho[c]) * np.tan(angle) >= px.extent[g]
                  and replaceable[c, mem[g]].all() and counted[c, mem[g]].sum() >= 2)
            anc = [h for h in range(len(px)) if level_of[h] < level_of[g] and set(mem[g]) <= set(mem[h])]
            want[g] = ok and not any(want[h] for h in anc)
        assert np.array_equal(used[c], want)
        rep = np.zeros(len(sr), bool)
        for g in np.flatnonzero(want):
            rep[mem[g]] = True
        assert np.array_equal(replaced[c], rep)
    assert used.any() and not used.all()


def _cluster_pixels(v, t, cn, w, cl, c, tri_owner):
    """One pixel per triangle of cluster ``c`` at the barycentric weights ``w`` (T, 3): ``(triangles, points,
    interpolated unit corner normals, receiver names)``."""
    tri = cl.triangles_of(c)
    p = np.einsum("tk,tkj->tj", w[tri], v[t[tri]])
    nn = np.einsum("tk,tkj->tj", w[tri], cn.reshape(-1, 3, 3)[tri])
    nn /= np.linalg.norm(nn, axis=1, keepdims=True)
    return tri, p, nn, np.array([tri_owner[c]] * len(tri), dtype=object)


def _bodies_among_columns(sc, bodies=(0, 5, 10, 15)):
    """Standing cylinders (``_cylinder``) at the columns ``bodies`` of a 16-sphere-per-walker crowd ``sc``, one
    receiver per body, clustered as the viewport does (1 m cells, 6 normal classes; clusters never mix two
    bodies): ``(v, t, corner normals, clusters, owner of each cluster)``."""
    verts, tris, cns, owner, off = [], [], [], [], 0
    for k in bodies:
        x, y = sc[16 * k:16 * k + 16, :2].mean(0)
        v, t, _n, cn = _cylinder(x, y)
        verts.append(v)
        tris.append(t + off)
        cns.append(cn)
        owner += ["w%02d" % k] * len(t)
        off += len(v)
    v, t, cn = np.concatenate(verts), np.concatenate(tris), np.concatenate(cns)
    owner = np.array(owner, dtype=object)
    cl = culling.cluster_receivers(v, t, cell_size=1.0, split_normals=6, normals=cn.reshape(-1, 3, 3).sum(1))
    labels = np.empty(len(t), np.int64)
    labels[cl.triangle_order] = np.repeat(np.arange(len(cl)), np.diff(cl.triangle_offsets))
    cl = culling.clusters_from_labels(labels * 16 + np.array([int(o[1:]) for o in owner]), t, len(v))
    return v, t, cn, cl, owner[cl.triangle_order[cl.triangle_offsets[:-1]]]


@pytest.mark.parametrize("lamp", [False, True])
def test_curved_receivers_with_proxies_stay_within_one_percent(lamp):
    """Standing cylinders (bodies) among 16 sphere columns (walkers, each its own source), with the
    viewport's settings (6 normal classes, corner cones, 20 deg folding, proxies): the far spheres the
    curved clusters would keep are merged into proxies, and the CPU reference shading at interpolated
    pixel normals stays within 1% of the unoccluded value of every other sphere kept, with far shorter
    lists. With a point light inside the crowd (``lamp``) no node that may cover it is used (its sharp
    shadow is per sphere): without that guard the error there exceeds 1%."""
    import dataclasses
    from shlight_addon.shading.lighting import Lighting, PointLight
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(12)
    sc, sr = _crowd(rng, 3.5, 4, 16)
    src = np.repeat(["w%02d" % k for k in range(16)], 16).astype(object)
    lights = Lighting(4, sky_and_sun(), [PointLight(np.array([3.5, 1.75, 1.0]), 0.1, np.array([400.0] * 3))]
                      if lamp else [])
    light = lights.distant
    v, t, cn, cl, tri_owner = _bodies_among_columns(sc)     # one receiver per body (as in the viewport)
    centres, radii = cl.bounds(v)
    axes, half = cl.corner_cones(cn)
    exclude = tri_owner[:, None] == src[None, :]
    common = dict(cone_axes=axes, cone_half_angles=half, slabs=cl.slabs(v, centres, axes),
                  fold_max_half=np.radians(20.0), fold_min_e0=0.05, exact_cones=True)
    local = lights.local_sh(centres) if lamp else None
    guard = (np.array([p.position for p in lights.points]), np.array([p.radius for p in lights.points])) \
        if lamp else None
    plain = culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, exclude,
                               light, local, 4, **common)

    def cull(guard):
        return culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, exclude,
                                  light, local, 4, sphere_source=src, proxy_angle=culling.DEFAULT_PROXY_ANGLE,
                                  light_spheres=guard, **common)
    lists = cull(guard)
    px = lists.proxies
    rows_c = np.concatenate([sc, px.centres])
    rows_r = np.concatenate([sr, px.radii])
    rows_o = np.concatenate([np.ones(len(sr)), px.opacity])
    rows_s = np.concatenate([src, px.source])
    spheres = SphereSet(sc, sr, np.ones(len(sr)), src)
    w = rng.dirichlet(np.ones(3), size=len(t))

    def errors(lists):
        errs, count, before = [], [], []
        for c in range(len(cl)):
            tri, p, nn, recv = _cluster_pixels(v, t, cn, w, cl, c, tri_owner)
            keep = lists.of(c)
            full = shade(p, nn, np.ones(3), lights, 4, receivers=recv, spheres=spheres)
            sub = SphereSet(rows_c[keep], rows_r[keep], rows_o[keep], rows_s[keep])
            lc = dataclasses.replace(lights, distant=lists.lighting[c])
            culled = shade(p, nn, np.ones(3), lc, 4, receivers=recv, spheres=sub)
            open_sky = shade(p, nn, np.ones(3), lights, 4)
            errs.append((np.abs(culled - full) / open_sky).ravel())
            count.append(np.full(len(tri), len(keep)))
            before.append(np.full(len(tri), len(plain.of(c))))
        return np.concatenate(errs), np.concatenate(count), np.concatenate(before)
    err, count, before = errors(lists)
    print("curved with proxies%s: max %.3f%% mean %.4f%%, spheres per triangle %.1f (without proxies %.1f) of %d"
          % (" and a lamp" if lamp else "", 100 * err.max(), 100 * err.mean(), count.mean(), before.mean(), len(sr)))
    assert err.max() < 0.01
    assert count.mean() < 0.3 * before.mean()
    if lamp:
        unguarded = errors(cull(None))[0]
        print("  without the lamp guard: max %.3f%%" % (100 * unguarded.max()))
        assert unguarded.max() > 0.01


@pytest.mark.parametrize("sky", ["dim", "bright"])
@pytest.mark.parametrize("pi_cones", [False, True])
def test_curved_receivers_log_fold_under_the_cap_model_stays_within_one_percent(sky, pi_cones):
    """Cap model (a 20 degree sun cap, a sky of 64 cells): standing cylinders (bodies) among 16 sphere columns
    with the viewport's settings and ``log_fold``: the far spheres of the curved clusters leave the lists
    (``pixel_log`` holds their summed log-SH seen from the cluster centre) and the CPU reference shading that
    adds it to each pixel's log sum (``shade(extra_log=)``) stays within 1% of the unoccluded value of every
    sphere shaded per pixel, under a dim and a bright (world-lit) sky, with the bodies' real corner cones and
    with cones of pi (what the viewport gives wide-coned bodies); the lists are much shorter than with
    proxies, every sphere that may cover the sun stays listed (the guard), and leaving the far log out breaks
    the 1%: it carries real occlusion."""
    import dataclasses
    from shlight_addon.shading.lighting import SunLight, cap_model_lighting, world_cells_constant
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(12)
    sc, sr = _crowd(rng, 3.5, 4, 16)
    src = np.repeat(["w%02d" % k for k in range(16)], 16).astype(object)
    sd = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    sky_rgb = np.array([0.08, 0.09, 0.1]) if sky == "dim" else np.array([0.8, 0.9, 1.0])
    sun_rgb = np.array([3.0, 2.8, 2.6]) if sky == "dim" else np.array([0.3, 0.28, 0.26])
    suns = [SunLight(sd, np.radians(20.0), sun_rgb)]
    world_sh = constant_sh(sky_rgb, 4)
    lights = cap_model_lighting(4, world_cells_constant(sky_rgb, 64), suns, world_sh=world_sh)
    cones = (np.array([sd]), np.array([np.radians(10.0)]))
    v, t, cn, cl, tri_owner = _bodies_among_columns(sc)
    centres, radii = cl.bounds(v)
    axes, half = cl.corner_cones(cn)
    slabs = cl.slabs(v, centres, axes)
    if pi_cones:
        axes, half = np.tile([0.0, 0.0, 1.0], (len(cl), 1)), np.full(len(cl), np.pi)
        slabs = np.stack([-radii, radii], axis=1)
    exclude = tri_owner[:, None] == src[None, :]
    common = dict(cone_axes=axes, cone_half_angles=half, slabs=slabs, fold_max_half=np.radians(20.0),
                  fold_min_e0=0.05, exact_cones=True, sphere_source=src, proxy_angle=culling.DEFAULT_PROXY_ANGLE,
                  sun_cones=cones)

    def cull(log_fold):
        return culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, exclude,
                                  world_sh, None, 4, log_fold=log_fold, **common)
    lists, proxied = cull(True), cull(False)
    assert proxied.pixel_log is None and lists.pixel_log is not None
    logged, lit = np.any(lists.pixel_log != 0.0, axis=1), np.any(lists.far_log != 0.0, axis=1)
    assert not np.any(logged & lit)               # a cluster folds into its lighting or into its pixels' log
    assert np.all(half[logged] > np.radians(20.0)) and logged.sum() > 0.3 * len(cl)
    # the guard: what may cover the sun is listed the same as without the log fold
    np.testing.assert_array_equal(lists.sun[:, :len(sr)] & lists.kept[:, :len(sr)],
                                  proxied.sun[:, :len(sr)] & proxied.kept[:, :len(sr)])
    spheres = SphereSet(sc, sr, np.ones(len(sr)), src)
    px = lists.proxies
    rows_c, rows_r = np.concatenate([sc, px.centres]), np.concatenate([sr, px.radii])
    rows_o, rows_s = np.concatenate([np.ones(len(sr)), px.opacity]), np.concatenate([src, px.source])
    w = rng.dirichlet(np.ones(3), size=len(t))
    errs, errs_without, count, count_proxied = [], [], [], []
    for c in range(len(cl)):
        tri, p, nn, recv = _cluster_pixels(v, t, cn, w, cl, c, tri_owner)
        keep = lists.of(c)
        if logged[c]:
            assert np.all(keep < len(sr))             # folded, not merged: no proxy node is listed
        full = shade(p, nn, np.ones(3), lights, 4, receivers=recv, spheres=spheres)
        sub = SphereSet(rows_c[keep], rows_r[keep], rows_o[keep], rows_s[keep])
        lc = dataclasses.replace(lights, distant=lists.lighting[c] - world_sh)   # (the fold's change only)
        culled = shade(p, nn, np.ones(3), lc, 4, receivers=recv, spheres=sub, extra_log=lists.pixel_log[c])
        without = shade(p, nn, np.ones(3), lc, 4, receivers=recv, spheres=sub)
        open_sky = shade(p, nn, np.ones(3), lights, 4)
        errs.append((np.abs(culled - full) / open_sky).ravel())
        errs_without.append((np.abs(without - full) / open_sky).ravel())
        count.append(np.full(len(tri), len(keep)))
        count_proxied.append(np.full(len(tri), len(proxied.of(c))))
    err, err_without = np.concatenate(errs), np.concatenate(errs_without)
    count, count_proxied = np.concatenate(count), np.concatenate(count_proxied)
    print("curved, log fold (%s sky, %s cones): max %.3f%% mean %.4f%% (without the far log %.2f%%), spheres "
          "per triangle %.1f (proxies %.1f) of %d" % (sky, "pi" if pi_cones else "real", 100 * err.max(),
                                                       100 * err.mean(), 100 * err_without.max(), count.mean(),
                                                       count_proxied.mean(), len(sr)))
    assert err.max() < 0.01
    assert err_without.max() > 0.01
    assert count.mean() < 0.5 * count_proxied.mean()


def test_sun_reach_contains_every_sphere_the_shader_tests_against_a_sun():
    """The shader's sun loop rejects a sphere at a pixel p exactly when angle(c - p, sun) >= sun half-angle
    + asin(r / |c - p|) (and p is outside the sphere); ``sun_reach`` must flag every pair that some point of
    the cluster ball does not reject (brute force over points sampled in and on the ball), and still reject
    most of the random pairs here (else the sun loop would gain nothing)."""
    rng = np.random.default_rng(11)
    C, S = 24, 80
    cc = rng.uniform(-3.0, 3.0, (C, 3))
    rho = rng.uniform(0.1, 0.8, C)
    sc = rng.uniform(-4.0, 4.0, (S, 3))
    sr = rng.uniform(0.03, 0.4, S)
    dirs = np.array([[0.3, 0.2, 1.0], [-0.5, 0.1, 0.6]])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    half = np.radians([15.0, 2.0])
    kept = rng.random((C, S)) < 0.8
    got = culling.sun_reach(cc, rho, kept, sc, sr, (dirs, half))
    assert not np.any(got & ~kept)
    u = fibonacci_sphere(200)
    pts = np.concatenate([u, 0.5 * u, 0.95 * u, np.zeros((1, 3))])               # in the unit ball
    need = np.zeros((C, S), bool)
    for c in range(C):
        p = cc[c] + rho[c] * pts                                                 # (P, 3)
        w = sc[None] - p[:, None]                                                # (P, S, 3)
        dist = np.linalg.norm(w, axis=2)
        b = np.arcsin(np.clip(sr[None] / dist, 0.0, 1.0))
        ang = np.arccos(np.clip(np.einsum("psk,lk->psl", w / dist[..., None], dirs), -1.0, 1.0))
        tested = (dist <= sr[None]) | np.any(ang < half[None, None] + b[..., None], axis=2)
        need[c] = tested.any(axis=0)
    need &= kept
    assert need.any()
    assert np.all(got[need])                                     # conservative: nothing the shader tests is cut
    assert np.count_nonzero(got) < 0.6 * np.count_nonzero(kept)  # and it does cut


def test_cull_frame_lists_the_sun_spheres_first():
    """With cap suns each cluster's list starts with exactly its ``sun`` spheres (ascending), then the rest
    (ascending); ``sun_counts`` counts them; without suns the lists are plain ascending."""
    v, t, cl, centres, radii, sc, sr = _small_floor_and_crowd(5)
    so = np.ones(len(sr))
    sun = (np.array([[0.6, 0.0, 0.8]]), np.radians([4.0]))
    lists = culling.cull_frame(centres, radii, sc, sr, so, np.radians(3.0), None, sky_and_sun(), None, 4,
                               sun_cones=sun)
    plain = culling.cull_frame(centres, radii, sc, sr, so, np.radians(3.0), None, sky_and_sun(), None, 4)
    assert np.array_equal(lists.kept, plain.kept) and plain.sun is None
    expect_sun = culling.sun_reach(centres, radii, lists.kept, sc, sr, sun)
    assert 0 < np.count_nonzero(expect_sun) < np.count_nonzero(lists.kept)
    for c in range(len(cl)):
        first = list(np.flatnonzero(expect_sun[c]))
        rest = list(np.flatnonzero(lists.kept[c] & ~expect_sun[c]))
        assert list(lists.of(c)) == first + rest
        assert lists.sun_counts[c] == len(first)
        assert list(plain.of(c)) == sorted(first + rest)
    sub = lists.rows(3, 9)
    for c in range(6):
        assert list(sub.of(c)) == list(lists.of(c + 3)) and sub.sun_counts[c] == lists.sun_counts[c + 3]


def test_cells_facing_against_sampled_normals():
    """A world cell is left out of a cone's loop only if every normal of the cone has max(0, n . d) = 0:
    brute force over normals sampled in the cones (axis, rings out to the half-angle)."""
    from shlight_addon.shading.shader_source import cells_facing
    rng = np.random.default_rng(2)
    dirs = fibonacci_sphere(64)
    axes = rng.normal(size=(12, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    half = np.radians(np.r_[0.0, 0.1, 5.0, 20.0, 45.0, 80.0, 89.0, 90.0, 100.0, 180.0, 3.0, 60.0])
    got = cells_facing(dirs, axes, half)
    assert got.shape == (12, 64)
    for c in range(12):
        e1 = np.cross(axes[c], [0.0, 0.0, 1.0] if abs(axes[c, 2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(axes[c], e1)
        t = np.linspace(0.0, min(half[c], np.pi), 40)[:, None]
        phi = np.linspace(0.0, 2 * np.pi, 73)[None, :]
        nrm = (np.cos(t)[..., None] * axes[c] + np.sin(t)[..., None] * (np.cos(phi)[..., None] * e1
                                                                          + np.sin(phi)[..., None] * e2))
        faced = np.any(nrm.reshape(-1, 3) @ dirs.T > 1e-9, axis=0)
        assert np.all(got[c][faced])                   # every cell some sampled normal faces is kept
        if half[c] < np.radians(80.0):
            assert not got[c].all()                    # and a narrow cone leaves some out
        assert got[c].sum() <= faced.sum() + 6         # tight up to the sampling near the horizon


def _cone_normals(axis, half, n, rng):
    """``n`` unit normals uniformly in the cone (axis, half-angle), the axis and its rim included."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(axis, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    t = np.arccos(1.0 - rng.uniform(0.0, 1.0, n) * (1.0 - np.cos(half)))
    t[:8] = half                                          # the rim, where the bounds are reached
    t[8] = 0.0
    phi = rng.uniform(0.0, 2 * pi, n)
    return (np.cos(t)[:, None] * axis + np.sin(t)[:, None] * (np.cos(phi)[:, None] * e1
                                                             + np.sin(phi)[:, None] * e2))


def test_fold_shares_bound_the_world_share_of_the_reference_shading():
    """``culling.fold_shares`` against the CPU reference (``reference.world_cells_light`` and
    ``distant_caps_light`` at sampled normals of each cone, no static visibility): never below the largest
    sampled world share, equal to it on a zero-width cone, 1 for clusters marked not free or with cones of
    90 degrees or more; a black world gives 0, a sun below the horizon of the whole cone 1, a NaN cell 1."""
    from shlight_addon.shading.lighting import SunLight, sun_caps, world_cells_equirect
    from shlight_addon.shading.reference import distant_caps_light, world_cells_light
    rng = np.random.default_rng(21)
    img = rng.uniform(0.02, 0.3, (16, 32, 3))
    img[12:14, 5:8] = 4.0                                 # a bright patch in the sky
    cells = world_cells_equirect(img, 64)
    suns = [SunLight(np.array([0.3, -0.2, 0.9]) / np.linalg.norm([0.3, -0.2, 0.9]), np.radians(10.0),
                     np.array([3.0, 2.7, 2.4])),
            SunLight(np.array([-0.6, 0.1, 0.4]) / np.linalg.norm([-0.6, 0.1, 0.4]), np.radians(40.0),
                     np.array([0.5, 0.6, 0.7]))]
    caps = sun_caps(suns)
    axes = rng.normal(size=(40, 3))
    axes[0] = (0.0, 0.0, 1.0)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    half = rng.uniform(0.0, np.radians(70.0), 40)
    half[:2] = 0.0
    half[2] = np.radians(95.0)
    free = np.ones(40, bool)
    free[3] = False
    share = culling.fold_shares(axes, half, caps, cells, free)
    unit = np.zeros((1, 16))
    unit[0, 0] = np.sqrt(4 * pi)
    worst = np.zeros(40)
    for c in range(40):
        nn = _cone_normals(axes[c], min(half[c], np.radians(89.0)), 400, rng) if half[c] > 0 else axes[c][None]
        vs = np.repeat(unit, len(nn), axis=0)
        e_w = world_cells_light(nn, vs, None, cells, 4)
        e_s = distant_caps_light(nn, vs, caps, 4)
        tot = e_w + e_s
        worst[c] = np.where(tot > 0, e_w / np.where(tot > 0, tot, 1.0), 1.0).max()
    print("fold shares: bound - sampled max %.4f (zero-width cones %.2e)"
          % ((share - worst)[4:].max(), np.abs(share - worst)[:2].max()))
    assert np.all(share >= worst - 1e-9)
    np.testing.assert_allclose(share[:2], worst[:2], rtol=1e-9, atol=1e-12)
    assert share[2] == 1.0 and share[3] == 1.0
    assert np.median(share[4:] - worst[4:]) < 0.1          # a bound that is used, not just 1
    black = type(cells)(cells.dirs, cells.solid, np.zeros_like(cells.radiance))
    assert np.all(culling.fold_shares(axes[:2], half[:2], caps, black) == 0.0)
    down = culling.fold_shares(np.array([[0.0, 0.0, -1.0]]), np.zeros(1), caps[:1], cells)
    assert down[0] == 1.0
    bad = type(cells)(cells.dirs, cells.solid, cells.radiance.copy())
    bad.radiance[5] = np.nan                             # broken light data: no relaxation, no NaN
    assert np.all(culling.fold_shares(axes[:4], half[:4], caps, bad) == 1.0)
    th = culling.fold_threshold(np.radians(3.0), np.array([1.0, 0.125, 1e-6, 0.0]))
    np.testing.assert_allclose(np.degrees(th), [3.0, 6.0, 9.0, 9.0])


def test_crowd_under_a_sun_folds_by_the_world_share_within_one_percent():
    """The 3 x 3 crowd on a floor under the cap model (a 20 degree sun cap and a dim sky of cells): with
    ``fold_share`` from ``fold_shares`` the floor folds spheres up to ~2x the angular radius, its lists are
    less than half as long, and the CPU reference shading of the culled + folded frame stays within 1% of
    the unoccluded value of the unculled one; every sphere that may cover the sun stays (the guard). Under a
    bright sky and a weak sun the true share (~1) keeps the error below 1% and claiming share 0 there
    exceeds it: the bound is what makes the wider threshold sound."""
    import dataclasses
    from shlight_addon.shading.lighting import SunLight, cap_model_lighting, sun_caps, world_cells_constant
    from shlight_addon.shading.reference import SphereSet, shade
    rng = np.random.default_rng(4)
    v, t = grid_floor(40, 5.0)
    cl = culling.cluster_receivers(v, t, cell_size=culling.DEFAULT_CELL)
    centres, radii = cl.bounds(v)
    sc, sr = _crowd(rng, 3.5, 3, 16)
    sd = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])
    suns = [SunLight(sd, np.radians(20.0), np.array([3.0, 2.8, 2.6]))]
    cells = world_cells_constant(np.array([0.08, 0.09, 0.1]), 64)
    world_sh = constant_sh(np.array([0.08, 0.09, 0.1]), 4)
    light = cap_model_lighting(4, cells, suns, world_sh=world_sh)
    cones = (np.array([sd]), np.array([np.radians(10.0)]))
    axes = np.tile([0.0, 0.0, 1.0], (len(cl), 1))
    half = np.zeros(len(cl))
    share = culling.fold_shares(axes, half, sun_caps(suns), cells)
    common = dict(cone_axes=axes, cone_half_angles=half, slabs=cl.slabs(v, centres, axes))

    def cull(share):
        return culling.cull_frame(centres, radii, sc, sr, np.ones(len(sr)), culling.DEFAULT_THETA_MIN, None,
                                  world_sh, None, 4, sun_cones=cones, fold_share=share, **common)
    spheres = SphereSet(sc, sr, np.ones(len(sr)), np.array([""] * len(sr), dtype=object))
    up = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    full = shade(v, up, np.ones(3), light, 4, spheres=spheres)
    open_sky = shade(v, up, np.ones(3), light, 4)

    def error(lists):          # the cap model's SH part gets only the fold's change
        culled, count = _shade_by_cluster(v, t, cl, lists, spheres,
                                          lambda c: dataclasses.replace(light, distant=lists.lighting[c] - world_sh))
        return (np.abs(culled - full) / open_sky).max(), count.mean()
    err0, n0 = error(cull(None))
    err1, n1 = error(cull(share))
    print("cap model crowd: world share %.3f; plain threshold max %.3f%% %.1f spheres per point, by share "
          "max %.3f%% %.1f" % (share.max(), 100 * err0, n0, 100 * err1, n1))
    assert share.max() < 0.15
    assert err1 < 0.01 and n1 < 0.5 * n0
    np.testing.assert_array_equal(cull(share).sun_counts, cull(None).sun_counts)
    # the bound matters: under a bright sky and a weak sun (share ~1) claiming share 0 breaks the 1%
    bright = dataclasses.replace(light, world_cells=world_cells_constant(np.array([0.8, 0.9, 1.0]), 64),
                                 suns=[dataclasses.replace(suns[0], irradiance=np.array([0.3, 0.28, 0.26]))])
    light, world_sh = bright, constant_sh(np.array([0.8, 0.9, 1.0]), 4)
    full = shade(v, up, np.ones(3), light, 4, spheres=spheres)
    open_sky = shade(v, up, np.ones(3), light, 4)
    true_share = culling.fold_shares(axes, half, sun_caps(light.suns), light.world_cells)
    err_true, _ = error(cull(true_share))
    err_lie, _ = error(cull(np.zeros(len(cl))))
    print("  bright sky: share %.3f, max %.3f%%; claiming share 0: max %.3f%%"
          % (true_share.min(), 100 * err_true, 100 * err_lie))
    assert true_share.min() > 0.7 and err_true < 0.01
    assert err_lie > 0.01


def _look_at(eye, target):
    """World -> view matrix of a camera at ``eye`` looking at ``target`` (+Z up unless looking along it)."""
    f = np.asarray(target, float) - eye
    f /= np.linalg.norm(f)
    up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    view = np.eye(4)
    view[0, :3], view[1, :3], view[2, :3] = r, u, -f
    view[:3, 3] = -view[:3, :3] @ eye
    return view


def test_facing_clusters_against_screen_space_winding():
    """``culling.facing_clusters`` against the rasteriser's own rule: a triangle is front facing when its
    projected (clip -> NDC) corners wind counter-clockwise. Over a bumpy two-sided terrain seen by
    perspective cameras from above and below and by orthographic ones, every cluster it calls facing has
    only counter-clockwise triangles (with ``back=True``: only clockwise ones), and it finds most of the
    clusters that have."""
    rng = np.random.default_rng(8)
    v, t = grid_floor(30, 3.0)
    v[:, 2] = 0.25 * np.sin(1.7 * v[:, 0]) * np.cos(1.3 * v[:, 1]) + rng.normal(0, 0.01, len(v))
    cl = culling.cluster_receivers(v, t, cell_size=0.5, split_normals=6)
    planes = culling.FacePlanes(v, t)
    tc = cl.triangle_cluster()
    found = possible = 0
    for k in range(12):
        below = k % 3 == 2
        eye = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -4.0 if below else rng.uniform(1.5, 6.0)])
        view = _look_at(eye, np.array([0.0, 0.0, 0.0]))
        ortho = k % 4 == 3
        if ortho:
            proj = np.diag([0.2, 0.2, -0.1, 1.0])
        else:
            fo, n, fa = 1.0 / np.tan(np.radians(40.0)), 0.05, 50.0
            proj = np.array([[fo, 0, 0, 0], [0, fo, 0, 0], [0, 0, (fa + n) / (n - fa), 2 * fa * n / (n - fa)],
                             [0, 0, -1, 0]])
        h = np.c_[v, np.ones(len(v))] @ (proj @ view).T
        assert np.all(h[:, 3] > 0)
        ndc = h[:, :2] / h[:, 3:4]
        a, b, c = ndc[t[:, 0]], ndc[t[:, 1]], ndc[t[:, 2]]
        area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
        eye_w, towards = culling.camera_side(view, proj)
        facing = culling.facing_clusters(planes, cl, eye_w, towards)
        backing = culling.facing_clusters(planes, cl, eye_w, towards, back=True)
        ccw = np.bincount(tc[area <= 0.0], minlength=len(cl)) == 0
        cw = np.bincount(tc[area >= 0.0], minlength=len(cl)) == 0
        assert not np.any(facing & ~ccw), k
        assert not np.any(backing & ~cw), k
        found += int(facing.sum()) + int(backing.sum())
        possible += int(ccw.sum()) + int(cw.sum())
        if below:
            assert not facing.any() and backing.any()
    print("facing clusters: %d found of %d whose triangles all wind one way" % (found, possible))
    assert found > 0.95 * possible



def test_cones_made_in_object_space_and_turned_hold_every_world_normal():
    """``frame_geometry(rotation=)``: under a similarity (rotation or mirror times a uniform scale) the cones of
    the object-space corner normals, turned, are the world-space cones (same angles), and they contain every
    world corner normal; ``viewport.similarity_rotation`` finds the rotation of such a normal matrix and
    refuses a non-uniform scale, whose cones must be made from the world normals."""
    from shlight_addon.blender.viewport import SIMILARITY_TOLERANCE, similarity_rotation, _times
    from shlight_addon.small_linalg import det_cofactors3 as _det_cofactors
    rng = np.random.default_rng(5)
    v = rng.normal(size=(400, 3))
    t = rng.integers(0, 400, size=(600, 3))
    t = t[(t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])]
    cn = rng.normal(size=(3 * len(t), 3)) + [0.0, 0.0, 2.0]                 # object-space corner normals
    cl = culling.cluster_receivers(v, t, target_clusters=12)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    for m3 in (2.5 * q, -0.7 * q, np.diag([1.0, 1.0, 3.0]) @ q):            # rotation, mirror, non-uniform
        det, cof = _det_cofactors(m3)
        nm = cof / det                                                      # world rows: n @ nm
        world_n = _times(cn, nm)
        world_v = v @ m3.T
        rot = similarity_rotation(nm)
        if np.allclose(np.abs(np.linalg.svd(m3)[1] / np.linalg.svd(m3)[1][0]), 1.0):
            assert rot is not None
            c1, r1, a1, h1, s1 = cl.frame_geometry(world_v, cn, rot, SIMILARITY_TOLERANCE)
            c0, r0, a0, h0, s0 = cl.frame_geometry(world_v, world_n)
            np.testing.assert_allclose(a1, a0, atol=1e-9)
            assert np.all(h1 >= h0) and np.all(h1 - h0 <= SIMILARITY_TOLERANCE + 1e-9)
            unit = world_n / np.linalg.norm(world_n, axis=1, keepdims=True)
            tc = cl.triangle_cluster()
            cos = np.einsum("nk,nk->n", unit, a1[np.repeat(tc, 3)])
            assert np.all(np.arccos(np.clip(cos, -1, 1)) <= h1[np.repeat(tc, 3)] + 1e-12)
        else:
            assert rot is None
