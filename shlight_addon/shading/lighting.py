"""World and lights to RGB SH radiance, in Blender's units (numpy only).

Units follow Cycles so that brightness matches it (docs/architecture.md, "Conventions"):

* **World**: radiance = world colour x strength (W/m^2/sr); an Environment Texture image is projected
  to SH with Blender's own equirectangular mapping (``sh.projection.equirect_directions``).
* **Sun** of strength E (W/m^2, the irradiance on a surface facing it) and angle theta: a cap of
  half-angle theta/2 about the direction *towards* the sun with radiance ``E / (pi sin^2(theta/2))``,
  so its irradiance on a facing plane is exactly E.
* **Point light** of power P (W) and radius r (``shadow_soft_size``): Cycles emits P/(4 pi) W/sr,
  i.e. a sphere of radiance ``P / (4 pi^2 r^2)``; seen from a point at distance d it is a cap of
  half-angle asin(min(1, r/d)), so the irradiance on a facing plane is P / (4 pi d^2).
* **Area light** of power P and area A: a one-sided Lambertian emitter of radiance ``P / (pi A)`` (all of P
  leaves the front side; head-on at distance d it gives P / (pi d^2), measured against Cycles in
  ``test_shading_cycles.test_local_light_units_match_cycles``); seen from a point it is approximated by the
  cap of the same solid angle ``A cos(theta_l) / d^2`` about its centre.

All SH vectors are order ``n`` (``K = n*n``), index ``l*l + l + m``, world space, RGB in the last axis.
"""
from dataclasses import dataclass, field
from math import pi

import numpy as np

from ..errors import ShlightError
from ..sh.basis import SQRT_4PI, check_order, sh_count
from ..sh.projection import project_equirect
from ..sh.zonal import cap_zonal, rotate_zonal

#: Smallest cap half-angle used for lights of zero size (radians); keeps radiance finite.
MIN_CAP_ANGLE = np.radians(0.5)


@dataclass
class SunLight:
    """A distant light: ``direction`` (3,) unit vector towards the sun (world), ``angle`` (rad, full
    apparent diameter), ``irradiance`` (3,) RGB W/m^2 on a facing surface."""

    direction: np.ndarray
    angle: float
    irradiance: np.ndarray


@dataclass
class PointLight:
    """A local sphere light: ``position`` (3,) world, ``radius`` m, ``power`` (3,) RGB W."""

    position: np.ndarray
    radius: float
    power: np.ndarray


@dataclass
class AreaLight:
    """A one-sided local emitter: ``position`` (3,), ``normal`` (3,) unit emitting direction, ``area`` m^2,
    ``power`` (3,) RGB W."""

    position: np.ndarray
    normal: np.ndarray
    area: float
    power: np.ndarray


@dataclass
class WorldCells:
    """The world as M small distant cells: ``dirs`` (M, 3) unit, ``solid`` (M,) sr (sum 4 pi),
    ``radiance`` (M, 3) RGB W/m^2/sr (the image box-filtered to about the cell size)."""

    dirs: np.ndarray
    solid: np.ndarray
    radiance: np.ndarray


@dataclass
class Lighting:
    """Everything that lights a frame. ``distant`` (K, 3) is the world plus the suns (position
    independent); local lights are evaluated per shaded point (``local_sh``).

    Cap model (``reference.shade``, issue 7 error budget): ``suns`` lists SunLights lit per pixel as caps
    (exact cap irradiance x sphere-free fraction x sharpened static fraction) and ``world_cells`` a
    :class:`WorldCells` lit cell by cell the same way; what is listed there must NOT also be in ``distant``
    (:func:`cap_model_lighting` builds it so). Both empty = the SH model (as ``distant_lighting``).
    ``full_sh`` (K, 3): ALL the distant light (world + suns) as SH whatever the model, or None (= ``distant``);
    read it through :attr:`distant_full` (culling folds far spheres into it; the PLAIN baseline pass)."""

    order: int
    distant: np.ndarray
    points: list = field(default_factory=list)
    areas: list = field(default_factory=list)
    suns: list = field(default_factory=list)
    world_cells: object = None
    full_sh: np.ndarray = None

    @property
    def distant_full(self):
        """``(K, 3)`` RGB SH of all distant light (world + suns), also under the cap model."""
        return self.distant if self.full_sh is None else self.full_sh

    @property
    def cap_model(self):
        """True when suns or world cells are lit as caps (``suns`` / ``world_cells`` set)."""
        return bool(self.suns) or self.world_cells is not None

    def local_sh(self, positions):
        """RGB SH ``(N, K, 3)`` of the point and area lights seen from ``positions`` (N, 3)."""
        return local_lights_sh(positions, self.points, self.areas, self.order)

    def total_sh(self, positions):
        """World + suns + local lights seen from ``positions``: ``(N, K, 3)``."""
        return self.distant[None] + self.local_sh(positions)


def constant_sh(color, order):
    """RGB SH ``(K, 3)`` of a constant radiance ``color`` (3,)."""
    out = np.zeros((sh_count(order), 3))
    out[0] = np.asarray(color, dtype=np.float64).reshape(3) * SQRT_4PI
    return out


def _environment_rgb(pixels):
    """``(H, W, 3) float64`` RGB of an equirect image ``(H, W, >=3)``; bad shapes and NaN/inf raise."""
    img = np.asarray(pixels, dtype=np.float64)
    if img.ndim != 3 or img.shape[2] < 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ShlightError("environment image must be (H, W, 3 or 4), got %s" % (img.shape,))
    img = img[..., :3]
    if not np.all(np.isfinite(img)):
        raise ShlightError("environment image contains NaN or infinite pixels")
    return img


def project_blender_equirect(pixels, order, max_height=128):
    """RGB SH ``(K, 3)`` of an equirect image ``pixels`` (H, W, >=3), row 0 at the bottom (Blender's
    mapping, ``sh.projection.equirect_directions``: the image centre looks along +x).

    Box-downsampled to at most ``max_height`` rows first (exact for the band-limited result up to the
    box filter's tiny attenuation); NaN/inf pixels raise :class:`ShlightError`.
    """
    order = check_order(order)
    return project_equirect(_downsample(_environment_rgb(pixels), max_height), order)


def _downsample(img, max_height):
    """Box-downsample an equirect ``(H, W, 3)`` by a power of two to at most ``max_height`` rows."""
    f = 1
    while img.shape[0] // (2 * f) >= max_height // 2 and img.shape[0] // f > max_height:
        f *= 2
    if f > 1:
        h, w = img.shape[0] // f * f, img.shape[1] // f * f
        img = img[:h, :w].reshape(h // f, f, w // f, f, 3).mean(axis=(1, 3))
    return img


def sun_sh(direction, angle, irradiance, order):
    """RGB SH ``(K, 3)`` of a sun: cap of half-angle ``angle/2`` about ``direction`` (towards the sun)."""
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    n = np.linalg.norm(d)
    if not np.isfinite(n) or n == 0:
        raise ShlightError("sun direction is zero or not finite")
    half = max(float(angle) * 0.5, MIN_CAP_ANGLE)
    radiance = np.asarray(irradiance, dtype=np.float64).reshape(3) / (pi * np.sin(half) ** 2)
    shape = rotate_zonal(cap_zonal(half, order), (d / n)[None])[0]
    return shape[:, None] * radiance[None]


def distant_lighting(order, world_sh=None, suns=()):
    """World SH (K, 3) (or black) plus the suns: ``(K, 3)``."""
    total = np.zeros((sh_count(order), 3)) if world_sh is None else np.array(world_sh, dtype=np.float64)
    if total.shape != (sh_count(order), 3):
        raise ShlightError("world SH has shape %s, expected (%d, 3)" % (total.shape, sh_count(order)))
    for s in suns:
        total = total + sun_sh(s.direction, s.angle, s.irradiance, order)
    return total


def edge_slope(order):
    """Slope (1/rad) at the boundary of the order-``order`` SH projection of a half-space indicator
    (0.5 on the boundary great circle; 1.406 at order 4). Central difference of the zonal series."""
    order = check_order(order)
    z = rotate_zonal(cap_zonal(0.5 * pi, order), np.array([[0.0, 0.0, 1.0]]))[0]
    from ..sh.basis import eval_basis
    h = 1e-4
    t = np.array([0.5 * pi - h, 0.5 * pi + h])
    v = eval_basis(np.stack([np.sin(t), np.zeros(2), np.cos(t)], 1), order) @ z
    return float((v[0] - v[1]) / (2 * h))


def sharpen_gain(alpha, order):
    """Gain k >= 1 that maps the order-n static visibility at a cap's centre to the cap's free fraction
    across a straight occluder edge: the free fraction of a cap of half-angle alpha crossing an edge rises
    2 / (pi alpha) per radian, the order-n step :func:`edge_slope`, so ``k = max(1, 2 / (pi alpha slope))``
    (2.6 for a 20 degree sun at order 4; 1 for caps wider than about 37 degrees). Arrays broadcast."""
    a = np.maximum(np.asarray(alpha, float), 1e-6)
    return np.maximum(1.0, 2.0 / (pi * a * edge_slope(order)))


def sun_caps(suns):
    """Suns as distant caps: list of ``(direction (3,) unit towards the sun, half-angle rad, radiance (3,))``
    (half-angle angle/2, at least ``MIN_CAP_ANGLE``; radiance E / (pi sin^2 half))."""
    out = []
    for s in suns:
        d = np.asarray(s.direction, dtype=np.float64).reshape(3)
        n = np.linalg.norm(d)
        if not np.isfinite(n) or n == 0:
            raise ShlightError("sun direction is zero or not finite")
        half = max(float(s.angle) * 0.5, MIN_CAP_ANGLE)
        e = np.asarray(s.irradiance, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(e)):
            raise ShlightError("sun irradiance is not finite")
        out.append((d / n, half, e / (pi * np.sin(half) ** 2)))
    return out


def world_cells_equirect(pixels, count=128, max_height=128):
    """:class:`WorldCells` of an equirect image ``pixels`` (H, W, >=3), Blender's mapping (row 0 at the
    bottom, ``sh.projection.equirect_directions``): ``count`` Fibonacci directions; every pixel of the image
    (box-downsampled to at most ``max_height`` rows) goes to its nearest direction (a spherical Voronoi
    cell), the cell's solid angle is that of its pixels (exact pixel solid angles) and its radiance their
    solid-angle-weighted mean, so the world's energy is exact for any count (a cell's direction stays its
    Fibonacci centre). NaN/inf pixels raise ShlightError."""
    from ..sh.projection import equirect_directions, equirect_solid_angles
    from ..sh.sampling import fibonacci_sphere
    img = _downsample(_environment_rgb(pixels), max_height)
    count = int(count)
    if count < 8:
        raise ShlightError("world cells need at least 8 directions, got %d" % count)
    h, w = img.shape[:2]
    dirs = equirect_directions(h, w).reshape(-1, 3)
    omega = np.repeat(equirect_solid_angles(h, w), w)
    rad = img.reshape(-1, 3)
    centres = fibonacci_sphere(count)
    nearest = np.concatenate([np.argmax(dirs[i:i + 8192] @ centres.T, axis=1) for i in range(0, len(dirs), 8192)])
    solid = np.bincount(nearest, omega, minlength=count)
    energy = np.stack([np.bincount(nearest, omega * rad[:, c], minlength=count) for c in range(3)], axis=1)
    radiance = energy / np.maximum(solid, 1e-300)[:, None]
    # each cell looks from the luminance-weighted centroid of its pixels (its Fibonacci centre when dark)
    wl = omega * np.maximum(rad @ np.array([0.2126, 0.7152, 0.0722]), 0.0)
    cen = np.stack([np.bincount(nearest, wl * dirs[:, c], minlength=count) for c in range(3)], axis=1)
    length = np.linalg.norm(cen, axis=1)
    good = length > 1e-12 * max(float(wl.sum()), 1e-300)
    cdirs = np.where(good[:, None], cen / np.maximum(length, 1e-300)[:, None], centres)
    return WorldCells(cdirs, solid, np.where(solid[:, None] > 0, radiance, 0.0))


def world_cells_constant(color, count=128):
    """:class:`WorldCells` of a constant world radiance ``color`` (3,)."""
    from ..sh.sampling import fibonacci_sphere
    col = np.asarray(color, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(col)):
        raise ShlightError("world colour is not finite")
    return WorldCells(fibonacci_sphere(int(count)), np.full(int(count), 4 * pi / int(count)),
                      np.tile(col, (int(count), 1)))


def cap_model_lighting(order, world_cells=None, suns=(), points=(), areas=(), world_sh=None):
    """A :class:`Lighting` for the cap model: the world as cells, the suns as caps, ``distant`` zero;
    ``full_sh`` = ``distant_lighting(order, world_sh, suns)`` (``world_sh`` (K, 3) the world's SH, or None)."""
    order = check_order(order)
    return Lighting(order, np.zeros((sh_count(order), 3)), list(points), list(areas),
                    list(suns), world_cells, distant_lighting(order, world_sh, suns))


def point_light_radiance(power, radius):
    """Radiance (3,) of a Cycles point light of ``power`` (3,) W and ``radius`` m: ``P / (4 pi^2 r^2)``."""
    r = max(float(radius), 1e-4)
    return np.asarray(power, dtype=np.float64).reshape(3) / (4.0 * pi * pi * r * r)


def local_light_caps(positions, points=(), areas=()):
    """Point and area lights seen from ``positions`` (N, 3) as caps: list of ``(dirs (N, 3) unit towards the
    light, alpha (N,) half-angle rad, radiance (N, 3))`` per light (world space).

    Point lights: cap of half-angle asin(min(1, r/d)) (r floored so the cap is at least
    ``MIN_CAP_ANGLE``) with the radiance that gives a facing irradiance of P / (4 pi max(d, r)^2) (exact
    when alpha = asin(r/d); a point inside the light stays finite). Area lights: cap of solid angle
    A cos(theta_l) / d^2 with radiance P / (pi A), nothing behind the emitter (radiance 0 there).
    """
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    out = []
    for light in points:
        v = np.asarray(light.position, float)[None] - p
        d = np.maximum(np.linalg.norm(v, axis=1), 1e-6)
        r = max(float(light.radius), 1e-4)
        alpha = np.maximum(np.arcsin(np.minimum(1.0, r / d)), MIN_CAP_ANGLE)
        irr = np.asarray(light.power, float)[None] / (4.0 * pi * np.maximum(d, r)[:, None] ** 2)
        out.append((v / d[:, None], alpha, irr / (pi * np.sin(alpha)[:, None] ** 2)))
    for light in areas:
        v = np.asarray(light.position, float)[None] - p
        d = np.maximum(np.linalg.norm(v, axis=1), 1e-6)
        w = v / d[:, None]
        cos_l = np.maximum(0.0, -(w @ np.asarray(light.normal, float)))
        solid = np.minimum(2.0 * pi, float(light.area) * cos_l / (d * d))
        alpha = np.arccos(np.clip(1.0 - solid / (2.0 * pi), -1.0, 1.0))
        radiance = np.asarray(light.power, float) / (pi * max(float(light.area), 1e-8))
        out.append((w, alpha, np.where((solid > 0)[:, None], radiance[None], 0.0)))
    return out


def cap_irradiance(cos_theta, alpha):
    """Exact irradiance ``int_cap max(0, n.w) dw`` of a cap of unit radiance and half-angle ``alpha`` whose
    centre is at angle theta from the normal, horizon clipping included (the sphere-light formula of
    Snyder 1996, as in Lagarde & de Rousiers 2014, eq. 15). Arrays broadcast; radians.
    """
    c = np.clip(np.asarray(cos_theta, float), -1.0, 1.0)
    s2 = np.clip(np.sin(np.asarray(alpha, float)) ** 2, 1e-12, 1.0 - 1e-9)
    c, s2 = np.broadcast_arrays(c, s2)
    full = pi * s2 * np.maximum(c, 0.0)
    sin_t = np.sqrt(np.maximum(1.0 - c * c, 1e-12))
    x = np.sqrt(1.0 / s2 - 1.0)
    y = np.clip(-x * c / sin_t, -1.0, 1.0)
    st_y = sin_t * np.sqrt(np.maximum(1.0 - y * y, 0.0))
    part = (c * np.arccos(y) - x * st_y) * s2 + np.arctan(st_y / x)
    return np.maximum(np.where(c * c > s2, full, part), 0.0)


def local_lights_sh(positions, points=(), areas=(), order=4):
    """RGB SH ``(N, K, 3)`` of the point and area light caps (:func:`local_light_caps`) seen from ``positions``."""
    p = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((p.shape[0], sh_count(order), 3))
    for dirs, alpha, radiance in local_light_caps(p, points, areas):
        shape = rotate_zonal(cap_zonal(alpha, order), dirs)
        out += shape[:, :, None] * radiance[:, None, :]
    return out
