"""Probe-grid storage on SH Volume empties (ID properties, saved in the .blend).

One ID property group ``obj["shl_volume"]`` per baked empty:

* ``coeffs``: float32 array, ``nx*ny*nz*K`` values, C order of ``(nx, ny, nz, K)``;
* ``valid``: int array ``nx*ny*nz`` (1 valid, 0 inside geometry);
* ``fill``: int array ``nx*ny*nz``, flat index of each probe's nearest valid probe (absent if none is valid);
* ``resolution`` (3 ints), ``order``, ``rays``, ``seed``;
* ``matrix``: the empty's ``matrix_world`` at bake time, 16 floats row-major (box-to-world, box = [-1, 1]^3);
* ``baked_at`` (ISO time), ``seconds``, ``invalid`` (count).

The probes belong where they were baked: :func:`read_grid` uses the stored matrix; when the empty has
been moved, rotated or scaled since, :func:`grid_status` reports the bake as stale.
"""
import numpy as np

from ..bake.probe_volume import ProbeGrid
from ..errors import BakeDataError
from ..sh.basis import sh_count
from .scene_arrays import matrix_to_numpy

KEY = "shl_volume"
#: matrix entries may drift this much (relative to the box size) before a bake counts as stale
STALE_TOLERANCE = 1e-5


def is_volume(obj):
    return obj is not None and obj.type == "EMPTY" and obj.shlight.kind == "VOLUME"


def write_grid(empty, grid, **meta):
    """Store ``grid`` (a :class:`ProbeGrid`) on ``empty``, replacing any earlier bake; ``meta`` adds scalars."""
    data = {
        "coeffs": np.ascontiguousarray(grid.coeffs, dtype=np.float32).reshape(-1),
        "valid": np.ascontiguousarray(grid.valid, dtype=np.int32).reshape(-1),
        "resolution": np.asarray(grid.resolution, dtype=np.int32),
        "order": int(grid.order),
        "matrix": np.asarray(grid.matrix, dtype=np.float64).reshape(-1),
        "invalid": int((~grid.valid).sum()),
    }
    if grid.valid.any():
        data["fill"] = np.asarray(grid.nearest_valid(), dtype=np.int32)
    for key, value in meta.items():
        data[key] = value
    # replace, never assign into: bpy copies a numpy array *into* an existing ID array of the same type
    # and keeps the old length
    clear_grid(empty)
    empty[KEY] = data


def clear_grid(empty):
    if KEY in empty.keys():
        del empty[KEY]


def _stored(empty):
    return empty.get(KEY) if empty is not None else None


def read_grid(empty):
    """The :class:`ProbeGrid` baked on ``empty`` (at its bake-time matrix), or None when missing or damaged."""
    data = _stored(empty)
    if data is None:
        return None
    try:
        res = np.frombuffer(memoryview(data["resolution"]), dtype=np.int32).astype(np.int64)
        order = int(data["order"])
        coeffs = np.frombuffer(memoryview(data["coeffs"]), dtype=np.float32)
        valid = np.frombuffer(memoryview(data["valid"]), dtype=np.int32) != 0
        matrix = np.frombuffer(memoryview(data["matrix"]), dtype=np.float64).reshape(4, 4)
        fill = None
        if "fill" in data.keys():
            fill = np.frombuffer(memoryview(data["fill"]), dtype=np.int32).astype(np.int64)
        grid = ProbeGrid(matrix.copy(), res, order, coeffs.copy(), valid.copy(), name=empty.name,
                         fill_index=fill)
        if grid.valid.any():
            grid.nearest_valid()  # validates the stored index
        return grid
    except (KeyError, TypeError, ValueError, BakeDataError):
        return None


def matrix_moved(stored, current):
    """True when two box-to-world matrices differ by more than :data:`STALE_TOLERANCE` of the box size."""
    stored, current = np.asarray(stored, float), np.asarray(current, float)
    scale = max(float(np.abs(stored[:3, :3]).max()), float(np.abs(stored[:3, 3]).max()), 1e-6)
    return bool(np.abs(stored - current).max() > STALE_TOLERANCE * scale)


def grid_status(empty, order=None):
    """``(ok, message)`` for the panel and the shader: missing, damaged, stale (moved), or order too low."""
    if not is_volume(empty):
        return False, "not an SH volume"
    data = _stored(empty)
    if data is None:
        return False, "not baked"
    grid = read_grid(empty)
    if grid is None:
        return False, "bake data is damaged; bake again"
    if matrix_moved(grid.matrix, matrix_to_numpy(empty.matrix_world)):
        return False, "stale: moved, rotated or scaled since the bake; bake again"
    if order is not None and grid.order < int(order):
        return False, "baked at order %d, order %d needed; bake again" % (grid.order, int(order))
    nx, ny, nz = (int(n) for n in grid.resolution)
    invalid = int((~grid.valid).sum())
    msg = "baked: %dx%dx%d probes, order %d (K=%d)" % (nx, ny, nz, grid.order, sh_count(grid.order))
    if "rays" in data.keys():
        msg += ", %d rays" % int(data["rays"])
    if invalid:
        msg += ", %d inside geometry" % invalid
    return True, msg


def volume_objects(scene):
    """All SH Volume empties of ``scene``."""
    return [obj for obj in scene.objects if is_volume(obj)]


def scene_grids(scene, order=None):
    """Baked, non-stale grids of every SH Volume empty in ``scene`` (list of :class:`ProbeGrid`)."""
    out = []
    for obj in volume_objects(scene):
        ok, _ = grid_status(obj, order)
        if ok:
            out.append(read_grid(obj))
    return out
