"""Error budget of the SH shading against Cycles on the walker in the room (issue 7), and candidate fixes.

Same comparison as ``bench_shading.py`` / ``test_shading_demo_cycles.py`` (demo scene, order 4, 160x90,
Cycles 256 samples, direct light only, white diffuse 0.8, 24 fitted spheres as hidden meshes in Cycles,
walker pixels excluded, metric = mean |ours - Cycles| / mean Cycles pixel over the pixels both cover), but
*our* side is the numpy CPU reference (``shading/reference.py``, checked against the GPU render here:
``gpu_vs_cpu``), evaluated per pixel at Embree camera hits so that each ingredient can be swapped:

* **split by light**: world / sun / lamp rendered alone in both renderers (the shading is linear in the
  light, so ours is shaded per component); **split by region**: floor, walls; **static only**: spheres off
  in both renderers.
* **truncation floor**: the PRT interpolated per vertex vs the static visibility ray traced per pixel
  (``EXACT_RAYS`` Fibonacci directions, the room as caster) and projected to order 4 there.
* **candidates** (all inside the model: SH visibility, no cosine or light baked in):
  ``sun_cap`` = suns lit like the local lights: exact horizon-clipped cap irradiance x the sphere-free
  fraction of the sun's cap (exact cap-cap overlaps) x the static-visible fraction ``<V_s, cap>/<1, cap>``;
  ``_point`` = the static fraction is V_s at the cap centre; ``_edge`` = sharpened by
  ``lighting.sharpen_gain`` (slope match of the order-4 step edge to the cap's); ``world_tn`` = the world as
  T(n), the order-4 projection of L x exact cosine; ``world_sharp<M>`` = the world as M Fibonacci cells lit
  like sharpened caps (blockers by the ratio <V_s V_b, T>/<V_s, T>); ``implemented_cap_model_128_cells`` =
  the same through ``reference.shade`` + ``lighting.cap_model_lighting``; ``hanning``/``lanczos`` = SH window
  on the distant lighting; ``world_sun_cap`` = the courtyard's brightest pixels taken out as one more cap.
* oracles (static only, spheres off in both): quadrature with each factor exact or order 4, the sun's static
  fraction ray traced in its cap.
* the floor + ball scene (12 spheres, no PRT) with the same candidates.

Prints ONE JSON object as the last line of stdout. ``SHL_BUDGET_CACHE=<dir>`` keeps the Cycles renders
between runs (development only).
"""
import json
import math
import os
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "blender_tests")]

import bpy  # noqa: E402
import numpy as np  # noqa: E402

bpy.ops.wm.read_factory_settings(use_empty=True)
import shlight_addon  # noqa: E402

shlight_addon.register()
import test_shading_cycles as fb  # noqa: E402
import test_shading_demo_cycles as demo  # noqa: E402
from test_shading_gpu import camera_hits  # noqa: E402
from shlight_addon.bake.probe_volume import sample_volumes  # noqa: E402
from shlight_addon.bake.ray_engine import RayScene  # noqa: E402
from shlight_addon.blender import draw, lighting_arrays, offscreen, prt_storage, volume_storage  # noqa: E402
from shlight_addon.sh.basis import SQRT_4PI, eval_basis, band_of_index  # noqa: E402
from shlight_addon.sh.sampling import fibonacci_sphere  # noqa: E402
from shlight_addon.sh.zonal import cap_zonal, rotate_zonal  # noqa: E402
from shlight_addon.shading import lighting as shl  # noqa: E402
from shlight_addon.shading import reference as ref  # noqa: E402

ORDER = 4
SIZE = (160, 90)
SAMPLES = int(os.environ.get("SHL_BUDGET_SAMPLES", "256"))
EXACT_RAYS = 2048
CACHE = os.environ.get("SHL_BUDGET_CACHE")
# slope matching: the order-4 projection of a half-space step rises 1.406 per radian at its edge, the
# free fraction of a cap of half-angle a crossing a straight edge 2 / (pi a): k = 2 / (pi a 1.406)
EDGE_K = 2.0 / (np.pi * 1.4058)


def log(*a):
    print(*a, file=sys.stderr, flush=True)


def cycles(scene, tag, tmp, seed=0, samples=SAMPLES):
    """Cycles render (H, W, 4), cached under SHL_BUDGET_CACHE when set."""
    if CACHE:
        os.makedirs(CACHE, exist_ok=True)
        f = os.path.join(CACHE, "%s_s%d_%d.npy" % (tag, seed, samples))
        if os.path.exists(f):
            return np.load(f)
    t = time.perf_counter()
    img = fb.render_cycles(scene, os.path.join(tmp, tag + ".exr"), samples=samples, seed=seed)
    log("cycles %s seed %d: %.1f s" % (tag, seed, time.perf_counter() - t))
    if CACHE:
        np.save(f, img)
    return img


# ---------------------------------------------------------------------------------------------- SH helpers
def window(order, kind):
    """Per-band window (order,): Hanning (1 + cos(pi l / w)) / 2 or Lanczos sinc(l / w), w = order."""
    band = np.arange(order, dtype=float)
    x = band / order
    if kind == "hanning":
        return 0.5 * (1.0 + np.cos(np.pi * x))
    if kind == "lanczos":
        return np.where(band == 0, 1.0, np.sinc(x))
    raise ValueError(kind)


def apply_window(sh, order, kind):
    return sh * window(order, kind)[band_of_index(order)][:, None]


class Pixels:
    """Per-pixel shading inputs at the camera hits of a scene."""

    def __init__(self, scene, objs, receivers_names, prt_objs=(), volume=False):
        dg = bpy.context.evaluated_depsgraph_get()
        w, h = SIZE if scene.render.resolution_x == SIZE[0] else (scene.render.resolution_x,
                                                                   scene.render.resolution_y)
        self.w, self.h = w, h
        self.view, self.proj = offscreen.camera_matrices(scene, dg, w, h)
        hits = camera_hits(objs, self.view, self.proj, w, h)
        self.hits = hits
        self.pix, self.pts, self.nrm, self.own = hits["pix"], hits["pts"], hits["nrm"], hits["own"]
        self.nrm = self.nrm / np.linalg.norm(self.nrm, axis=1, keepdims=True)
        n = len(self.pts)
        k = ORDER * ORDER
        vs = np.zeros((n, k))
        vs[:, 0] = SQRT_4PI
        for oi, ob in enumerate(objs):
            if ob in prt_objs:
                vis = prt_storage.read_visibility(ob.data)
                m = self.own == oi
                corner = vis[:, :k][hits["tris"][oi]][hits["local"][m]]
                vs[m] = np.einsum("nc,nck->nk", hits["bary"][m], corner)
        self.vs_prt = vs
        self.vol = None
        if volume:
            grids = volume_storage.scene_grids(scene, ORDER)
            vv, inside = sample_volumes(grids, self.pts, ORDER)
            dyn = np.array([ob not in prt_objs for ob in objs])[self.own] & inside
            self.vol = np.where(dyn[:, None], vv[:, :k], 0.0)
            self.vol[~dyn, 0] = SQRT_4PI
        self.names = np.array(receivers_names, dtype=object)[self.own]
        self.spheres = draw.scene_spheres(scene)

    def image(self, col):
        out = np.zeros((self.h * self.w, 3))
        out[self.pix] = col
        return out.reshape(self.h, self.w, 3)

    def exact_static(self, casters, rays=EXACT_RAYS):
        """Static visibility ray traced per pixel against ``casters`` (list of (V, T) world arrays),
        projected to order 4 (``rays`` Fibonacci directions, weights 4 pi / rays)."""
        v = np.concatenate([c[0] for c in casters])
        off = np.cumsum([0] + [len(c[0]) for c in casters])
        t = np.concatenate([c[1] + o for c, o in zip(casters, off)])
        rs = RayScene(v, t)
        d = fibonacci_sphere(rays)
        y = eval_basis(d, ORDER) * (4 * np.pi / rays)
        eps = max(rs.ray_epsilon(), 1e-4)
        out = np.zeros((len(self.pts), ORDER * ORDER))
        self.free = np.zeros((len(self.pts), rays), bool)
        self.free_dirs = d
        chunk = 512
        for s in range(0, len(self.pts), chunk):
            p = self.pts[s:s + chunk] + eps * self.nrm[s:s + chunk]
            o = np.repeat(p, rays, axis=0)
            dd = np.tile(d, (len(p), 1))
            free = ~rs.occluded(o, dd).reshape(len(p), rays)
            self.free[s:s + chunk] = free
            out[s:s + chunk] = free.astype(float) @ y
        return out

    def quadrature(self, vis_exact, v4, radiance_dirs, l4):
        """Oracle integrals 0.8/pi sum_j w V L max(0, n.w) over the Fibonacci directions of exact_static,
        with each factor exact or order 4: dict 'VL' (both exact), 'V4L', 'VL4', 'V4L4' -> (N, 3).
        vis_exact (N, R) bool, v4 (N, K), radiance_dirs (R, 3) exact radiance, l4 (K, 3)."""
        d = self.free_dirs
        y = eval_basis(d, ORDER)
        w = 4 * np.pi / len(d)
        cosw = np.maximum(self.nrm @ d.T, 0.0) * w                      # (N, R)
        l4d = y @ l4                                                     # (R, 3)
        v4d = v4 @ y.T                                                   # (N, R)
        ve = vis_exact.astype(float)
        out = {}
        for key, vv, ll in (("VL", ve, radiance_dirs), ("V4L", v4d, radiance_dirs), ("VL4", ve, l4d),
                            ("V4L4", v4d, l4d)):
            out[key] = 0.8 / np.pi * ((vv * cosw) @ ll)
        return out

    def exact_cap_fraction(self, casters, direction, half_angle, rays=96):
        """Cosine-weighted unoccluded fraction (N,) of a cap (direction, half-angle) against ``casters``,
        ray traced (stratified Fibonacci points on the cap): the oracle for a sun's static term."""
        v = np.concatenate([c[0] for c in casters])
        off = np.cumsum([0] + [len(c[0]) for c in casters])
        t = np.concatenate([c[1] + o for c, o in zip(casters, off)])
        rs = RayScene(v, t)
        i = np.arange(rays) + 0.5
        z = 1 - i / rays * (1 - math.cos(half_angle))
        ph = i * math.pi * (3 - math.sqrt(5))
        loc = np.stack([np.sqrt(1 - z * z) * np.cos(ph), np.sqrt(1 - z * z) * np.sin(ph), z], 1)
        from shlight_addon.sh.sampling import frame_from_normal
        d = loc @ frame_from_normal(np.asarray(direction, float))[0].T
        eps = max(rs.ray_epsilon(), 1e-4)
        o = np.repeat(self.pts + eps * self.nrm, rays, axis=0)
        dd = np.tile(d, (len(self.pts), 1))
        free = ~rs.occluded(o, dd).reshape(len(self.pts), rays)
        cw = np.maximum(self.nrm @ d.T, 0.0)
        return np.where(cw.sum(1) > 0, (free * cw).sum(1) / np.maximum(cw.sum(1), 1e-12), 1.0)


# ------------------------------------------------------------------------------------------- the shading
def shade(px, lighting_parts, vs, spheres=True, sun_mode="sh", win=None, vs_for_sun=None, extra_caps=(),
          static_mode="dot", sun_static=None, world_mode="sh", sharpen=None, env=None):
    """Our shading at the hits: dict component -> (N, 3). lighting_parts: dict with 'world' (K, 3) SH,
    'suns' (list of SunLight), 'points' (list of PointLight).

    sun_mode 'sh': suns in the distant SH (as shipped); 'cap': each sun as a cap (exact irradiance x
    sphere-free fraction x static-visible fraction from ``vs_for_sun`` (default ``vs``) by an SH dot).
    extra_caps: more distant caps [(direction (3,), half-angle, radiance (3,))] lit like 'cap' suns.
    static_mode: 'dot' = <V_s, cap>/<1, cap>; 'point' = V_s evaluated at the cap centre; both clamped to
    [0, 1]. sun_static: list of (N,) static fractions per cap overriding both (the ray-traced oracle).
    sharpen: k, the static fraction remapped to clamp(0.5 + k (f - 0.5), 0, 1) (true V_s is binary).
    world_mode 'tn': the world as T(n) = order-4 projection of L(w) max(0, n.w) with the full-resolution
    image ``env`` = (dirs (R, 3), solid angles (R,), radiance (R, 3)) and the exact cosine, colour =
    albedo/pi <V_s * V_b, T(n)> (no truncation of L or of the cosine; only the visibility is order 4).
    """
    sph = px.spheres if spheres else None
    names = px.names
    out = {}
    albedo = np.full(3, 0.8)
    world = lighting_parts["world"]
    suns = lighting_parts["suns"]
    if win:
        world = apply_window(world, ORDER, win)
    vsum = ref.static_visibility(len(px.pts), ORDER, vs, px.vol)
    if world_mode == "sharp":
        # the world as M small caps (env = (dirs, solid angles, radiance)): sum_j L_j w_j max(0, n.w_j)
        # x sharpen(V_s(w_j)) with k from the cell's half-angle; spheres by the ratio <V_s V_b, T>/<V_s, T>
        dirs_j, sa_j, rad_j = env
        a_cell = np.arccos(1 - sa_j.mean() / (2 * np.pi))
        kk = max(1.0, EDGE_K / a_cell) if sharpen in (None, "edge") else sharpen
        cw = np.maximum(px.nrm @ dirs_j.T, 0.0) * sa_j[None]
        vj = np.clip(0.5 + kk * (vsum @ eval_basis(dirs_j, ORDER).T - 0.5), 0.0, 1.0)
        out["world"] = 0.8 / np.pi * ((vj * cw) @ rad_j)
        if sph is not None and len(sph):
            t = cosine_weighted_light(px.nrm, dirs_j, sa_j, rad_j)
            vb = ref.exponentiate(ref.blocker_log_sum(px.pts, px.nrm, names, sph, ORDER), "HDE")
            num = np.einsum("nk,nkc->nc", ref.triple(vsum, vb), t)
            den = np.einsum("nk,nkc->nc", vsum, t)
            out["world"] *= np.clip(num / np.where(np.abs(den) > 1e-9, den, 1e-9), 0.0, 1.0)
    elif world_mode == "tn":
        vis = vsum
        if sph is not None and len(sph):
            vis = ref.triple(vsum, ref.exponentiate(ref.blocker_log_sum(px.pts, px.nrm, names, sph, ORDER), "HDE"))
        out["world"] = 0.8 / np.pi * np.einsum("nk,nkc->nc", vis, cosine_weighted_light(px.nrm, *env))
    else:
        out["world"] = ref.shade(px.pts, px.nrm, albedo, world, ORDER, vs, names, sph, vis_volume=px.vol)
    if sun_mode == "sh":
        sun = shl.distant_lighting(ORDER, None, suns)
        if win:
            sun = apply_window(sun, ORDER, win)
        out["sun"] = ref.shade(px.pts, px.nrm, albedo, sun, ORDER, vs, names, sph, vis_volume=px.vol)
        caps = list(extra_caps)
    else:
        caps = [(s.direction / np.linalg.norm(s.direction), max(0.5 * s.angle, shl.MIN_CAP_ANGLE),
                 np.asarray(s.irradiance, float) / (np.pi * np.sin(max(0.5 * s.angle, shl.MIN_CAP_ANGLE)) ** 2))
                for s in suns] + list(extra_caps)
        out["sun"] = np.zeros((len(px.pts), 3))
    vsun = vsum if vs_for_sun is None else vs_for_sun
    for i, (d, a, rad) in enumerate(caps):
        e = shl.cap_irradiance(px.nrm @ d, a)
        dirs = np.broadcast_to(d, px.pts.shape)
        capsh = rotate_zonal(cap_zonal(a, ORDER), d[None])[0]
        if sun_static is not None:
            static = sun_static[i]
        elif static_mode == "point":
            static = np.clip(vsun @ eval_basis(d[None], ORDER)[0], 0.0, 1.0)
        else:
            static = np.clip((vsun @ capsh) / (2 * np.pi * (1 - np.cos(a))), 0.0, 1.0)
        if sharpen == "edge":
            static = np.clip(0.5 + max(1.0, EDGE_K / a) * (static - 0.5), 0.0, 1.0)
        elif sharpen and world_mode != "sharp":
            static = np.clip(0.5 + sharpen * (static - 0.5), 0.0, 1.0)
        if sph is not None and len(sph):
            s_alpha, s_dirs, s_use = ref.clip_spheres(px.pts, px.nrm, sph.centers, sph.radii)
            s_use &= ~(names[:, None] == sph.source[None, :])
            e = e * ref.light_unblocked(dirs, np.full(len(px.pts), a), s_dirs, s_alpha, sph.opacity, s_use)
        col = 0.8 / np.pi * (e * static)[:, None] * rad[None]
        key = "sun" if i < len(caps) - len(extra_caps) else "world"
        out[key] = out[key] + col
    lamp = shl.Lighting(ORDER, np.zeros((ORDER * ORDER, 3)), lighting_parts["points"], [])
    out["lamp"] = ref.shade(px.pts, px.nrm, albedo, lamp, ORDER, vs, names, sph, vis_volume=px.vol)
    out["all"] = out["world"] + out["sun"] + out["lamp"]
    return out


def cosine_weighted_light(normals, dirs, solid, radiance, chunk=512):
    """T(n) (N, K, 3): order-4 SH projection of L(w) max(0, n.w) by quadrature over the environment pixels
    (dirs (R, 3), solid angles (R,), radiance (R, 3))."""
    y = eval_basis(dirs, ORDER) * solid[:, None]                          # (R, K)
    ly = y[:, :, None] * radiance[:, None, :]                             # (R, K, 3)
    out = np.zeros((len(normals), ORDER * ORDER, 3))
    for s in range(0, len(normals), chunk):
        c = np.maximum(normals[s:s + chunk] @ dirs.T, 0.0)                # (n, R)
        out[s:s + chunk] = (c @ ly.reshape(len(dirs), -1)).reshape(-1, ORDER * ORDER, 3)
    return out


def env_pixels(scene, rows=64):
    """The world image box-filtered to ``rows`` rows as (dirs (R, 3), solid angles (R,), radiance (R, 3))."""
    from shlight_addon.sh.projection import equirect_directions, equirect_solid_angles
    env = next(n for n in scene.world.node_tree.nodes if n.type == "TEX_ENVIRONMENT")
    bg = next(n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND")
    img = lighting_arrays.image_pixels(env.image)[..., :3].astype(np.float64)
    f = max(1, img.shape[0] // rows)
    h, w = img.shape[0] // f * f, img.shape[1] // f * f
    img = img[:h, :w].reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))
    hh, ww = img.shape[:2]
    sa = np.repeat(equirect_solid_angles(hh, ww)[:, None], ww, axis=1)
    return (equirect_directions(hh, ww).reshape(-1, 3), sa.reshape(-1),
            img.reshape(-1, 3) * bg.inputs["Strength"].default_value)


def mae(px, col, cyc, mask=None):
    """MAE / mean Cycles pixel over hit pixels covered by Cycles (and ``mask`` (N,) when given)."""
    c = cyc.reshape(-1, 4)[px.pix]
    m = c[:, 3] > 0.999
    if mask is not None:
        m &= mask
    mean = c[m, :3].mean()
    return float(np.abs(col[m] - c[m, :3]).mean() / mean)


def abs_err_share(px, col, cyc, mask, total_mask):
    """Sum |err| over ``mask`` / (mean Cycles pixel x count) over ``total_mask``: the region's share of the MAE."""
    c = cyc.reshape(-1, 4)[px.pix]
    cov = c[:, 3] > 0.999
    mt = cov & total_mask
    mean = c[mt, :3].mean()
    return float(np.abs(col[cov & mask] - c[cov & mask, :3]).sum() / 3 / (mean * mt.sum()))


def noise(a, b, px, mask):
    ca, cb = a.reshape(-1, 4)[px.pix], b.reshape(-1, 4)[px.pix]
    m = (ca[:, 3] > 0.999) & (cb[:, 3] > 0.999) & mask
    return float(np.abs(ca[m, :3] - cb[m, :3]).mean() / (0.5 * (ca[m, :3] + cb[m, :3]).mean()))


def light_parts(scene, dg):
    world = lighting_arrays.world_sh(scene.world, ORDER)
    lit = lighting_arrays.scene_lighting(scene, dg, ORDER).lighting
    suns = []
    for inst in dg.object_instances:
        ob = inst.object
        if ob.type == "LIGHT" and ob.data.type == "SUN":
            m = np.array(inst.matrix_world)
            suns.append(shl.SunLight(m[:3, 2] / np.linalg.norm(m[:3, 2]), float(ob.data.angle),
                                     np.array(ob.data.color[:3]) * ob.data.energy))
    return {"world": world, "suns": suns, "points": lit.points}


def world_sun_split(scene, thresh_rel):
    """The courtyard's own sun: its pixels above ``thresh_rel`` x max luminance, as (world SH without them,
    cap (direction, half-angle, radiance) of the same total power-weighted direction and solid angle)."""
    from shlight_addon.sh.projection import equirect_directions, equirect_solid_angles
    env = next(n for n in scene.world.node_tree.nodes if n.type == "TEX_ENVIRONMENT")
    bg = next(n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND")
    img = lighting_arrays.image_pixels(env.image)[..., :3].astype(np.float64) * bg.inputs["Strength"].default_value
    lum = img @ np.array([0.2126, 0.7152, 0.0722])
    hot = lum > thresh_rel * lum.max()
    dirs = equirect_directions(*img.shape[:2]).reshape(img.shape[0], img.shape[1], 3)
    sa = equirect_solid_angles(*img.shape[:2])
    sa = np.broadcast_to(sa if sa.ndim == 2 else sa[:, None], lum.shape)
    # cap: radiance-weighted mean direction; solid angle of the hot pixels; radiance = power / solid angle
    wgt = (lum * sa)[hot]
    d = (dirs[hot] * wgt[:, None]).sum(0)
    d /= np.linalg.norm(d)
    omega = sa[hot].sum()
    power = (img[hot] * sa[hot][:, None]).sum(0)
    alpha = math.acos(max(-1.0, 1.0 - omega / (2 * np.pi)))
    rest = img.copy()
    rest[hot] = 0.0
    world_rest = shl.project_blender_equirect(rest, ORDER)
    return world_rest, (d, alpha, power / omega), {"pixels": int(hot.sum()), "half_angle_deg": math.degrees(alpha),
                                                   "share_of_world_power": float((img[hot] * sa[hot][:, None]).sum()
                                                                                 / (img * sa[..., None]).sum())}


def r4(d):
    return {k: (r4(v) if isinstance(v, dict) else round(v, 4) if isinstance(v, float) else v) for k, v in d.items()}


def demo_budget(tmp):
    t0 = time.perf_counter()
    info = demo.prepare_demo()
    meshes = demo.setup_comparison(info, *SIZE)
    log("demo prepared in %.1f s" % (time.perf_counter() - t0))
    scene = bpy.context.scene
    dg = bpy.context.evaluated_depsgraph_get()
    room, walker = bpy.data.objects[info["room"]], bpy.data.objects[info["walker"]]
    sun_ob, lamp_ob = bpy.data.objects[info["sun"]], bpy.data.objects[info["lamp"]]
    bg = next(n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND")
    strength = bg.inputs["Strength"].default_value

    def toggle(world=True, sun=True, lamp=True, spheres=True):
        bg.inputs["Strength"].default_value = strength if world else 0.0
        sun_ob.hide_render, lamp_ob.hide_render = not sun, not lamp
        for m in meshes:
            m.visible_shadow = spheres

    cyc = {"all": cycles(scene, "demo_all", tmp), "all_seed1": cycles(scene, "demo_all", tmp, seed=1)}
    for part in ("world", "sun", "lamp"):
        toggle(**{k: k == part for k in ("world", "sun", "lamp")})
        cyc[part] = cycles(scene, "demo_" + part, tmp)
        cyc[part + "_seed1"] = cycles(scene, "demo_" + part, tmp, seed=1)
        toggle(spheres=False, **{k: k == part for k in ("world", "sun", "lamp")})
        cyc[part + "_static"] = cycles(scene, "demo_%s_static" % part, tmp)
    toggle(spheres=False)
    cyc["static"] = cycles(scene, "demo_static", tmp)
    toggle()
    dg = bpy.context.evaluated_depsgraph_get()
    px = Pixels(scene, [room, walker], [room.name, walker.name], prt_objs=(room,), volume=True)
    parts = light_parts(scene, dg)
    own = px.own == 1
    static_px = ~own
    floor = (px.own == 0) & (px.nrm[:, 2] > 0.9) & (px.pts[:, 2] < 0.05)
    walls = (px.own == 0) & ~floor
    nf = noise(cyc["all"], cyc["all_seed1"], px, static_px)
    # GPU render (as shipped) vs the CPU reference, and its MAE under the same mask
    view, proj = px.view, px.proj
    ours_gpu, depth, _ = offscreen.render_offscreen(dg, view, proj, px.w, px.h, draw.DrawSettings(ORDER, "HDE", "SHADED"))
    g = ours_gpu.reshape(-1, 4)[px.pix, :3]
    t = time.perf_counter()
    base = shade(px, parts, px.vs_prt)
    log("cpu shading %.1f s" % (time.perf_counter() - t))
    res = {"noise_floor": nf, "gpu_mae": mae(px, g, cyc["all"], static_px),
           "gpu_vs_cpu_mean_abs_rel": float(np.abs(g - base["all"])[static_px].mean()
                                            / cyc["all"].reshape(-1, 4)[px.pix][static_px, :3].mean())}
    res["baseline"] = {"all": mae(px, base["all"], cyc["all"], static_px),
                       "all_pixels": mae(px, base["all"], cyc["all"]),
                       "floor": mae(px, base["all"], cyc["all"], floor),
                       "walls": mae(px, base["all"], cyc["all"], walls),
                       "floor_share": abs_err_share(px, base["all"], cyc["all"], floor, static_px),
                       "walls_share": abs_err_share(px, base["all"], cyc["all"], walls, static_px),
                       **{p: mae(px, base[p], cyc[p], static_px) for p in ("world", "sun", "lamp")},
                       **{p + "_share": abs_err_share(px, base[p], cyc[p], static_px, static_px)
                          * float(cyc[p].reshape(-1, 4)[px.pix][static_px, :3].mean()
                                  / cyc["all"].reshape(-1, 4)[px.pix][static_px, :3].mean())
                          for p in ("world", "sun", "lamp")},
                       **{p + "_noise_floor": noise(cyc[p], cyc[p + "_seed1"], px, static_px)
                          for p in ("world", "sun", "lamp")},
                       "mean_pixel_share": {p: float(cyc[p].reshape(-1, 4)[px.pix][static_px, :3].mean()
                                                     / cyc["all"].reshape(-1, 4)[px.pix][static_px, :3].mean())
                                            for p in ("world", "sun", "lamp")}}
    signed = {p: float((base[p] - cyc[p].reshape(-1, 4)[px.pix, :3])[static_px].mean()
                       / cyc["all"].reshape(-1, 4)[px.pix][static_px, :3].mean()) for p in ("world", "sun", "lamp")}
    res["baseline"]["signed_bias"] = signed
    nos = shade(px, parts, px.vs_prt, spheres=False)
    near = (np.abs(base["all"] - nos["all"]).sum(1) > 0.02 * nos["all"].sum(1)) & static_px
    res["static_only"] = {"all": mae(px, nos["all"], cyc["static"], static_px),
                          "near_walker_pixels": int(near.sum()),
                          "near_walker_mae_with_spheres": mae(px, base["all"], cyc["all"], near),
                          "near_walker_mae_static_only": mae(px, nos["all"], cyc["static"], near),
                          "far_mae_with_spheres": mae(px, base["all"], cyc["all"], static_px & ~near)}
    # truncation floor: exact static visibility per pixel, projected to order 4
    t = time.perf_counter()
    vs_ex = px.exact_static([(px.hits_world[0], px.hits_world[1])] if hasattr(px, "hits_world") else
                            [room_arrays(room)])
    log("exact static visibility %.1f s" % (time.perf_counter() - t))
    ex = shade(px, parts, vs_ex)
    res["exact_static_vis"] = {"all": mae(px, ex["all"], cyc["all"], static_px),
                               **{p: mae(px, ex[p], cyc[p], static_px) for p in ("world", "sun", "lamp")},
                               "prt_vs_exact_rel": float(np.abs(base["all"] - ex["all"])[static_px].mean()
                                                         / cyc["all"].reshape(-1, 4)[px.pix][static_px, :3].mean())}
    # oracles (static only, spheres off in both): which factor's order-4 truncation costs what
    nos_ex = shade(px, parts, vs_ex, spheres=False)
    env_rad = env_radiance(scene, px.free_dirs)
    q = px.quadrature(px.free, vs_ex, env_rad, parts["world"])
    orc = {"world_sh_model_exact_vs": mae(px, nos_ex["world"], cyc["world_static"], static_px),
           "world_sh_model_prt": mae(px, nos["world"], cyc["world_static"], static_px)}
    for key, col in q.items():
        orc["world_quadrature_" + key] = mae(px, col, cyc["world_static"], static_px)
    sun = parts["suns"][0]
    a = max(0.5 * sun.angle, shl.MIN_CAP_ANGLE)
    fr_exact = px.exact_cap_fraction([room_arrays(room)], sun.direction, a)
    envp = env_pixels(scene)
    orc["world_tn_prt"] = mae(px, shade(px, parts, px.vs_prt, spheres=False, world_mode="tn", env=envp)["world"],
                              cyc["world_static"], static_px)
    orc["world_tn_exact_vs"] = mae(px, shade(px, parts, vs_ex, spheres=False, world_mode="tn", env=envp)["world"],
                                   cyc["world_static"], static_px)
    for k in (1.5, 2.0, 3.0, 4.0):
        for mode in ("dot", "point"):
            orc["sun_cap_%s_sharpen%g" % (mode, k)] = mae(px, shade(px, parts, px.vs_prt, spheres=False, sun_mode="cap",
                                                                    static_mode=mode, sharpen=k)["sun"],
                                                          cyc["sun_static"], static_px)
    orc["sun_cap_point_sharpen_edge"] = mae(px, shade(px, parts, px.vs_prt, spheres=False, sun_mode="cap",
                                                      static_mode="point", sharpen="edge")["sun"],
                                            cyc["sun_static"], static_px)
    fib = {}
    for m in (128, 512, 2048):
        dm = fibonacci_sphere(m)
        fib[m] = (dm, np.full(m, 4 * np.pi / m), env_radiance(scene, dm, rows=max(8, int(np.sqrt(m / 2)))))
    for label, e in (("env8192", envp), ("fib128", fib[128]), ("fib512", fib[512]), ("fib2048", fib[2048])):
        orc["world_sharp_edge_" + label] = mae(px, shade(px, parts, px.vs_prt, spheres=False, world_mode="sharp",
                                                         env=e)["world"], cyc["world_static"], static_px)
    for k in (1.0, 2.0, 4.0, 8.0):
        orc["world_sharp_k%g_fib512" % k] = mae(px, shade(px, parts, px.vs_prt, spheres=False, world_mode="sharp",
                                                          env=fib[512], sharpen=k)["world"],
                                                cyc["world_static"], static_px)
    res["oracles_static_only"] = orc
    for label, kw in (("sun_sh_model", {}), ("sun_cap_dot", dict(sun_mode="cap")),
                      ("sun_cap_point", dict(sun_mode="cap", static_mode="point")),
                      ("sun_cap_raytraced_static_oracle", dict(sun_mode="cap", sun_static=[fr_exact]))):
        orc[label] = mae(px, shade(px, parts, px.vs_prt, spheres=False, **kw)["sun"], cyc["sun_static"], static_px)
        orc[label + "_exact_vs"] = mae(px, shade(px, parts, vs_ex, spheres=False, **kw)["sun"], cyc["sun_static"],
                                       static_px)
    res["oracles_static_only"] = orc
    cands = {}
    for label, vs, kw in (("sun_cap", px.vs_prt, dict(sun_mode="cap")),
                          ("sun_cap_exact_vs", vs_ex, dict(sun_mode="cap")),
                          ("sun_cap_point", px.vs_prt, dict(sun_mode="cap", static_mode="point")),
                          ("world_tn", px.vs_prt, dict(world_mode="tn", env=envp)),
                          ("world_tn_sun_cap", px.vs_prt, dict(world_mode="tn", env=envp, sun_mode="cap")),
                          ("world_tn_sun_cap_exact_vs", vs_ex, dict(world_mode="tn", env=envp, sun_mode="cap")),
                          ("world_tn_sun_cap_sharpen2", px.vs_prt, dict(world_mode="tn", env=envp, sun_mode="cap",
                                                                        sharpen=2.0)),
                          ("world_tn_sun_cap_point_sharpen2", px.vs_prt,
                           dict(world_mode="tn", env=envp, sun_mode="cap", static_mode="point", sharpen=2.0)),
                          ("sun_cap_point_edge", px.vs_prt, dict(sun_mode="cap", static_mode="point",
                                                                 sharpen="edge")),
                          ("world_sharp128_sun_cap_edge", px.vs_prt, dict(sun_mode="cap", static_mode="point",
                                                                          sharpen="edge", world_mode="sharp",
                                                                          env=world_samples(scene, 128))),
                          ("world_sharp128_sun_cap_edge_exact_vs", vs_ex,
                           dict(sun_mode="cap", static_mode="point", sharpen="edge", world_mode="sharp",
                                env=world_samples(scene, 128))),
                          ("world_sharp512_sun_cap_edge", px.vs_prt, dict(sun_mode="cap", static_mode="point",
                                                                          sharpen="edge", world_mode="sharp",
                                                                          env=world_samples(scene, 512))),
                          ("hanning", px.vs_prt, dict(win="hanning")),
                          ("lanczos", px.vs_prt, dict(win="lanczos")),
                          ("sun_cap_hanning", px.vs_prt, dict(sun_mode="cap", win="hanning"))):
        o = shade(px, parts, vs, **kw)
        cands[label] = {"all": mae(px, o["all"], cyc["all"], static_px),
                        **{p: mae(px, o[p], cyc[p], static_px) for p in ("world", "sun", "lamp")}}
    for thr in (0.5, 0.1):
        wrest, cap, facts = world_sun_split(scene, thr)
        p2 = dict(parts, world=wrest)
        for label, vs in (("prt", px.vs_prt), ("exact_vs", vs_ex)):
            o = shade(px, p2, vs, sun_mode="cap", extra_caps=[cap])
            cands["world_sun_cap_thr%g_%s" % (thr, label)] = {
                "all": mae(px, o["all"], cyc["all"], static_px),
                **{p: mae(px, o[p], cyc[p], static_px) for p in ("world", "sun", "lamp")}, "hot": facts}
    res["candidates"] = cands
    best = dict(sun_mode="cap", static_mode="point", sharpen="edge", world_mode="sharp", env=world_samples(scene, 128))
    # the same candidate through the implementation (reference.shade with lighting.cap_model_lighting)
    cells = shl.WorldCells(*world_samples(scene, 128))
    lit = shl.cap_model_lighting(ORDER, cells, parts["suns"], parts["points"])
    impl = ref.shade(px.pts, px.nrm, np.full(3, 0.8), lit, ORDER, px.vs_prt, px.names, px.spheres, vis_volume=px.vol)
    cands["implemented_cap_model_128_cells"] = {"all": mae(px, impl, cyc["all"], static_px),
                                                "all_pixels": mae(px, impl, cyc["all"])}
    avg = 0.5 * (cyc["all"] + cyc["all_seed1"])
    res["vs_two_seed_average_512spp"] = {"baseline": mae(px, base["all"], avg, static_px),
                                         "world_sharp128_sun_cap_edge": mae(px, shade(px, parts, px.vs_prt, **best)["all"],
                                                                            avg, static_px)}
    for deg in (5.0, 45.0):
        sun_ob.data.angle = math.radians(deg)
        c = cycles(scene, "demo_sun%d" % deg, tmp)
        p2 = light_parts(scene, bpy.context.evaluated_depsgraph_get())
        res["sun%d" % deg] = {"baseline": mae(px, shade(px, p2, px.vs_prt)["all"], c, static_px),
                              "sun_cap_point_edge": mae(px, shade(px, p2, px.vs_prt, sun_mode="cap", static_mode="point",
                                                                  sharpen="edge")["all"], c, static_px),
                              "world_sharp128_sun_cap_edge": mae(px, shade(px, p2, px.vs_prt, **best)["all"], c,
                                                                 static_px)}
    sun_ob.data.angle = math.radians(20.0)
    res["facts"] = {"room_vertices": info["room_vertices"], "spheres": len(meshes), "pixels": int(static_px.sum()),
                    "walker_pixels_excluded": int(own.sum()), "exact_rays": EXACT_RAYS}
    return res


def env_radiance(scene, dirs, rows=64):
    """World radiance (R, 3) in directions (R, 3): the Environment image box-filtered to ``rows`` rows,
    Blender's equirect mapping (sh.projection.equirect_angles), times the Background strength."""
    env = next(n for n in scene.world.node_tree.nodes if n.type == "TEX_ENVIRONMENT")
    bg = next(n for n in scene.world.node_tree.nodes if n.type == "BACKGROUND")
    img = lighting_arrays.image_pixels(env.image)[..., :3].astype(np.float64)
    f = max(1, img.shape[0] // rows)
    h, w = img.shape[0] // f * f, img.shape[1] // f * f
    img = img[:h, :w].reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))
    u = (np.pi - np.arctan2(dirs[:, 1], dirs[:, 0])) / (2 * np.pi)
    v = 1 - np.arccos(np.clip(dirs[:, 2], -1, 1)) / np.pi
    r = np.clip((v * img.shape[0]).astype(int), 0, img.shape[0] - 1)
    c = np.clip((u * img.shape[1]).astype(int) % img.shape[1], 0, img.shape[1] - 1)
    return img[r, c] * bg.inputs["Strength"].default_value


def world_samples(scene, m):
    """The world as ``m`` Fibonacci cells: (dirs (m, 3), solid angles (m,), radiance (m, 3)); an Environment
    image box-filtered to about the cell size, else the Background colour x strength."""
    d = fibonacci_sphere(m)
    nodes = scene.world.node_tree.nodes
    if any(n.type == "TEX_ENVIRONMENT" for n in nodes):
        rad = env_radiance(scene, d, rows=max(8, int(np.sqrt(m / 2))))
    else:
        bg = next(n for n in nodes if n.type == "BACKGROUND")
        rad = np.tile(np.array(bg.inputs["Color"].default_value[:3]) * bg.inputs["Strength"].default_value, (m, 1))
    return d, np.full(m, 4 * np.pi / m), rad


def room_arrays(ob):
    from test_shading_gpu import _mesh_world
    co, tv, _ = _mesh_world(ob)
    return co, tv


def floor_ball(tmp):
    out = {}
    for ang in (20.0, 60.0):
        bpy.ops.wm.read_homefile(use_empty=True)
        scene = bpy.context.scene
        fb.build_scene(scene, n_spheres=12, sun_angle_deg=ang, width=320, height=180)
        dg = bpy.context.evaluated_depsgraph_get()
        c0 = cycles(scene, "fb%d" % ang, tmp, samples=64)
        c1 = cycles(scene, "fb%d" % ang, tmp, seed=1, samples=64)
        objs = [bpy.data.objects["Floor"], bpy.data.objects["Ball"]]
        px = Pixels(scene, objs, ["Floor", "Ball"])
        parts = light_parts(scene, dg)
        allm = np.ones(len(px.pts), bool)
        r = {"noise_floor": noise(c0, c1, px, allm), "gpu_mae": fb.compare(scene, c0, ORDER)[0]}
        for label, kw in (("baseline", {}), ("sun_cap", dict(sun_mode="cap")), ("hanning", dict(win="hanning")),
                          ("lanczos", dict(win="lanczos")),
                          ("sun_cap_point_edge", dict(sun_mode="cap", static_mode="point", sharpen="edge")),
                          ("world_sharp128_sun_cap_edge", dict(sun_mode="cap", static_mode="point", sharpen="edge",
                                                               world_mode="sharp", env=world_samples(scene, 128)))):
            r[label] = mae(px, shade(px, parts, px.vs_prt, **kw)["all"], c0)
        lit = shl.cap_model_lighting(ORDER, shl.WorldCells(*world_samples(scene, 128)), parts["suns"], parts["points"])
        r["implemented_cap_model_128_cells"] = mae(px, ref.shade(px.pts, px.nrm, np.full(3, 0.8), lit, ORDER, px.vs_prt,
                                                                 px.names, px.spheres), c0)
        out["floor_ball_12sph_sun%d" % ang] = r
    return out


def main():
    from helpers import _init_gpu
    _init_gpu()
    saved = os.dup(1)
    os.dup2(2, 1)
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            res = {"demo_walker_room_sun20": demo_budget(tmp)}
            if not os.environ.get("SHL_BUDGET_DEMO_ONLY"):
                res.update(floor_ball(tmp))
    finally:
        os.dup2(saved, 1)
    res = r4(res)
    res.update({"order": ORDER, "size": list(SIZE), "cycles_samples_demo": SAMPLES, "cycles_samples_floor_ball": 64,
                "metric": "mean |ours - Cycles| / mean Cycles pixel, linear RGB, direct light only, walker pixels "
                          "excluded; ours = CPU reference at Embree camera hits",
                "seconds": round(time.perf_counter() - t0, 1)})
    print(json.dumps(res))


if __name__ == "__main__":
    main()
