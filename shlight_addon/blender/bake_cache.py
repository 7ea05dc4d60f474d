"""Cached visibility-bake stale checks for drawing (panels and the viewport's status lines).

:func:`prt_storage.bake_status` hashes the mesh's coordinates and topology to tell a stale bake; a panel
that did this on every redraw would read every vertex of every receiver each time. Here the hash is kept
per (object, bake mode) with the mesh it was taken of and, for Scene bakes, the world matrix (16 floats,
compared on every call), and dropped when a ``depsgraph_update_post`` reports a geometry update of the
object or its mesh (edits, modifiers), on file load and on undo / redo.
"""
import bpy
import numpy as np

from . import app_handlers, prt_storage

#: (object session_uid, mode) -> (mesh session_uid, matrix bytes or b"", hash)
_hashes = {}


def _matrix_bytes(obj, mode):
    if mode != "SCENE":
        return b""
    return np.array([list(row) for row in obj.matrix_world], dtype=np.float32).tobytes()


def geometry_hash(obj, mode):
    """:func:`prt_storage.geometry_hash`, computed again only after an edit (or a move, in Scene mode)."""
    key = (obj.session_uid, mode)
    matrix = _matrix_bytes(obj, mode)
    hit = _hashes.get(key)
    if hit is not None and hit[0] == obj.data.session_uid and hit[1] == matrix:
        return hit[2]
    digest = prt_storage.geometry_hash(obj, mode)
    _hashes[key] = (obj.data.session_uid, matrix, digest)
    return digest


def bake_status(obj, scene_order=None):
    """:func:`prt_storage.bake_status` with the cached hash: cheap enough for every redraw."""
    return prt_storage.bake_status(obj, scene_order, hash_fn=geometry_hash)


def forget(session_uids):
    """Drop the hashes of the objects, or of the objects using the meshes, with these ``session_uid``."""
    uids = set(session_uids)
    for key in [k for k, v in _hashes.items() if k[0] in uids or v[0] in uids]:
        del _hashes[key]


def clear():
    _hashes.clear()


@bpy.app.handlers.persistent
def shl_bake_cache_depsgraph_update(_scene, depsgraph=None):
    if not _hashes or depsgraph is None:
        return
    uids = app_handlers.geometry_updated(depsgraph)
    if uids:
        forget(uids)


@bpy.app.handlers.persistent
def shl_bake_cache_reset(*_args):
    clear()


classes = ()     # handlers only (register_extra)

_HANDLERS = (("depsgraph_update_post", shl_bake_cache_depsgraph_update), ("load_post", shl_bake_cache_reset),
             ("undo_post", shl_bake_cache_reset), ("redo_post", shl_bake_cache_reset))


def register_extra():
    app_handlers.add(_HANDLERS)


def unregister_extra():
    app_handlers.remove(_HANDLERS)
    clear()
