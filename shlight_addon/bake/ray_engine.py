"""The one ray engine of shlight: an Embree (``embreex``) scene built once, queried in threaded batches.

Every bake (PRT vertices, probe volumes, tests' ground truth) goes through :class:`RayScene`.

Conventions:
* Geometry: ``vertices (V, 3)`` and triangle ``faces (F, 3)`` in one space (world space for scene bakes,
  object space for self bakes). Triangles are counter-clockwise seen from their front side; Embree's
  geometric normal ``Ng`` then points to the front, so a ray with ``dot(dir, Ng) > 0`` hit a back face.
* Rays: ``origins (N, 3)``, unit ``dirs (N, 3)``; float32 is used inside Embree.
* embreex releases the GIL inside ``run``: batches go to a shared thread pool (all cores).
* embreex is imported lazily; :func:`embree_status` tells the UI whether baking is possible and why not.
"""
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import numpy as np

from ..errors import InvalidGeometryError, MissingDependencyError

#: rays per batch handed to one Embree call (large enough to amortise Python, small enough to bound memory)
DEFAULT_BATCH = 1 << 16

_pool = None
_embree_state = None  # (ok: bool, message: str, modules or None)


def thread_count():
    """Worker threads used by ray batches: all cores (at least 1)."""
    return max(1, os.cpu_count() or 1)


def thread_pool():
    """The shared worker pool (created on first use, lives for the process)."""
    global _pool
    if _pool is None:
        _pool = ThreadPoolExecutor(max_workers=thread_count(), thread_name_prefix="shlight-rays")
    return _pool


@lru_cache(maxsize=None)
def _openblas():
    """``(get, set)`` of numpy's OpenBLAS thread count, or None when not found (looked up once)."""
    try:
        import ctypes
        import glob
        libs = os.path.join(os.path.dirname(np.__file__) + ".libs", "libopenblas*")
        for path in glob.glob(libs):
            lib = ctypes.CDLL(path)
            for suffix in ("64_", ""):
                get = getattr(lib, "openblas_get_num_threads" + suffix, None)
                put = getattr(lib, "openblas_set_num_threads" + suffix, None)
                if get is not None and put is not None:
                    put.argtypes = [ctypes.c_int]
                    return get, put
    except Exception:
        pass
    return None


class single_threaded_blas:
    """Context manager: numpy's OpenBLAS uses one thread inside (restored on exit; no-op if not found).

    The bake workers already keep every core busy; a BLAS call that spawns its own threads inside a
    worker oversubscribes them (measured on the bunny bake core: 0.88 -> 0.93 of raw Embree throughput).
    Process-wide while active, so it is held only for the duration of a bake. Holders may overlap (two
    bakes driven from two threads, or generators stepped in turn): the first to enter saves the thread
    count, the last to leave restores it.
    """
    _lock = threading.Lock()
    _holders = 0
    _saved = None

    def __enter__(self):
        blas = _openblas()
        if blas is None:
            return self
        cls = type(self)
        with cls._lock:
            if cls._holders == 0:
                cls._saved = int(blas[0]())
                blas[1](1)
            cls._holders += 1
        return self

    def __exit__(self, *exc):
        blas = _openblas()
        if blas is None:
            return False
        cls = type(self)
        with cls._lock:
            cls._holders -= 1
            if cls._holders == 0 and cls._saved is not None:
                blas[1](cls._saved)
                cls._saved = None
        return False


def embree_status():
    """``(ok, message)``: whether embreex imported, and a plain message for the panel if it did not."""
    ok, message, _ = _load_embree()
    return ok, message


def _load_embree():
    global _embree_state
    if _embree_state is None:
        try:
            from embreex import rtcore, rtcore_scene
            from embreex.mesh_construction import TriangleMesh
            _embree_state = (True, "Embree ray tracing available", (rtcore_scene, TriangleMesh, rtcore))
        except Exception as exc:  # ImportError, or OSError from a wheel built for another system
            _embree_state = (False, "Baking unavailable: the embreex ray tracer failed to load (%s). "
                             "Install shlight's build for this platform (embreex wheels exist for "
                             "Linux x64 glibc>=2.28, Windows x64, macOS 13+)." % exc, None)
    return _embree_state


def require_embree():
    """Return ``(rtcore_scene, TriangleMesh)`` or raise :class:`MissingDependencyError`."""
    return _require_modules()[:2]


def _require_modules():
    ok, message, modules = _load_embree()
    if not ok:
        raise MissingDependencyError(message)
    return modules


# -- direct geometry upload -------------------------------------------------------------------------
#: Upload scene geometry straight into Embree's own buffers (one memcpy each) instead of through
#: embreex's ``TriangleMesh``, which copies element by element with Python-level indexing while holding
#: the GIL (~35 ms for the bunny's 35k vertices / 69k triangles, the largest fixed cost of a bake).
#: Used only when the Embree library embreex loaded is found and the layout checks of
#: :func:`_embree_handles` pass; otherwise (or with ``RayScene(direct_upload=False)``) ``TriangleMesh`` is used.

_RTC_GEOMETRY_TYPE_TRIANGLE, _RTC_BUFFER_TYPE_INDEX, _RTC_BUFFER_TYPE_VERTEX = 0, 0, 1
_RTC_FORMAT_UINT3, _RTC_FORMAT_FLOAT3 = 0x5003, 0x9003  # embree4/rtcore_common.h
_RTC_DEVICE_PROPERTY_VERSION = 0


@lru_cache(maxsize=None)
def _embree_api():
    """ctypes bindings of the Embree library embreex itself uses, or None (looked up once).

    That is the ``libembree4`` in embreex's own ``embreex.libs`` folder, and only if it is already
    mapped (``/proc/self/maps``: no second copy is loaded) and no other Embree (Blender bundles one)
    provides the same symbols in the global scope, where embreex's calls could bind to it instead.
    """
    try:
        import ctypes
        import embreex
        libs = os.path.realpath(os.path.dirname(embreex.__file__)) + ".libs" + os.sep
        with open("/proc/self/maps") as maps:
            paths = {line.split()[-1] for line in maps if "libembree4" in line}
        paths = [p for p in paths if os.path.realpath(p).startswith(libs) and os.path.isfile(p)]
        lib = ctypes.CDLL(paths[0]) if len(paths) == 1 else None
        if lib is not None:
            try:
                public = ctypes.cast(ctypes.CDLL(None).rtcNewGeometry, ctypes.c_void_p).value
            except AttributeError:
                public = None
            if public is not None and public != ctypes.cast(lib.rtcNewGeometry, ctypes.c_void_p).value:
                lib = None
        if lib is not None:
            vp, sz = ctypes.c_void_p, ctypes.c_size_t
            sig = {"rtcNewGeometry": (vp, [vp, ctypes.c_int]),
                   "rtcSetNewGeometryBuffer": (vp, [vp, ctypes.c_int, ctypes.c_uint, ctypes.c_int, sz, sz]),
                   "rtcCommitGeometry": (None, [vp]), "rtcAttachGeometry": (ctypes.c_uint, [vp, vp]),
                   "rtcReleaseGeometry": (None, [vp]), "rtcGetDeviceError": (ctypes.c_int, [vp]),
                   "rtcGetDeviceProperty": (ctypes.c_ssize_t, [vp, ctypes.c_int]),
                   "rtcGetSceneDevice": (vp, [vp]), "rtcReleaseDevice": (None, [vp])}
            for name, (res, args) in sig.items():
                fn = getattr(lib, name)
                fn.restype, fn.argtypes = res, args
            return lib
    except Exception:
        pass
    return None


def _embree_handles(scene, device, rtcore_scene, rtcore):
    """``(RTCScene, RTCDevice)`` handles inside embreex's objects, or None if the layout is not the known one.

    embreex keeps them in Cython struct fields (``EmbreeScene {RTCScene scene_i; int is_committed;
    EmbreeDevice device}``, ``EmbreeDevice {RTCDevice device}``) after the 16-byte object header. Checked
    before any handle is used: the struct sizes, the device object's address in the scene, the
    ``is_committed`` field moving with the attribute, then Embree itself: the device reports a version
    4.x and the scene belongs to that device.
    """
    import ctypes
    api = _embree_api()
    if api is None or type(scene) is not rtcore_scene.EmbreeScene or type(device) is not rtcore.EmbreeDevice:
        return None
    if rtcore_scene.EmbreeScene.__basicsize__ != 40 or rtcore.EmbreeDevice.__basicsize__ != 24:
        return None
    words = (ctypes.c_uint64 * 5).from_address(id(scene))
    if words[4] != id(device):
        return None
    saved = scene.is_committed
    try:
        scene.is_committed = 0x5A17
        if words[3] & 0xFFFFFFFF != 0x5A17:
            return None
    finally:
        scene.is_committed = saved
    scene_h = words[2]
    device_h = ctypes.c_uint64.from_address(id(device) + 16).value
    if not scene_h or not device_h:
        return None
    if not 40000 <= api.rtcGetDeviceProperty(device_h, _RTC_DEVICE_PROPERTY_VERSION) < 50000:
        return None
    owner = api.rtcGetSceneDevice(scene_h)
    if owner:
        api.rtcReleaseDevice(owner)  # rtcGetSceneDevice retains it
    if owner != device_h or api.rtcGetDeviceError(device_h) != 0:
        return None
    return scene_h, device_h


def _upload_triangles(scene_h, device_h, vertices, faces):
    """One triangle geometry from ``vertices (V, 3) float32`` and ``faces (F, 3) int32``; True if attached."""
    import ctypes
    api = _embree_api()
    v4 = np.zeros((len(vertices), 4), dtype=np.float32)  # embreex's layout: 16-byte vertex stride
    v4[:, :3] = vertices
    tri = np.ascontiguousarray(faces, dtype=np.int32)
    geom = api.rtcNewGeometry(device_h, _RTC_GEOMETRY_TYPE_TRIANGLE)
    if not geom:
        return False
    try:
        vb = api.rtcSetNewGeometryBuffer(geom, _RTC_BUFFER_TYPE_VERTEX, 0, _RTC_FORMAT_FLOAT3, 16, len(v4))
        ib = api.rtcSetNewGeometryBuffer(geom, _RTC_BUFFER_TYPE_INDEX, 0, _RTC_FORMAT_UINT3, 12, len(tri))
        if not vb or not ib or api.rtcGetDeviceError(device_h) != 0:
            return False
        ctypes.memmove(vb, v4.ctypes.data, v4.nbytes)
        ctypes.memmove(ib, tri.ctypes.data, tri.nbytes)
        api.rtcCommitGeometry(geom)
        if api.rtcGetDeviceError(device_h) != 0:
            return False
        api.rtcAttachGeometry(scene_h, geom)
        return api.rtcGetDeviceError(device_h) == 0
    finally:
        api.rtcReleaseGeometry(geom)  # the scene holds its own reference once attached


def validate_mesh(vertices, faces, what="mesh"):
    """Check and convert triangle geometry; raises :class:`InvalidGeometryError` with a plain message.

    Returns ``(vertices float64 (V,3), faces int64 (F,3), keep (F,) bool)`` where ``keep`` drops
    zero-area and out-of-range triangles (they cannot be hit and would only confuse normals).
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if f.shape[0] == 0:
        raise InvalidGeometryError("%s has no faces" % what)
    if not np.all(np.isfinite(v)):
        bad = int((~np.isfinite(v).all(axis=1)).sum())
        raise InvalidGeometryError("%s has %d vertices with NaN or infinite coordinates" % (what, bad))
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InvalidGeometryError("%s has face indices outside its vertex list" % what)
    # |e1 x e2|^2 by coordinate columns (~8x faster than row gathers + np.cross + norm)
    x, y, z = np.ascontiguousarray(v.T)
    i0, i1, i2 = np.ascontiguousarray(f.T)
    ax, ay, az = x[i0], y[i0], z[i0]
    e1x, e1y, e1z = x[i1] - ax, y[i1] - ay, z[i1] - az
    e2x, e2y, e2z = x[i2] - ax, y[i2] - ay, z[i2] - az
    cx = e1y * e2z - e1z * e2y
    cy = e1z * e2x - e1x * e2z
    cz = e1x * e2y - e1y * e2x
    area2_sq = cx * cx + cy * cy + cz * cz
    # per-column reductions: axis-0 reductions of a (V, 3) array are ~20x slower
    scale = max(float(c.max() - c.min()) for c in (x, y, z)) if v.shape[0] else 0.0
    keep = area2_sq > (1e-12 * max(scale, 1e-30) ** 2) ** 2
    if not keep.any():
        raise InvalidGeometryError("%s has only zero-area faces" % what)
    return v, f, keep


def _rays32(a):
    """``(N, 3) float32`` for Embree: float32 2-D input as it is (any strides), anything else converted."""
    a = np.asarray(a)
    if a.dtype != np.float32 or a.ndim != 2 or a.shape[1:] != (3,):
        a = np.ascontiguousarray(a, dtype=np.float32).reshape(-1, 3)
    return a


class RayScene:
    """An Embree scene over one triangle soup, with threaded batch queries.

    vertices ``(V, 3)``, faces ``(F, 3)`` int. Zero-area triangles are dropped. ``primitive_ids``
    returned by :meth:`intersect` index the *input* ``faces``. ``checked=True``: the caller has run
    :func:`validate_mesh` on this geometry (or on each of its parts) already; the zero-area pass is
    skipped and such triangles stay in the scene (Embree never reports a hit on them).
    ``commit=False`` defers the BVH build to :meth:`commit` (or the first query). ``direct_upload=False``
    always goes through embreex's ``TriangleMesh`` (the same scene, ~35 ms slower on the bunny).
    """

    def __init__(self, vertices, faces, batch=DEFAULT_BATCH, commit=True, checked=False, direct_upload=True):
        rtcore_scene, TriangleMesh, rtcore = _require_modules()
        if checked:
            v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
            f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
            if f.shape[0] == 0:
                raise InvalidGeometryError("caster geometry has no faces")
            self.face_index = np.arange(f.shape[0])
        else:
            v, f, keep = validate_mesh(vertices, faces, "caster geometry")
            self.face_index = np.nonzero(keep)[0]
            f = f[keep]
        self.vertices = v.astype(np.float32)
        self.faces = f.astype(np.int32)
        self.batch = int(batch)
        used = np.zeros(v.shape[0], dtype=bool)  # bounds of the vertices that triangles use
        used[f.ravel()] = True
        cols = np.ascontiguousarray((v if used.all() else v[used]).T)  # per-column reductions (fast)
        lo, hi = cols.min(axis=1), cols.max(axis=1)
        self.bounds = np.stack([lo, hi])
        #: scene size (bounding-box diagonal) in the geometry's units; epsilons scale with it
        self.size = float(np.linalg.norm(hi - lo)) or 1.0
        self._device = rtcore.EmbreeDevice()
        self._scene = rtcore_scene.EmbreeScene(self._device)
        #: how the geometry reached Embree: "direct" (:func:`_upload_triangles`) or "embreex" (TriangleMesh)
        self.upload = "embreex"
        handles = _embree_handles(self._scene, self._device, rtcore_scene, rtcore) if direct_upload else None
        if handles is not None and _upload_triangles(*handles, self.vertices, self.faces):
            self.upload = "direct"
        else:
            self._scene = rtcore_scene.EmbreeScene(self._device)  # nothing half-attached is kept
            TriangleMesh(self._scene, self.vertices, self.faces)
        self.n_triangles = int(f.shape[0])
        self._commit_lock = threading.Lock()
        self.committed = False
        if commit:
            self.commit()

    def commit(self):
        """Build Embree's BVH now (idempotent, thread-safe; every query does it first if needed).

        embreex builds the BVH (rtcCommitScene, one thread, without the GIL) lazily inside the first
        ``run``; two threads making that first call at once would commit concurrently, which Embree does
        not allow, hence the lock. ``RayScene(..., commit=False)`` leaves it to a worker thread so that
        the caller can prepare rays meanwhile.
        """
        if self.committed:
            return
        with self._commit_lock:
            if not self.committed:
                self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32),
                                query="OCCLUDED")
                self.committed = True

    def ray_epsilon(self):
        """Origin offset along the normal that avoids self-intersection acne (relative to scene size)."""
        return 1e-5 * self.size

    # -- single-thread kernels (run inside worker threads) -------------------------------------
    def occluded_batch(self, origins, dirs, tfar=None):
        """Occlusion of one batch in the calling thread: ``(N,) bool``, True where something is hit.

        float32 ``(N, 3)`` inputs go to Embree as they are, any row stride (no copy); others are converted.
        """
        o, d = _rays32(origins), _rays32(dirs)
        if not self.committed:
            self.commit()
        if o.shape[0] == 0:
            return np.zeros(0, dtype=bool)
        if tfar is None:
            res = self._scene.run(o, d, query="OCCLUDED")
        else:
            dist = np.ascontiguousarray(np.broadcast_to(tfar, (o.shape[0],)), dtype=np.float32)
            res = self._scene.run(o, d, dists=dist, query="OCCLUDED")
        return np.asarray(res) != -1

    def intersect_batch(self, origins, dirs):
        """First hits of one batch: ``(prim (N,) int64, -1 = miss; t (N,) float; backface (N,) bool)``."""
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        if not self.committed:
            self.commit()
        if o.shape[0] == 0:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool)
        r = self._scene.run(o, d, output=1)
        prim = np.asarray(r["primID"]).astype(np.int64)
        hit = prim >= 0
        t = np.where(hit, np.asarray(r["tfar"], dtype=np.float64), np.inf)
        back = hit & (np.einsum("ij,ij->i", np.asarray(r["Ng"], dtype=np.float64), d) > 0.0)
        prim_out = np.where(hit, self.face_index[np.maximum(prim, 0)], -1)
        return prim_out, t, back

    def first_hits_batch(self, origins, dirs):
        """First hits of one batch in Embree's own terms: ``(prim (N,) int32, tfar (N,) float32, backface (N,)
        bool)``. ``prim`` indexes :attr:`faces` (Embree's faces; ``face_index[prim]`` is the input face), -1 on a
        miss, where ``tfar`` is Embree's far limit (1e37); a back face is ``dot(Ng, dir) > 0`` in float32.
        float32 ``(N, 3)`` inputs go to Embree as they are, any row stride (no copy).
        """
        o, d = _rays32(origins), _rays32(dirs)
        if not self.committed:
            self.commit()
        if o.shape[0] == 0:
            return np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, bool)
        r = self._scene.run(o, d, output=1)
        ng = np.asarray(r["Ng"])
        back = (ng[:, 0] * d[:, 0] + ng[:, 1] * d[:, 1] + ng[:, 2] * d[:, 2]) > 0.0    # Ng = 0 on a miss
        return np.asarray(r["primID"]), np.asarray(r["tfar"]), back

    def hit_backface_batch(self, origins, dirs):
        """First hits of one batch, classified only: ``(hit (N,) bool, backface (N,) bool)``.

        The lean form of :meth:`intersect_batch` (same Embree query, no distances or face ids, float32
        arithmetic) for bakes that need visibility plus the inside-geometry test (probe volumes).
        """
        o = np.ascontiguousarray(origins, dtype=np.float32)
        d = np.ascontiguousarray(dirs, dtype=np.float32)
        if not self.committed:
            self.commit()
        if o.shape[0] == 0:
            return np.zeros(0, bool), np.zeros(0, bool)
        r = self._scene.run(o, d, output=1)
        hit = np.asarray(r["primID"]) >= 0
        ng = np.asarray(r["Ng"])
        back = (ng[:, 0] * d[:, 0] + ng[:, 1] * d[:, 1] + ng[:, 2] * d[:, 2]) > 0.0  # 2x einsum's speed here
        back &= hit
        return hit, back

    # -- threaded front ends --------------------------------------------------------------------
    def occluded(self, origins, dirs, tfar=None):
        """``(N,) bool`` occlusion for any number of rays, split into batches over all cores."""
        n = len(origins)
        slices = [slice(i, min(i + self.batch, n)) for i in range(0, n, self.batch)]
        tf = None if tfar is None else np.broadcast_to(np.asarray(tfar, np.float32), (n,))
        parts = thread_pool().map(
            lambda s: self.occluded_batch(origins[s], dirs[s], None if tf is None else tf[s]), slices)
        out = list(parts)
        return np.concatenate(out) if out else np.zeros(0, bool)

    def intersect(self, origins, dirs):
        """First hits for any number of rays (threaded): ``(prim, t, backface)`` as :meth:`intersect_batch`."""
        n = len(origins)
        slices = [slice(i, min(i + self.batch, n)) for i in range(0, n, self.batch)]
        parts = list(thread_pool().map(lambda s: self.intersect_batch(origins[s], dirs[s]), slices))
        if not parts:
            return np.zeros(0, np.int64), np.zeros(0), np.zeros(0, bool)
        return tuple(np.concatenate([p[k] for p in parts]) for k in range(3))
