"""SH engine accuracy against independent references (quadrature, closed forms, explicit formulas)."""
from math import factorial, pi, sqrt

import numpy as np
import pytest

from shlight_addon.errors import SHInputError
from shlight_addon.sh import basis, logexp, products, projection, rotation, sampling, tables, zonal

ORDERS = (2, 3, 4, 5, 6)


def gl_sphere(nt, nphi):
    """Gauss-Legendre (cos theta) x uniform phi quadrature: directions (N, 3), weights (N,)."""
    t, wt = np.polynomial.legendre.leggauss(nt)
    phi = 2 * pi * (np.arange(nphi) + 0.5) / nphi
    st = np.sqrt(1 - t * t)
    d = np.stack(np.broadcast_arrays(st[:, None] * np.cos(phi), st[:, None] * np.sin(phi), t[:, None]), -1)
    return d.reshape(-1, 3), np.repeat(wt, nphi) * 2 * pi / nphi


def slow_basis(dirs, order):
    """Obviously-correct reference: spherical angles, explicit-sum associated Legendre (CS phase), trig."""
    theta = np.arccos(np.clip(dirs[:, 2], -1, 1))
    phi = np.arctan2(dirs[:, 1], dirs[:, 0])
    x = np.cos(theta)
    out = np.zeros((dirs.shape[0], order * order))
    for l in range(order):
        for m in range(-l, l + 1):
            am = abs(m)
            # P_l^m(x) = (-1)^m (1-x^2)^(m/2) d^m/dx^m P_l(x), P_l = 2^-l sum_k (-1)^k C(l,k) C(2l-2k,l) x^(l-2k)
            d = np.zeros_like(x)
            for k in range(l // 2 + 1):
                p = l - 2 * k
                if p < am:
                    continue
                c = (-1) ** k * factorial(l) / (factorial(k) * factorial(l - k)) \
                    * factorial(2 * l - 2 * k) / (factorial(l) * factorial(l - 2 * k)) / 2 ** l
                d += c * factorial(p) / factorial(p - am) * x ** (p - am)
            plm = (-1) ** am * np.sin(theta) ** am * d
            kk = sqrt((2 * l + 1) / (4 * pi) * factorial(l - am) / factorial(l + am))
            if m == 0:
                y = kk * plm
            elif m > 0:
                y = sqrt(2) * kk * plm * np.cos(m * phi)
            else:
                y = sqrt(2) * kk * plm * np.sin(am * phi)
            out[:, l * l + l + m] = y
    return out


def unit(rng, n):
    d = rng.normal(size=(n, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


@pytest.mark.parametrize("order", ORDERS)
def test_basis_orthonormal_and_matches_slow_reference(order):
    d, w = gl_sphere(order + 2, 2 * order + 2)  # exact for degree 2(order-1)
    y = basis.eval_basis(d, order)
    np.testing.assert_allclose((y * w[:, None]).T @ y, np.eye(order * order), atol=1e-6)
    pts = unit(np.random.default_rng(order), 200)
    pts = np.concatenate([pts, [[0, 0, 1.0], [0, 0, -1.0]]])
    np.testing.assert_allclose(basis.eval_basis(pts, order), slow_basis(pts, order), atol=1e-12)


def test_basis_condon_shortley_signs():
    d = np.array([[0.3, 0.4, np.sqrt(1 - 0.25)]])
    y = basis.eval_basis(d, 2)[0]
    c = 0.4886025119029199
    np.testing.assert_allclose(y, [0.28209479177387814, -c * 0.4, c * d[0, 2], -c * 0.3], rtol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_cap_and_clamped_cosine_closed_forms_vs_integration(order):
    alpha = np.radians([0.0, 3.0, 17.0, 45.0, 80.0, 90.0, 135.0])
    t, wt = np.polynomial.legendre.leggauss(200)
    ref = np.zeros((alpha.size, order))
    for a_i, a in enumerate(alpha):
        c = np.cos(a)
        tt = c + (1 - c) * (t + 1) / 2  # nodes on [cos a, 1]
        dirs = np.stack([np.sqrt(1 - tt * tt), 0 * tt, tt], 1)
        y = basis.eval_basis(dirs, order)[:, [l * l + l for l in range(order)]]
        ref[a_i] = 2 * pi * (wt * (1 - c) / 2) @ y  # zonal: integrate over phi analytically
    np.testing.assert_allclose(zonal.cap_zonal(alpha, order), ref, atol=1e-5)
    vis = zonal.sphere_visibility_zonal(alpha, order, opacity=0.7)
    full = np.zeros(order)
    full[0] = sqrt(4 * pi)
    np.testing.assert_allclose(vis, full - 0.7 * ref, atol=1e-5)
    # clamped cosine: irradiance constants A_l = sqrt(4 pi/(2l+1)) z_l = pi, 2pi/3, pi/4, 0, -pi/24, 0
    a_hat = np.array([pi, 2 * pi / 3, pi / 4, 0.0, -pi / 24, 0.0])[:order]
    np.testing.assert_allclose(zonal.clamped_cosine_zonal(order) * np.sqrt(4 * pi / (2 * np.arange(order) + 1)),
                               a_hat, atol=1e-12)


@pytest.mark.parametrize("order", (3, 6))
def test_rotate_zonal_equals_projection_of_rotated_cap(order):
    rng = np.random.default_rng(1)
    axes = unit(rng, 3)
    alpha = np.radians([20.0, 50.0, 75.0])
    d, w = gl_sphere(400, 800)
    for ax, a in zip(axes, alpha):
        inside = (d @ ax) >= np.cos(a)
        ref = projection.project_samples(d, inside.astype(float), order, weights=w)
        np.testing.assert_allclose(zonal.rotate_zonal(zonal.cap_zonal([a], order), ax[None])[0], ref, atol=2e-3)
    # the same at machine precision for a smooth zonal function (band-limited: (d.ax)^3)
    ax = axes[0]
    ref = projection.project_samples(d, (d @ ax) ** 3, order, weights=w)
    zdirs, zw = gl_sphere(40, 8)
    z = projection.project_samples(zdirs, zdirs[:, 2] ** 3, order, weights=zw)[[l * l + l for l in range(order)]]
    np.testing.assert_allclose(zonal.rotate_zonal(z, ax[None])[0], ref, atol=1e-10)


@pytest.mark.parametrize("order", ORDERS)
def test_rotation_commutes_with_projection(order):
    rng = np.random.default_rng(order)
    R = sampling.random_rotations(1, rng)[0]
    a = unit(rng, 1)[0] * 1.7
    func = lambda dirs: np.exp(dirs @ a) + np.cos(3 * dirs[:, 0])  # noqa: E731  smooth, not band-limited
    d, w = gl_sphere(60, 120)
    f = projection.project_samples(d, func(d), order, weights=w)
    g_ref = projection.project_samples(d, func(d @ R), order, weights=w)  # g(w) = f(R^T w)
    rot = rotation.SHRotation(R, order)
    np.testing.assert_allclose(rot.apply(f), g_ref, atol=1e-5)
    rgb = np.stack([f, 2 * f, -f], axis=1)
    np.testing.assert_allclose(rot.apply_channels(rgb), np.stack([g_ref, 2 * g_ref, -g_ref], 1), atol=1e-5)
    np.testing.assert_allclose(rot.apply(np.stack([f, f])), np.stack([g_ref, g_ref]), atol=1e-5)
    with pytest.raises(SHInputError):
        rotation.SHRotation(np.diag([1.0, 1.0, -1.0]), order)


@pytest.mark.parametrize("order", ORDERS)
def test_gaunt_closed_form_vs_quadrature_and_counts(order):
    t = products.gaunt_tensor(order)
    np.testing.assert_allclose(t.dense, products.gaunt_quadrature(order), atol=1e-12)
    expected = {2: (10, 7), 3: (83, 52), 4: (353, 194), 5: (1158, 623), 6: (2907, 1517)}[order]
    assert (t.nnz, t.sq_nnz) == expected
    np.testing.assert_allclose(t.dense[0], np.eye(order * order) / sqrt(4 * pi), atol=1e-15)


@pytest.mark.parametrize("order", ORDERS)
def test_triple_product_is_projection_of_pointwise_product(order):
    rng = np.random.default_rng(order)
    k = order * order
    f, g = rng.normal(size=(3, k)), rng.normal(size=(3, k))
    d, w = gl_sphere(2 * order, 3 * order + 1)  # exact for the degree 3(order-1) integrand
    y = basis.eval_basis(d, order)
    ref = ((y @ f.T) * (y @ g.T) * w[:, None]).T @ y
    np.testing.assert_allclose(products.triple_product(f, g), ref, atol=1e-6)
    np.testing.assert_allclose(products.square(f), ((y @ f.T) ** 2 * w[:, None]).T @ y, atol=1e-6)
    np.testing.assert_allclose(products.square_folded(f), products.square(f), atol=1e-12)
    np.testing.assert_allclose(products.product_matrix(f[0]) @ g[0], ref[0], atol=1e-6)
    np.testing.assert_allclose(products.double_product(f, g), ((y @ f.T) * (y @ g.T) * w[:, None]).sum(0),
                               atol=1e-9)
    big = rng.normal(size=(products.CHUNK_ROWS + 5, k))  # chunked path
    np.testing.assert_allclose(products.triple_product(big, big[::-1])[-3:], np.einsum(
        "ijk,nj,nk->ni", products.gaunt_quadrature(order), big[-3:], big[::-1][-3:]), atol=1e-9)


def test_equirect_mapping_is_cycles_and_projection_is_exact():
    h, w = 64, 128
    dirs = projection.equirect_directions(h, w)
    # Cycles direction_to_equirectangular, range (-2pi, pi, -pi, pi): u = (atan2(y,x) - pi)/(-2pi), v = (acos z - pi)/(-pi)
    u = (np.arctan2(dirs[..., 1], dirs[..., 0]) - pi) / (-2 * pi)
    v = (np.arccos(np.clip(dirs[..., 2], -1, 1)) - pi) / (-pi)
    np.testing.assert_allclose(u, ((np.arange(w) + 0.5) / w)[None, :].repeat(h, 0), atol=1e-12)
    np.testing.assert_allclose(v, ((np.arange(h) + 0.5) / h)[:, None].repeat(w, 1), atol=1e-12)
    assert dirs[-1, w // 2, 2] > 0.99 and dirs[h // 2, w // 2, 0] > 0.99  # top row = zenith, centre = +x
    np.testing.assert_allclose(projection.equirect_solid_angles(h, w).sum() * w, 4 * pi, rtol=1e-12)
    # a smooth environment, sampled at the pixel centres, projects to its SH within discretisation error
    a = np.array([0.3, -0.5, 0.8])
    env = lambda d: np.exp(d @ a)[..., None] * np.array([1.0, 0.5, 2.0])  # noqa: E731
    gd, gw = gl_sphere(40, 80)
    ref = projection.project_samples(gd, env(gd), 4, weights=gw)
    img = np.concatenate([env(dirs), np.ones((h, w, 1))], axis=2)  # RGBA, alpha projected too
    got = projection.project_equirect(img.astype(np.float32), 4)
    assert got.shape == (16, 4)
    np.testing.assert_allclose(got[:, :3], ref, atol=2e-3 * np.abs(ref).max())
    np.testing.assert_allclose(got[:, 3], [sqrt(4 * pi)] + [0] * 15, atol=1e-3)  # pixel-constant model
    with pytest.raises(SHInputError):
        projection.project_equirect(np.full((4, 8, 3), np.nan), 3)


def test_project_samples_fibonacci():
    d = sampling.fibonacci_sphere(20000)
    c = projection.project_samples(d, 1.0 + d[:, 2], 3)
    np.testing.assert_allclose(c, [sqrt(4 * pi), 0, sqrt(4 * pi / 3), 0, 0, 0, 0, 0, 0], atol=1e-3)


def test_single_sphere_log_matches_published_table():
    # public SHEXP table (111116/shexp-demo lut/lut4) rows 512 and 800 of 1024: alpha = i/1023 * 90 deg
    alpha = np.radians(np.array([512, 800]) / 1023 * 90)
    ref = np.array([[-1.3196, -1.9590, -1.8962, -1.3848], [-3.3776, -4.4254, -3.0531, -1.1143]])
    g = tables.zonal_to_full(zonal.sphere_visibility_zonal(alpha, 4))
    f = logexp.sh_log(g)
    np.testing.assert_allclose(f[:, [0, 2, 6, 12]], ref, atol=2e-4)
    m_zero = np.ones(16, bool)
    m_zero[[0, 2, 6, 12]] = False
    assert np.abs(f[:, m_zero]).max() < 1e-10  # the log of a zonal function is zonal
    np.testing.assert_allclose(tables.blocker_log_table(4).lookup(alpha), ref, atol=2e-4)


@pytest.mark.parametrize("order", (3, 4, 6))
def test_exp_exact_vs_series_and_log_inverse(order):
    rng = np.random.default_rng(order)
    f = rng.normal(size=(4, order * order)) * 0.3
    series = np.zeros_like(f)
    term = np.zeros_like(f)
    term[:, 0] = sqrt(4 * pi)
    for n in range(1, 40):  # product series 1 + f + f*f/2! + ...
        series += term
        term = products.triple_product(term, f) / n
    np.testing.assert_allclose(logexp.exp_exact(f), series, atol=1e-10)
    # sh_log without clamping is ln(M_g) 1: Mercator series of ln(I + X), X = M_g - I, for g near 1
    g = f * 0.5
    g[:, 0] += sqrt(4 * pi)
    x = products.product_matrix(g) - np.eye(order * order)
    assert np.abs(np.linalg.eigvalsh(x)).max() < 0.9
    one = np.zeros(order * order)
    one[0] = sqrt(4 * pi)
    ref = np.zeros_like(g)
    power = np.broadcast_to(one, g.shape).copy()
    for n in range(1, 400):
        power = np.einsum("nij,nj->ni", x, power)
        ref += (-1) ** (n + 1) * power / n
    np.testing.assert_allclose(logexp.sh_log(g, eps_rel=1e-12), ref, atol=1e-9)
    # DC isolation is exact
    f2 = f.copy()
    f2[:, 0] += 1.3
    np.testing.assert_allclose(logexp.exp_exact(f2), logexp.exp_exact(f) * np.exp(1.3 / sqrt(4 * pi)), rtol=1e-10)
    with pytest.raises(SHInputError):
        logexp.sh_log(np.full(order * order, np.nan))


def _blockers_above(rng, n, lo_deg, hi_deg):
    z = rng.uniform(np.sin(np.radians(10)), 1, n)
    p = rng.uniform(0, 2 * pi, n)
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(p), r * np.sin(p), z], 1), np.radians(rng.uniform(lo_deg, hi_deg, n))


def test_hde_of_log_sum_reproduces_truncated_product_order4():
    order = 4
    rng = np.random.default_rng(7)
    table = tables.blocker_log_table(order)
    for nb in (1, 2, 4, 8, 12, 16):
        for _ in range(6):
            d, a = _blockers_above(rng, nb, 3.0, 20.0)
            vis = zonal.rotate_zonal(zonal.sphere_visibility_zonal(a, order), d)
            prod = vis[0]
            for v in vis[1:]:
                prod = products.triple_product(prod, v)  # exact truncated product, one by one
            f_direct = logexp.sh_log(vis).sum(axis=0)
            f_table = zonal.rotate_zonal(table.lookup(a), d).sum(axis=0)
            for f in (f_direct, f_table):
                assert np.abs(logexp.exp_hde(f) - prod).max() <= 0.02 * prod[0], nb


def test_hde_close_to_exact_exp_and_ol_small_norm_limit():
    rng = np.random.default_rng(3)
    for order in (3, 4, 5):
        f = tables.random_blocker_logs(order, 40, rng, max_blockers=8)
        ref = logexp.exp_exact(f)
        hde = logexp.exp_hde(f)
        scale = ref[:, :1]
        assert np.median(np.abs(hde - ref).max(axis=1, keepdims=True) / scale) < 0.01
        tab = tables.ol_table(order)
        # a(n) = 1 + n^2/(8 pi) + O(n^3): DC of f^*f^/2 is |f^|^2 / (2 sqrt(4 pi))
        n = tab.norms[(tab.norms > 0.05) & (tab.norms < 0.2)]
        a, b = tab.lookup(n)
        np.testing.assert_allclose(a - 1, n * n / (8 * pi), rtol=0.25)
        assert tab.a[0] == 1.0 and tab.b[0] == 1.0 and np.all(b[1:] <= 1.0)
        # OL equals exp at tiny arguments
        tiny = f * (0.01 / np.linalg.norm(f[:, 1:], axis=1, keepdims=True))
        tiny[:, 0] = f[:, 0]
        np.testing.assert_allclose(logexp.exp_ol(tiny), logexp.exp_exact(tiny), atol=1e-4 * np.abs(ref).max())


@pytest.mark.parametrize("order", (2, 4, 6))
def test_blocker_table_grid_interpolation_and_texture_layout(order):
    tab = tables.blocker_log_table(order)
    assert tab.values.shape == (16, 1024, order) and tab.values.dtype == np.float32
    assert np.abs(tab.values[0]).max() == 0.0 and np.abs(tab.values[:, 0]).max() == 0.0  # opacity 0, alpha 0
    rng = np.random.default_rng(order)
    alpha = rng.uniform(0.02, pi / 2 - 0.02, 30)
    opacity = rng.choice(tab.opacity[1:], 30)  # on opacity grid lines, between alpha samples
    direct = logexp.sh_log(tables.zonal_to_full(zonal.sphere_visibility_zonal(alpha, order, opacity)))
    direct = direct[:, tables.zonal_indices(order)]
    err = np.abs(tab.lookup(alpha, opacity) - direct) / np.maximum(1.0, np.abs(direct).max(axis=1, keepdims=True))
    assert np.median(err) < 1e-4 and err.max() < 1e-2
    tex = tab.texture_data()
    rows = tab.rows_per_opacity
    assert tex.shape == (16 * rows, 1024, 4) and tex.dtype == np.float32
    io, ia, l = 5, 700, order - 1
    assert tex[io * rows + l // 4, ia, l % 4] == tab.values[io, ia, l]
    # row sets at given opacities: the table interpolated in opacity; on a grid value exactly its row
    ops = np.array([tab.opacity[5], 0.37, 1.0])
    tex_o = tab.texture_data(ops)
    assert tex_o.shape == (3 * rows, 1024, 4)
    assert tex_o[0 * rows + l // 4, ia, l % 4] == tab.values[5, ia, l]
    assert tex_o[2 * rows + l // 4, ia, l % 4] == tab.values[-1, ia, l]
    i0 = int(0.37 * 15)
    t = 0.37 * 15 - i0
    mid = (1 - t) * tab.values[i0, ia, l].astype(np.float64) + t * tab.values[i0 + 1, ia, l]
    assert abs(tex_o[1 * rows + l // 4, ia, l % 4] - mid) <= 1e-6 * max(1.0, abs(mid))
    with pytest.raises(SHInputError):
        tab.lookup([np.nan])


def test_bad_input_raises():
    with pytest.raises(SHInputError):
        basis.eval_basis(np.zeros((1, 3)), 0)
    with pytest.raises(SHInputError):
        products.triple_product(np.zeros(5), np.zeros(5))
    with pytest.raises(SHInputError):
        zonal.cap_zonal([np.nan], 3)
    with pytest.raises(SHInputError):
        logexp.sh_log(-np.eye(9)[0])  # product matrix -I/sqrt(4pi)*... has no positive eigenvalue
