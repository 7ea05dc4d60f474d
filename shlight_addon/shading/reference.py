"""CPU reference of the unified per-pixel SH shading (numpy; the GLSL shader mirrors it step by step).

Per shaded point p with unit normal n (world space), receiver object name ``receiver``:

1. ``V_s`` (K,): static visibility (PRT interpolated, volume sample, their product, or 1):
   :func:`static_visibility`; object-space (self) bakes are first turned to world by :func:`prt_to_world`.
2. ``V_b`` (K,): blocker visibility ``exp*(sum_s R_s log_table(alpha_s, opacity_s))`` over the spheres
   that may shadow p (``clip_spheres``: tangent-plane clipping with the continuity fade of
   research-sh_algorithms.md section 1.6; spheres containing p with their centre behind its tangent plane,
   and the receiver's own spheres, skipped).
3. ``colour = albedo / pi * (<V_s * V_b, H(n) * L_distant> + sum_lights L_i E_i s_i)`` (``*`` = SH triple
   product truncated to order n, ``H(n)`` the clamped cosine rotated to n, per RGB channel), L_distant =
   world + suns. Point/area lights are caps seen from p (``lighting.local_light_caps``): ``E_i`` the exact
   unshadowed cap irradiance (``lighting.cap_irradiance``, horizon clipped; order-4 SH of the cosine is 6%
   high head-on and 8% low at 60 degrees), ``s_i = prod_j (1 - o_j |cap_i ∩ sphere_j| / |cap_i|)`` the
   unblocked fraction of the light's cap, from the (clipped) sphere caps by the exact cap-cap intersection
   solid angle (:func:`cap_overlap`): sharp where order-4 SH would blur a lamp's shadow by ~30 degrees.
   Local lights get no V_s (it says whether a ray escapes the scene, so it would black out a lamp
   inside a room).
   Cap model (``lighting.suns`` / ``lighting.world_cells``, built by ``lighting.cap_model_lighting``;
   benchmarks/bench_shading_error_budget.py): each sun is a distant cap lit like the local lights and
   additionally times its static fraction :func:`static_cap_fraction`; the world is M cells each lit the
   same way, times the blocker ratio ``<V_s * V_b, T(n)> / <V_s, T(n)>`` (T(n) the cells' cosine-weighted
   light projected to order n): :func:`distant_caps_light`, :func:`world_cells_light`.
   Display ``VISIBILITY`` returns ``<V_s * V_b, H(n)> / pi`` (1 where unoccluded) in all channels.

Shapes: points/normals ``(N, 3)``, SH ``(N, K)``, colours ``(N, 3)``; all world space.
"""
from dataclasses import dataclass
from math import pi

import numpy as np

from ..errors import ShlightError
from ..sh.basis import SQRT_4PI, band_of_index, check_order, eval_basis, sh_count
from .lighting import Lighting, cap_irradiance, local_light_caps, sharpen_gain, sun_caps


@dataclass
class SphereSet:
    """Sphere blockers in world space: ``centers`` (S, 3), ``radii`` (S,), ``opacity`` (S,) in [0, 1],
    ``source`` (S,) name of the object each sphere stands for ('' = none)."""

    centers: np.ndarray
    radii: np.ndarray
    opacity: np.ndarray
    source: np.ndarray

    @classmethod
    def from_blockers(cls, blockers):
        """From any object with ``centers, radii, opacity, source`` (e.g. ops_spheres.BlockerSet)."""
        if blockers is None:
            return cls.empty()
        c = np.asarray(blockers.centers, dtype=np.float64).reshape(-1, 3)
        r = np.asarray(blockers.radii, dtype=np.float64).reshape(-1)
        o = np.asarray(blockers.opacity, dtype=np.float64).reshape(-1)
        s = np.asarray(list(blockers.source) if blockers.source is not None else [""] * len(r), dtype=object)
        ok = np.all(np.isfinite(c), axis=1) & np.isfinite(r) & (r > 0) & np.isfinite(o) & (o > 0)
        return cls(c[ok], r[ok], np.clip(o[ok], 0.0, 1.0), s[ok])

    @classmethod
    def empty(cls):
        return cls(np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0, dtype=object))

    def __len__(self):
        return len(self.radii)


def clip_spheres(points, normals, centers, radii):
    """Clip spheres to the part above each point's tangent plane.

    points, normals ``(N, 3)``; centers ``(S, 3)``, radii ``(S,)``. Returns
    ``alpha (N, S)`` angular radius (rad), ``dirs (N, S, 3)`` unit directions to the (clipped) centre and
    ``use (N, S)`` bool. Rules (section 1.6 of the research notes): with v = c - p, h = v.n:
    skip if ``h + r <= 0`` (below the plane) or ``|v| <= r and h <= 0`` (contains p, centre behind the
    plane); a sphere containing p with its centre above the plane is clipped like any straddling one, so
    a proxy sinking into the floor darkens the contact continuously instead of popping to unshadowed;
    if ``|h| < r`` (straddles) use
    centre ``((c + r n) + (c - h n)) / 2`` and radius ``(r + h) / 2``, and when ``h <= 0`` fade that radius
    by ``min(1, (|p - (c - h n)| - d) / d)``, ``d = sqrt(r^2 - h^2)``.
    """
    p = np.asarray(points, float)[:, None, :]
    n = np.asarray(normals, float)[:, None, :]
    c = np.asarray(centers, float)[None]
    r = np.asarray(radii, float)[None]
    v = c - p
    h = np.sum(v * n, axis=-1)
    dist = np.linalg.norm(v, axis=-1)
    use = (h + r > 0.0) & ~((dist <= r) & (h <= 0.0))
    straddle = np.abs(h) < r
    foot = c - h[..., None] * n                          # centre projected onto the tangent plane
    top = c + r[..., None] * n
    c2 = np.where(straddle[..., None], 0.5 * (top + foot), c)
    r2 = np.where(straddle, 0.5 * (r + h), r)
    d = np.sqrt(np.maximum(r * r - h * h, 0.0))
    planar = np.linalg.norm(p - foot, axis=-1)
    fade = np.clip((planar - d) / np.maximum(d, 1e-12), 0.0, 1.0)
    r2 = np.where(straddle & (h <= 0.0), r2 * fade, r2)
    v2 = c2 - p
    d2 = np.linalg.norm(v2, axis=-1)
    alpha = np.arcsin(np.clip(r2 / np.maximum(d2, 1e-12), 0.0, 1.0))
    dirs = v2 / np.maximum(d2, 1e-12)[..., None]
    use &= r2 > 0.0
    return np.where(use, alpha, 0.0), dirs, use


def prt_to_world(vis, rotation, order):
    """Object-space (self-baked) visibility ``(N, K)`` to world: ``SHRotation(rotation).apply``.

    rotation ``(3, 3)``: the object's world rotation (its matrix with the column scales removed).
    """
    from ..sh.rotation import SHRotation
    return SHRotation(np.asarray(rotation, float), check_order(order)).apply(np.asarray(vis, float))


def seen_side_prt(front, back, axes, winding_normals, seen_front):
    """Two-sided PRT at a pixel's triangle corners, the side the pixel is seen from (as the shader picks it).

    ``front``/``back (M, 3, K)``: the two hemisphere sets of the three corners of each pixel's triangle,
    around the corners' bake ``axes (M, 3, 3)``; ``winding_normals (M, 3)``: the triangle's winding normal
    in the same space; ``seen_front (M,) bool``: the camera is on the winding normal's side. A corner uses
    its front set when its axis and the side seen agree (``sign(a . n_w)`` equals the side), else its back.
    Returns ``(M, 3, K)`` (interpolate with the barycentrics).
    """
    agree = np.einsum("mcj,mj->mc", np.asarray(axes, float), np.asarray(winding_normals, float)) >= 0.0
    use_front = agree == np.asarray(seen_front, bool)[:, None]
    return np.where(use_front[..., None], np.asarray(front, float), np.asarray(back, float))


def static_visibility(n, order, prt=None, volume=None):
    """``V_s (n, K)``: ``prt``, ``volume``, their triple product when both are given, or 1 (unshadowed)."""
    k = sh_count(check_order(order))
    parts = []
    for name, v in (("PRT", prt), ("volume", volume)):
        if v is None:
            continue
        v = np.asarray(v, float)
        if v.ndim != 2 or v.shape[0] != n or v.shape[1] < k:
            raise ShlightError("%s visibility has shape %s, expected (%d, >=%d)" % (name, v.shape, n, k))
        parts.append(v[:, :k])
    if not parts:
        out = np.zeros((n, k))
        out[:, 0] = SQRT_4PI
        return out
    return parts[0] if len(parts) == 1 else triple(parts[0], parts[1])


def cap_overlap(d, a1, a2):
    """Solid angle (sr) of the intersection of two spherical caps of half-angles ``a1``, ``a2`` whose centres
    are ``d`` rad apart; arrays broadcast. Exact, in a form that stays accurate in float32 for small caps:
    the two sectors ``2 t_i (1 - cos a_i)`` minus twice the spherical excess E of the triangle (centre 1,
    centre 2, a rim crossing) with sides (d, a1, a2), E from L'Huilier's theorem (the textbook form
    ``2 (pi - t0 - t1 cos a1 - t2 cos a2)`` cancels catastrophically for small caps)."""
    d, a1, a2 = np.broadcast_arrays(np.asarray(d, float), np.asarray(a1, float), np.asarray(a2, float))
    small = np.minimum(a1, a2)
    out = np.where(d <= np.abs(a1 - a2), 2.0 * pi * (1.0 - np.cos(small)), 0.0)
    part = (d < a1 + a2) & (d > np.abs(a1 - a2))
    if np.any(part):
        dd, b1, b2 = d[part], a1[part], a2[part]
        cd, c1, c2, s1, s2, sd = np.cos(dd), np.cos(b1), np.cos(b2), np.sin(b1), np.sin(b2), np.sin(dd)
        t1 = np.arccos(np.clip((c2 - cd * c1) / np.maximum(sd * s1, 1e-30), -1, 1))
        t2 = np.arccos(np.clip((c1 - cd * c2) / np.maximum(sd * s2, 1e-30), -1, 1))
        s = 0.5 * (dd + b1 + b2)
        q = np.tan(0.5 * s) * np.tan(0.5 * (s - dd)) * np.tan(0.5 * (s - b1)) * np.tan(0.5 * (s - b2))
        excess = 4.0 * np.arctan(np.sqrt(np.maximum(q, 0.0)))
        out[part] = np.maximum(4.0 * t1 * np.sin(0.5 * b1) ** 2 + 4.0 * t2 * np.sin(0.5 * b2) ** 2
                               - 2.0 * excess, 0.0)
    return out


def light_unblocked(light_dirs, light_alpha, sphere_dirs, sphere_alpha, opacity, use):
    """Unblocked fraction ``(N,)`` of a light cap (dirs (N, 3), half-angles (N,)) by sphere caps (N, S, 3),
    (N, S), opacities (S,), ``use`` (N, S): ``prod_j (1 - o_j overlap_j / |cap|)``."""
    cosd = np.clip(np.einsum("nk,nsk->ns", light_dirs, sphere_dirs), -1.0, 1.0)
    la = np.asarray(light_alpha, float)[:, None]
    frac = cap_overlap(np.arccos(cosd), la, sphere_alpha) / (4.0 * pi * np.sin(0.5 * la) ** 2)
    return np.prod(np.where(use, 1.0 - np.asarray(opacity)[None] * np.clip(frac, 0.0, 1.0), 1.0), axis=1)


def _zonal_scale(order):
    band = band_of_index(order)
    return band, np.sqrt(4.0 * pi / (2 * band + 1))


def blocker_log_sum(points, normals, receivers, spheres, order, table=None):
    """Summed rotated log-SH of the spheres seen from each point: ``(N, K)``.

    ``receivers`` (N,) names of the receiving objects (their own spheres are skipped) or None.
    ``table`` defaults to ``sh.tables.blocker_log_table(order)`` (``lookup(alpha, opacity) -> (..., order)``).
    """
    order = check_order(order)
    pts = np.asarray(points, float).reshape(-1, 3)
    out = np.zeros((pts.shape[0], sh_count(order)))
    if len(spheres) == 0 or pts.shape[0] == 0:
        return out
    if table is None:
        from ..sh.tables import blocker_log_table
        table = blocker_log_table(order)
    alpha, dirs, use = clip_spheres(pts, normals, spheres.centers, spheres.radii)
    if receivers is not None:
        own = np.asarray(receivers, dtype=object)[:, None] == spheres.source[None, :]
        use &= ~own
    band, scale = _zonal_scale(order)
    opacity = np.broadcast_to(spheres.opacity[None], alpha.shape)
    idx = np.nonzero(use)
    if idx[0].size == 0:
        return out
    z = np.asarray(table.lookup(alpha[idx], opacity[idx]), dtype=np.float64).reshape(-1, order)
    f = eval_basis(dirs[idx], order) * scale[None] * z[:, band]
    np.add.at(out, idx[0], f)
    return out


def _rows(fn, *arrays):
    """Apply an SH-engine function row by row if it does not broadcast over a leading axis."""
    try:
        res = np.asarray(fn(*arrays), dtype=np.float64)
        if res.shape == arrays[0].shape:
            return res
    except (ValueError, IndexError, TypeError):
        pass
    return np.stack([np.asarray(fn(*(a[i] for a in arrays)), dtype=np.float64)
                     for i in range(arrays[0].shape[0])])


def exponentiate(f, method):
    """``exp*`` of log vectors ``f`` (N, K) by ``method`` 'HDE' or 'OL' (sh.logexp)."""
    from ..sh import logexp
    f = np.asarray(f, dtype=np.float64)
    if method == "HDE":
        return _rows(logexp.exp_hde, f)
    if method == "OL":
        return _rows(logexp.exp_ol, f)
    raise ShlightError("unknown exponentiation method %r (HDE or OL)" % (method,))


def triple(f, g):
    """Row-wise SH triple product truncated to the same order: ``(N, K)``."""
    from ..sh.products import triple_product
    return _rows(triple_product, np.asarray(f, float), np.asarray(g, float))


def cosine_lobes(normals, order):
    """Clamped-cosine lobes ``max(0, n.w)`` rotated to ``normals`` (N, 3): ``(N, K)``."""
    from ..sh.zonal import clamped_cosine_zonal
    band, scale = _zonal_scale(order)
    z = np.asarray(clamped_cosine_zonal(order), dtype=np.float64).reshape(order)
    return eval_basis(np.asarray(normals, float).reshape(-1, 3), order) * (scale * z[band])[None]


def lit_lobes(normals, lighting_sh, order):
    """``H(n) * L`` per channel: normals (N, 3), lighting (N, K, 3) or (K, 3) -> ``(N, K, 3)``."""
    h = cosine_lobes(normals, order)
    lsh = np.asarray(lighting_sh, float)
    if lsh.ndim == 2:
        lsh = np.broadcast_to(lsh[None], (h.shape[0],) + lsh.shape)
    return np.stack([triple(h, lsh[:, :, c]) for c in range(3)], axis=-1)


def static_cap_fraction(vis_static, directions, alpha, order):
    """Static-visible fraction (N,) or (N, M) of distant caps from order-n static visibility ``(N, K)``:
    ``clamp(0.5 + k (V_s(d) - 0.5), 0, 1)``, V_s(d) the SH value at the cap centres ``directions`` (3,)
    or (M, 3), k = ``lighting.sharpen_gain(alpha, order)`` (true visibility is binary; the gain matches
    the order-n edge slope to the cap's, so a wall's shadow edge gets the cap's penumbra width)."""
    d = np.asarray(directions, float)
    y = eval_basis(d.reshape(-1, 3), order)
    v = np.asarray(vis_static, float) @ y.T
    k = np.broadcast_to(sharpen_gain(alpha, order), (y.shape[0],))
    v = np.clip(0.5 + k[None] * (v - 0.5), 0.0, 1.0)
    return v[:, 0] if d.ndim == 1 else v


def distant_caps_light(normals, vis_static, caps, order, clipped=None):
    """Irradiance-weighted radiance ``(N, 3)`` = sum over caps (dir (3,), half-angle, radiance (3,)) of
    ``radiance * E * s_b * s_s``: E exact horizon-clipped cap irradiance, s_b the sphere-free fraction
    (``clipped`` = (dirs, alpha, opacity, use) of :func:`clip_spheres`, or None), s_s
    :func:`static_cap_fraction`."""
    nrm = np.asarray(normals, float)
    out = np.zeros((nrm.shape[0], 3))
    for d, a, radiance in caps:
        e = cap_irradiance(nrm @ d, a) * static_cap_fraction(vis_static, d, a, order)
        if clipped is not None:
            e = e * light_unblocked(np.broadcast_to(d, nrm.shape), np.full(nrm.shape[0], a), *clipped)
        out += e[:, None] * np.asarray(radiance, float)[None]
    return out


def world_cells_light(normals, vis_static, vis_total, cells, order, chunk=1024):
    """The world as cells: ``(N, 3)`` = c(n) sum_j L_j w_j max(0, n.w_j) static_cap_fraction(V_s, w_j) x the
    blocker ratio clamp(<V_total, T(n)> / <V_s, T(n)>, 0, 1), ``T(n) = sum_j L_j w_j max(0, n.w_j) Y(w_j)``
    (order n); vis_total = V_s * V_b or None (no blockers). Cell half-angle from its solid angle.
    ``c(n) = pi / sum_j w_j max(0, n.w_j)`` corrects the cells' quadrature of the cosine to the exact pi
    (128 Fibonacci cells alone are off by up to 0.6%), so a uniform unshadowed world is exact."""
    nrm = np.asarray(normals, float)
    dirs, solid, rad = (np.asarray(cells.dirs, float), np.asarray(cells.solid, float),
                        np.asarray(cells.radiance, float))
    if not (np.all(np.isfinite(dirs)) and np.all(np.isfinite(solid)) and np.all(np.isfinite(rad))):
        raise ShlightError("world cells contain NaN or infinite values")
    alpha = np.arccos(np.clip(1.0 - solid / (2 * pi), -1.0, 1.0))
    y = eval_basis(dirs, order)
    k = sharpen_gain(alpha, order)
    out = np.zeros((nrm.shape[0], 3))
    for s in range(0, nrm.shape[0], chunk):
        cw = np.maximum(nrm[s:s + chunk] @ dirs.T, 0.0) * solid[None]           # (n, M)
        v = np.clip(0.5 + k[None] * (vis_static[s:s + chunk] @ y.T - 0.5), 0.0, 1.0)
        col = (v * cw) @ rad * (pi / np.maximum(cw.sum(axis=1), 1e-12))[:, None]
        if vis_total is not None:
            t = np.einsum("nm,mk,mc->nkc", cw, y, rad)
            num = np.einsum("nk,nkc->nc", vis_total[s:s + chunk], t)
            den = np.einsum("nk,nkc->nc", vis_static[s:s + chunk], t)
            ok = np.abs(den) > 1e-12
            col = col * np.where(ok, np.clip(num / np.where(ok, den, 1.0), 0.0, 1.0), 1.0)
        out[s:s + chunk] = col
    return out


def shade(points, normals, albedo, lighting, order=4, vis_static=None, receivers=None, spheres=None,
          exp_method="HDE", display_mode="SHADED", table=None, vis_volume=None, extra_log=None, strength=1.0):
    """The whole per-pixel shading (see the module docstring). Returns ``(N, 3)`` linear RGB.

    points/normals (N, 3) world; albedo (N, 3) or (3,); lighting: a ``lighting.Lighting`` or an SH
    array (K, 3) / (N, K, 3) at ``order``; vis_static (N, K) world-space PRT or None; vis_volume (N, K)
    the probe-volume sample at the points (``bake.probe_volume.sample_volumes``) or None; V_s is their
    product (:func:`static_visibility`); spheres: ``SphereSet`` or None; extra_log (K,) or (N, K): log-SH
    added to the spheres' sum before the exponentiation (far spheres folded once for a group of pixels,
    the tile cull's fold; they occlude the SH and world-cell light only, not the caps);
    strength in [0, 1]: the result mixed towards the unshadowed one (no visibility, no spheres), 1 = as is.
    """
    if strength < 1.0:
        open_ = shade(points, normals, albedo, lighting, order, display_mode=display_mode)
        shadowed = shade(points, normals, albedo, lighting, order, vis_static, receivers, spheres, exp_method,
                         display_mode, table, vis_volume, extra_log)
        return open_ + max(float(strength), 0.0) * (shadowed - open_)
    order = check_order(order, 2, 4)
    pts = np.asarray(points, float).reshape(-1, 3)
    nrm = np.asarray(normals, float).reshape(-1, 3)
    if not (np.all(np.isfinite(pts)) and np.all(np.isfinite(nrm))):
        raise ShlightError("shading points or normals contain NaN or infinite values")
    k = sh_count(order)
    n = pts.shape[0]
    nrm = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    vs = static_visibility(n, order, vis_static, vis_volume)
    spheres = SphereSet.empty() if spheres is None else spheres
    clipped = None
    vb = None
    extra = None if extra_log is None else np.broadcast_to(np.asarray(extra_log, float), (n, k))
    if extra is not None and not np.any(extra):
        extra = None
    if len(spheres) or extra is not None:
        f = blocker_log_sum(pts, nrm, receivers, spheres, order, table)
        vb = exponentiate(f if extra is None else f + extra, exp_method)
        vis = triple(vs, vb)
    else:
        vis = vs
    if len(spheres):
        s_alpha, s_dirs, s_use = clip_spheres(pts, nrm, spheres.centers, spheres.radii)
        if receivers is not None:
            s_use &= ~(np.asarray(receivers, dtype=object)[:, None] == spheres.source[None, :])
        clipped = (s_dirs, s_alpha, spheres.opacity, s_use)
    if display_mode == "VISIBILITY":
        v = np.sum(vis * cosine_lobes(nrm, order), axis=1) / pi
        return np.repeat(v[:, None], 3, axis=1)
    caps = []
    is_lighting = isinstance(lighting, Lighting)
    if is_lighting:
        lsh = np.asarray(lighting.distant, float)[:k]
        caps = local_light_caps(pts, lighting.points, lighting.areas)
    else:
        lsh = np.asarray(lighting, float)[..., :k, :]
    irr = np.einsum("nk,nkc->nc", vis, lit_lobes(nrm, lsh, order))
    for dirs, alpha, radiance in caps:
        e = cap_irradiance(np.sum(nrm * dirs, axis=1), alpha)
        if clipped is not None:
            e = e * light_unblocked(dirs, alpha, *clipped)
        irr = irr + radiance * e[:, None]
    if is_lighting and lighting.suns:
        irr = irr + distant_caps_light(nrm, vs, sun_caps(lighting.suns), order, clipped)
    if is_lighting and lighting.world_cells is not None:
        irr = irr + world_cells_light(nrm, vs, vis if vb is not None else None, lighting.world_cells, order)
    return np.broadcast_to(np.asarray(albedo, float), (n, 3)) / pi * irr
