"""Contacts and refined instances: the parts of the refined bake (``prt_refined``) that decide after a per-vertex
bake (Contacts) or place a source by an instance's matrix.

* Contacts (``Scene.shl_refine.contacts``): a mesh with no edge over Max Edge is gathered with a targeted
  :class:`.prt_refined.RefineSource` (``rec.contact_source``); after its per-vertex bake, :func:`refine_contacts`
  bakes its corner-split mesh again refined only at the faces with a buried or contact corner
  (:func:`contact_seeds`; ``refine.refine_steps(seeds=)``), or keeps the per-vertex bake when nothing splits.
* Instances (:func:`gather_instance`, :func:`make_instance_copies`): a Static mesh instance is refined by the same
  rules as an object, its copy held by its entry in ``instance_storage``.
"""
import bpy
import numpy as np

from . import prt_storage
from .prt_refined import SUFFIX, bake_receiver, gather_source, make_copy, mark_receiver, scale_problem


def gather_instance(rec, depsgraph, options, problems, scale=1.0):
    """:func:`.prt_refined.gather_receiver` for the receiver ``rec`` of one Static mesh instance (``rec.instance`` = (instancer,
    key, source name); ``rec.evaluated.matrix`` its world matrix): the source object's evaluated mesh placed by
    the instance's matrix is refined by the same rule as an object's, so an instance shades as the same geometry
    as an object does. Instances of geometry without a source object stay per vertex. Returns ``rec``."""
    src_obj = bpy.data.objects.get(rec.instance[2])
    if options is None or src_obj is None or src_obj.type != "MESH":
        return rec
    src = gather_source(src_obj, depsgraph, "SCENE", options, matrix=rec.evaluated.matrix)
    if src is None or len(src.points) == 0:
        return rec
    problem = scale_problem(rec.object_name, src, options, scale)
    if problem:
        problems.append(problem)
        return rec
    mark_receiver(rec, src, src_obj)
    return rec


def make_instance_copies(recs, meta_of):
    """Refined copies of the instance receivers ``recs`` with a finished refined bake: ``{id(rec): copy}`` (named
    ``<mesh>.shl_refined <instancer>``; ``meta_of(rec, source object)`` their meta); all are removed again when one
    fails. A copy is referenced only by its instance's entry (``instance_storage``)."""
    copies = {}
    try:
        for rec in recs:
            if rec.refined is None:
                continue
            src_obj = bpy.data.objects[rec.instance[2]]
            copy = make_copy(src_obj, rec.refine, rec.refined, meta_of(rec, src_obj))
            copy.name = "%s%s %s" % (src_obj.data.name, SUFFIX, rec.instance[0])
            copy[prt_storage.META_KEY]["source_vertices"] = int(rec.n_vertices)
            copies[id(rec)] = copy
    except Exception:
        for copy in copies.values():
            bpy.data.meshes.remove(copy)
        raise
    return copies


def contact_seeds(bake):
    """``(V,)`` the vertices of a finished per-vertex :class:`..bake.two_sided.TwoSidedBake` with a side that starts
    inside other geometry or against it (buried or contact sides; not the inner sides of a closed mesh, which
    look into the mesh itself and are never seen): where :func:`refine_contacts` starts."""
    buried = ~np.stack([np.asarray(bake.front_ok, bool), np.asarray(bake.back_ok, bool)])
    if bake.inside is not None:
        buried &= ~np.asarray(bake.inside, bool)
    seeds = buried.any(axis=0)
    if bake.contact is not None:
        seeds = seeds | np.asarray(bake.contact, bool).any(axis=0)
    return seeds


def refine_contacts(rec, vertex_bake, ray_scene, order, rays, seed, pool, closed):
    """Generator (fractions in [0, 1]): Contacts. ``rec`` (with ``rec.contact_source``) was baked per vertex as
    ``vertex_bake``; when that found contact vertices, its corner-split mesh is baked again refined from their
    edges (:func:`bake_receiver` with the source's seeds). A refinement that splits nothing leaves the per-vertex
    bake as it is. Returns False when closed early."""
    src = rec.contact_source
    seeds = contact_seeds(vertex_bake)
    if not seeds.any():
        return True
    src.seeds = seeds[src.vertex_of]
    kept = (rec.buried, rec.rays_traced, rec.invalid_normals, rec.fit_points)
    rec.refine = src
    finished = yield from bake_receiver(rec, ray_scene, order, rays, seed, pool, closed, src.options)
    if not finished:
        return False
    rays_traced = kept[1] + rec.rays_traced
    if rec.refined.result.levels == 0:          # nothing split: the per-vertex bake stays
        rec.refine = rec.refined = None
        rec.buried, rec.rays_traced, rec.invalid_normals, rec.fit_points = kept
    rec.rays_traced = rays_traced
    return True
