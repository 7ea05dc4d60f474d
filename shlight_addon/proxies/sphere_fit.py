"""Variational sphere-set approximation (Wang, Zhou, Snyder, Liu, Tong, Guo 2006), numpy only.

Goal: a *bounding* sphere set (every cover sample of the solid inside some sphere) with minimal summed
outside volume ``SOV = sum_i Vol(s_i minus solid)``. Lloyd-style alternation:

1. **assign** every cover sample to the sphere whose outside volume grows least when grown to reach it
   (ties, e.g. samples already inside several spheres, go to the nearest centre);
2. **refit** each sphere for its cluster: pattern search over the centre ``c`` minimising
   ``OV(c, r(c))`` with ``r(c)`` = max distance from ``c`` to the cluster (all spheres in one batch);
3. **teleport** when SOV stalls: delete a redundant sphere (fewest solid cells covered by it alone; the
   3 most redundant are tried) and split a bad one (largest OV; the 2 worst are tried) in two at its
   cluster's farthest-apart points; keep the move only if SOV falls after re-converging.
4. cover every sample: one final assignment over all cover samples, then a pass growing spheres over
   fresh dense surface samples that fall in the slivers between spheres.

Outside volume of a candidate sphere from the voxel grid of :mod:`solid_sampling`:
``OV(c, r) = 4/3 pi r^3 - h^3 sum_cells w``, with the anti-aliased indicator
``w = clip((r - |x - c|) / h + 1/2, 0, 1)`` over inside cells ``x`` (smooth in ``c`` and ``r``).

Shapes: ``centers (S, 3)``, ``radii (S,)`` in the mesh's space and unit. Deterministic for a seed.
"""
from dataclasses import dataclass, field
from math import pi

import numpy as np

from ..errors import InvalidGeometryError
from .solid_sampling import build_solid, check_mesh, sample_surface
from .sphere_metrics import grid_errors

_FOUR_THIRDS_PI = 4.0 * pi / 3.0


def _pattern_dirs():
    axes = np.concatenate([np.eye(3), -np.eye(3)])
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) / np.sqrt(3.0)
    return np.concatenate([np.zeros((1, 3)), axes, corners])  # (15, 3); row 0 = stay


_DIRS = _pattern_dirs()


@dataclass
class SphereFit:
    """A fitted sphere set: ``centers (S, 3)``, ``radii (S,)``, ``errors`` (see :func:`grid_errors`).

    ``labels (P,)`` gives the sphere of each cover sample; ``history`` the SOV after each iteration.
    """

    centers: np.ndarray
    radii: np.ndarray
    errors: dict
    labels: np.ndarray = None
    history: list = field(default_factory=list)
    seconds: float = 0.0


def _sq_dist(a, b):
    """``(len(a), len(b))`` squared distances (matmul form, clipped at 0)."""
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    return np.maximum(d, 0.0)


_DIR_NORM2 = (_DIRS ** 2).sum(1)


def _moved_dist(offsets, steps):
    """``(P, K)`` distances from points at ``offsets (P, 3)`` of a centre to the K moved centres
    ``centre + step * _DIRS[k]`` (``steps (P,)``), via ``|q - s u|^2 = |q|^2 - 2 s q.u + s^2 |u|^2``."""
    q2 = (offsets * offsets).sum(1)
    d2 = q2[:, None] - (2.0 * steps)[:, None] * (offsets @ _DIRS.T) + (steps * steps)[:, None] * _DIR_NORM2[None]
    return np.sqrt(np.maximum(d2, 0.0))


def cover_points(solid, vertices=None, max_vertices=8000, rng=None):
    """Samples a bounding set must cover: inside cell centres, surface samples and (some) vertices."""
    parts = [solid.interior, solid.surface]
    if vertices is not None and len(vertices):
        v = np.asarray(vertices, float)
        if len(v) > max_vertices:
            rng = rng or np.random.default_rng(0)
            v = v[np.sort(rng.choice(len(v), max_vertices, replace=False))]
        parts.append(v)
    return np.concatenate(parts)


class VariationalFitter:
    """State of one variational fit over ``solid`` (cells for OV) and ``points (P, 3)`` (to cover)."""

    def __init__(self, solid, points, cells=None, rounds=5):
        self.h = float(solid.h)
        self.cells = np.asarray(solid.interior if cells is None else cells, float)
        self.cell_vol = self.h ** 3
        self.points = np.asarray(points, float)
        self.rounds = int(rounds)

    # -- outside volume ---------------------------------------------------------------------------
    def _ov_tables(self, centers, reach):
        """Per sphere, OV as a function of radius on a uniform grid of step h/2: ``(table (S, B), step)``."""
        step = 0.5 * self.h
        d = np.sqrt(_sq_dist(centers, self.cells))  # (S, N)
        nb = int(np.ceil(reach / step)) + 2
        b = np.minimum(np.floor(d / step).astype(np.int64), nb - 1)
        s = np.repeat(np.arange(len(centers)), d.shape[1])
        hist = np.bincount(s * nb + b.reshape(-1), minlength=len(centers) * nb).reshape(len(centers), nb)
        # a cell in bin k (distance in [k, k+1) step) is fully counted from radius (k+1) step on
        cum = np.concatenate([np.zeros((len(centers), 1)), np.cumsum(hist, axis=1)[:, :-1]], axis=1)
        rho = np.arange(nb) * step
        return _FOUR_THIRDS_PI * rho ** 3 - cum * self.cell_vol, step

    @staticmethod
    def _lookup(table, step, sphere, rho):
        x = rho / step
        i = np.minimum(x.astype(np.int64), table.shape[1] - 2)
        f = x - i
        flat = table.reshape(-1)
        j = sphere * table.shape[1] + i
        lo = flat[j]
        return lo + (flat[j + 1] - lo) * f

    def outside_volumes(self, centers, radii):
        """``(S,)`` OV of each sphere from the smooth cell indicator."""
        d = np.sqrt(_sq_dist(centers, self.cells))
        w = np.clip((radii[:, None] - d) / self.h + 0.5, 0.0, 1.0)
        return _FOUR_THIRDS_PI * radii ** 3 - w.sum(1) * self.cell_vol

    # -- Lloyd steps ------------------------------------------------------------------------------
    def assign(self, centers, radii):
        """Labels ``(P,)`` by least OV growth (ties to the nearest centre) and the new radii ``(S,)``."""
        S = len(centers)
        d = np.sqrt(_sq_dist(centers, self.points))  # (S, P)
        table, step = self._ov_tables(centers, float(d.max()) + self.h)
        sidx = np.broadcast_to(np.arange(S)[:, None], d.shape)
        base = self._lookup(table, step, np.arange(S), radii)
        grown = self._lookup(table, step, sidx, np.maximum(radii[:, None], d))
        cost = np.maximum(grown - base[:, None], 0.0) + 1e-6 * self.cell_vol * d / self.h
        labels = np.argmin(cost, axis=0)
        new_r = np.zeros(S)
        np.maximum.at(new_r, labels, d[labels, np.arange(len(labels))])
        empty = np.setdiff1d(np.arange(S), labels)
        if len(empty):
            # re-seed empty spheres at the samples farthest from their own centre
            own = d[labels, np.arange(len(labels))]
            far = np.argsort(-own)[:len(empty)]
            centers = centers.copy()
            centers[empty] = self.points[far]
            labels[far] = empty
            new_r[empty] = 0.0
            new_r[:] = 0.0
            dd = np.sqrt(((self.points - centers[labels]) ** 2).sum(1))
            np.maximum.at(new_r, labels, dd)
        return labels, new_r, centers

    def refit(self, centers, labels, steps):
        """Pattern-search rounds on all centres at once; returns ``(centers, radii, ov, steps)``.

        Only what a move of at most ``step`` can change is evaluated per candidate: cluster samples
        within ``2 step`` of the farthest one (the radius is 1-Lipschitz in the centre) and cells in the
        shell ``|d - r| <= 2 step + h/2`` (deeper cells count fully, farther ones not at all).
        """
        S, K = len(centers), len(_DIRS)
        order = np.argsort(labels, kind="stable")
        lab = labels[order]
        pts = self.points[order]
        counts = np.bincount(labels, minlength=S)
        ne = counts > 0
        starts = np.searchsorted(lab, np.arange(S))
        h = self.h
        for _ in range(self.rounds):
            d_own = np.sqrt(((pts - centers[lab]) ** 2).sum(1))
            r0 = np.zeros(S)
            r0[ne] = np.maximum.reduceat(d_own, starts[ne])
            ext = d_own >= r0[lab] - 2.0 * steps[lab] - 1e-12 * h
            pe, le = pts[ext], lab[ext]
            cand = centers[:, None, :] + steps[:, None, None] * _DIRS[None]  # (S, K, 3)
            dist = _moved_dist(pe - centers[le], steps[le])
            r = np.zeros((S, K))
            r[ne] = np.maximum.reduceat(dist, np.searchsorted(le, np.arange(S))[ne], axis=0)
            d0 = np.sqrt(_sq_dist(centers, self.cells))  # (S, N)
            inner = r0 - 2.0 * steps - 0.5 * h
            outer = r0 + 2.0 * steps + 0.5 * h
            full = (d0 <= inner[:, None]).sum(1).astype(np.float64)
            s_idx, c_idx = np.nonzero((d0 > inner[:, None]) & (d0 < outer[:, None]))
            inside = np.repeat(full[:, None], K, axis=1)
            if len(s_idx):
                dd = _moved_dist(self.cells[c_idx] - centers[s_idx], steps[s_idx])
                w = np.clip((r[s_idx] - dd) / h + 0.5, 0.0, 1.0)
                has = np.bincount(s_idx, minlength=S) > 0
                first = np.searchsorted(s_idx, np.arange(S))
                inside[has] += np.add.reduceat(w, first[has], axis=0)
            ov = _FOUR_THIRDS_PI * r ** 3 - inside * self.cell_vol
            best = np.argmin(ov, axis=1)
            stay = ov[np.arange(S), best] >= ov[:, 0] - 1e-9 * self.cell_vol
            best[stay] = 0
            centers = cand[np.arange(S), best]
            steps = np.where(stay, steps * 0.5, np.minimum(steps * 1.5, 4.0 * h + 0.5 * r[:, 0]))
            steps = np.maximum(steps, 0.05 * h)
            radii = r[np.arange(S), best]
            ovs = ov[np.arange(S), best]
        return centers, radii, ovs, steps

    def lloyd(self, centers, steps, max_iter=30, tol=1e-3, progress=None, radii0=None):
        """Alternate assign/refit until SOV stops falling; returns ``(centers, radii, labels, sov, steps, hist)``.

        ``radii0``: radii for the first assignment (default zeros: every sample goes where reaching it from
        the centre adds least outside volume, which spreads the spheres far better than nearest-centre).
        """
        hist = []
        # the starting set itself (samples to the nearest centre) is a candidate answer too
        d2 = _sq_dist(centers, self.points)
        labels = np.argmin(d2, axis=0)
        radii = np.zeros(len(centers))
        np.maximum.at(radii, labels, np.sqrt(d2[labels, np.arange(len(labels))]))
        best = (centers.copy(), radii.copy(), labels.copy(),
                float(self.outside_volumes(centers, radii).sum()), steps.copy())
        labels, radii, centers = self.assign(centers, np.zeros(len(centers)) if radii0 is None else radii0)
        stall = 0
        for it in range(max_iter):
            centers, radii, ov, steps = self.refit(centers, labels, steps)
            labels, radii, centers = self.assign(centers, radii)
            sov = float(self.outside_volumes(centers, radii).sum())
            hist.append(sov)
            if sov < best[3] * (1.0 - tol):
                stall = 0
            else:
                stall += 1
            if sov < best[3]:
                best = (centers.copy(), radii.copy(), labels.copy(), sov, steps.copy())
            if progress is not None:
                progress()
            if stall >= 2:
                break
        c, r, lab, sov, st = best
        return c, r, lab, sov, st, hist

    # -- teleportation ------------------------------------------------------------------------------
    def teleport_candidates(self, centers, radii, labels):
        """``(deletion candidates, most redundant first; split candidates, largest OV first)``."""
        d = _sq_dist(centers, self.cells) <= (radii ** 2)[:, None]
        cover = d.sum(0)
        unique = (d & (cover == 1)[None]).sum(1)
        ov = self.outside_volumes(centers, radii)
        return np.lexsort((-ov, unique)), np.argsort(-ov, kind="stable")

    def split(self, centers, radii, labels, worst, delete):
        """New centres: ``delete`` removed, ``worst`` split at its cluster's two farthest-apart points."""
        q = self.points[labels == worst]
        c = centers.copy()
        if len(q) < 2:
            return None
        p1 = q[np.argmax(((q - centers[worst]) ** 2).sum(1))]
        p2 = q[np.argmax(((q - p1) ** 2).sum(1))]
        near1 = ((q - p1) ** 2).sum(1) <= ((q - p2) ** 2).sum(1)
        if near1.all() or (~near1).all():
            return None
        c[worst] = q[near1].mean(0)
        c[delete] = q[~near1].mean(0)
        return c


def _outside_lattice(solid, margin=0.25, spacing=1.5):
    """Points outside the solid on a lattice over its grid box grown by ``margin x size``."""
    h = spacing * solid.h
    lo = solid.origin - margin * solid.size
    hi = solid.origin + np.array(solid.occupancy.shape) * solid.h + margin * solid.size
    axes = [np.arange(lo[k] + 0.5 * h, hi[k], h) for k in range(3)]
    while np.prod([len(a) for a in axes]) > 600_000:  # bounded memory and time
        h *= 1.25
        axes = [np.arange(lo[k] + 0.5 * h, hi[k], h) for k in range(3)]
    p = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return p[~solid.inside(p)], h ** 3


def _union_outside(outside, centers, radii):
    """Volume of the union of spheres outside the solid, from :func:`_outside_lattice` points."""
    from .sphere_metrics import in_union
    pts, cell = outside
    return float(in_union(pts, centers, radii).sum()) * cell


def surface_sampler(vertices, triangles):
    """``f(n, rng) -> (n, 3)`` area-uniform surface points of the given triangles."""
    return lambda n, rng: sample_surface(vertices, triangles, n, rng)[0]


def _kmeans(x, count, rng, iterations=30):
    """k-means++ seeding then Lloyd iterations on ``x (N, 3)``: ``(count, 3)`` centres."""
    idx = [int(rng.integers(len(x)))]
    d = ((x - x[idx[0]]) ** 2).sum(1)
    for _ in range(count - 1):
        j = int(rng.choice(len(x), p=d / d.sum())) if d.sum() > 0 else int(rng.integers(len(x)))
        idx.append(j)
        d = np.minimum(d, ((x - x[j]) ** 2).sum(1))
    c = x[np.array(idx)].copy()
    for _ in range(iterations):
        lab = np.argmin(_sq_dist(c, x), axis=0)
        sums = np.zeros_like(c)
        np.add.at(sums, lab, x)
        n = np.bincount(lab, minlength=count)
        moved = np.where(n[:, None] > 0, sums / np.maximum(n, 1)[:, None], c)
        if np.allclose(moved, c):
            break
        c = moved
    return c


def _initial_centers(points, count, rng):
    """Farthest-point seeding from a random first point (deterministic for the rng)."""
    idx = [int(rng.integers(len(points)))]
    d = ((points - points[idx[0]]) ** 2).sum(1)
    for _ in range(count - 1):
        j = int(np.argmax(d))
        idx.append(j)
        d = np.minimum(d, ((points - points[j]) ** 2).sum(1))
    return points[np.array(idx)].copy()


def fit_sphere_set(solid, points, count, seed=0, max_iter=30, max_teleports=12, rounds=5,
                   work_points=12000, surface_fn=None, progress=None):
    """Variational fit of ``count`` spheres covering ``points (P, 3)``; OV measured on ``solid``.

    The OV always uses all of ``solid.interior``, so a region's spheres may overlap neighbouring regions
    at no cost. ``surface_fn(n, rng)`` (optional) samples the surface for the final gap-covering pass.
    Returns ``(centers (S, 3), radii (S,), labels (P,), history)``.
    """
    points = np.asarray(points, float)
    if count < 1:
        raise InvalidGeometryError("the sphere count must be at least 1")
    if len(points) < count:
        raise InvalidGeometryError("cannot fit %d spheres to %d samples" % (count, len(points)))
    rng = np.random.default_rng(seed)
    all_points = points
    if len(points) > work_points:
        # iterate on a random subset; the rest is covered at the end by one assignment over every sample
        points = points[np.sort(rng.choice(len(points), work_points, replace=False))]
    fitter = VariationalFitter(solid, points, rounds=rounds)
    # farthest-point seeds over the cover samples start spheres at the extremities (ears, fingers)
    seeds_from = points
    centers = _initial_centers(seeds_from, count, rng)
    ext = float(np.linalg.norm(np.ptp(points, axis=0))) or solid.h
    steps = np.full(count, max(0.25 * ext / max(count, 1) ** (1 / 3.0), solid.h))
    c, r, lab, sov, steps, hist = fitter.lloyd(centers, steps, max_iter=max_iter, progress=progress)
    outside = _outside_lattice(solid)
    tov = _union_outside(outside, c, r)
    if count >= 2:
        tries = 0
        while tries < max_teleports:
            order, worst_list = fitter.teleport_candidates(c, r, lab)
            pairs = [(int(d), int(w)) for w in worst_list[:2] for d in order[:3] if d != w]
            improved = False
            for delete, worst in pairs:
                if tries >= max_teleports:
                    break
                c2 = fitter.split(c, r, lab, worst, delete)
                if c2 is None:
                    continue
                tries += 1
                st = steps.copy()
                st[[worst, delete]] = max(solid.h, 0.25 * r[worst])
                r0 = r.copy()
                r0[[worst, delete]] = 0.0  # the two new spheres start empty; the others keep their size
                c3, r3, lab3, sov3, st3, h3 = fitter.lloyd(c2, st, max_iter=max_iter, progress=progress,
                                                           radii0=r0)
                hist.extend(h3)
                # Lloyd lowers the summed OV; a teleport is kept when the union's OV (the measure that
                # matters for shadows) falls too
                tov3 = _union_outside(outside, c3, r3)
                if sov3 < sov * (1.0 - 1e-4) and tov3 < tov:
                    c, r, lab, sov, steps, tov = c3, r3, lab3, sov3, st3, tov3
                    improved = True
                    break
            if not improved:
                break
    full = VariationalFitter(solid, all_points)
    lab, r, c = full.assign(c, r)
    if surface_fn is not None:
        c, r = cover_gaps(solid, c, r, surface_fn, rng)
    return c, r, lab, hist


def cover_gaps(solid, centers, radii, surface_fn, rng, rounds=3, n=30000):
    """Grow spheres over fresh dense surface samples that fall in the slivers between spheres.

    ``surface_fn(n, rng) -> (n, 3)`` samples the region's surface; each uncovered sample goes to the
    sphere whose outside volume grows least. Radii never shrink, so coverage only improves.
    """
    from .sphere_metrics import in_union
    radii = radii.copy()
    for _ in range(rounds):
        p = surface_fn(n, rng)
        miss = p[~in_union(p, centers, radii)]
        if len(miss) == 0:
            break
        fitter = VariationalFitter(solid, miss)
        d = np.sqrt(_sq_dist(centers, miss))
        table, step = fitter._ov_tables(centers, float(d.max()) + solid.h)
        S = len(centers)
        base = fitter._lookup(table, step, np.arange(S), radii)
        grown = fitter._lookup(table, step, np.broadcast_to(np.arange(S)[:, None], d.shape),
                               np.maximum(radii[:, None], d))
        lab = np.argmin(np.maximum(grown - base[:, None], 0.0) + 1e-6 * fitter.cell_vol * d / solid.h, axis=0)
        np.maximum.at(radii, lab, d[lab, np.arange(len(lab))] * (1.0 + 1e-9))
    return centers, radii


def kmeans_sphere_set(solid, points, count, seed=0, cells=None, iterations=30):
    """Baseline: k-means (k-means++ seeding) of the inside cells, each sphere grown over its cluster.

    Every cover sample goes to its nearest centre; radius = max distance. Returns ``(centers, radii, labels)``.
    """
    x = np.asarray(solid.interior if cells is None else cells, float)
    if len(x) < count:
        raise InvalidGeometryError("cannot fit %d spheres to %d inside samples" % (count, len(x)))
    c = _kmeans(x, count, np.random.default_rng(seed), iterations)
    points = np.asarray(points, float)
    d2 = _sq_dist(c, points)
    lab = np.argmin(d2, axis=0)
    r = np.zeros(count)
    np.maximum.at(r, lab, np.sqrt(d2[lab, np.arange(len(lab))]))
    return c, r, lab


def _prepare(vertices, triangles, count, solid, seed, target_cells):
    v, t = check_mesh(vertices, triangles)
    count = int(count)
    if count < 1:
        raise InvalidGeometryError("the sphere count must be at least 1")
    n_vert = len(np.unique(t))
    if count > n_vert:
        raise InvalidGeometryError("%d spheres requested but the mesh has only %d vertices; "
                                   "use at most %d" % (count, n_vert, n_vert))
    if solid is None:
        solid = build_solid(v, t, target_cells=target_cells, seed=seed)
    pts = cover_points(solid, v[np.unique(t)], rng=np.random.default_rng(seed))
    return v, t, count, solid, pts


def fit_spheres(vertices, triangles, count, seed=0, solid=None, target_cells=20000, max_teleports=12,
                progress=None):
    """Fit ``count`` bounding spheres to a mesh (Wang et al. 2006): a :class:`SphereFit`.

    ``errors`` (from the fit's own grid; see :func:`sphere_metrics.grid_errors`): ``outside_volume``
    (union of spheres outside the mesh / mesh volume), ``uncovered`` (fraction of the mesh volume
    outside every sphere), ``mean_protrusion`` / ``max_protrusion`` (how far sphere surfaces stick out
    of the mesh, in mesh units), ``solid_method``. Raises :class:`InvalidGeometryError` on bad input.
    """
    import time
    t0 = time.perf_counter()
    v, t, count, solid, pts = _prepare(vertices, triangles, count, solid, seed, target_cells)
    c, r, lab, hist = fit_sphere_set(solid, pts, count, seed=seed, max_teleports=max_teleports,
                                     surface_fn=surface_sampler(v, t), progress=progress)
    seconds = time.perf_counter() - t0
    return SphereFit(c, r, grid_errors(solid, c, r), lab, hist, seconds)


def kmeans_baseline(vertices, triangles, count, seed=0, solid=None, target_cells=20000):
    """The simple baseline with :func:`fit_spheres`'s output: k-means of inside samples, grown to cover."""
    import time
    t0 = time.perf_counter()
    v, t, count, solid, pts = _prepare(vertices, triangles, count, solid, seed, target_cells)
    c, r, lab = kmeans_sphere_set(solid, pts, count, seed=seed)
    seconds = time.perf_counter() - t0
    return SphereFit(c, r, grid_errors(solid, c, r), lab, [], seconds)
