"""The interface by Blender's conventions: poll messages, the Object > SH Light menu, the panels.

Panels and menus are drawn against a recording layout (``ui_recorder``: the wheel has no window). What
they must show is derived independently: the operators from the registered classes, the menu paths named
in messages from the source text, the settings from the property groups.
"""
import glob
import os
import re
import types

import bpy
import pytest

from helpers import ROOT, make_mesh_object, select_only
from shlight_addon.blender import _modules, menus, ops_bake, prt_storage
from ui_recorder import draw

SMALL_WORDS = {"a", "an", "and", "as", "at", "by", "for", "in", "of", "on", "or", "per", "the", "to", "with"}
JARGON = re.compile(r"\b(PRT|HDE|OL|Caps|log)\b")
OLD_SPHERE_NAMES = re.compile(r"sphere prox|sphere blocker|SH Blockers|log blocker", re.IGNORECASE)


def _classes(base):
    return [c for m in _modules() for c in getattr(m, "classes", ()) if issubclass(c, base)]


def _operator_ids():
    return {c.bl_idname for c in _classes(bpy.types.Operator)}


def _context(scene, obj=None, selected=()):
    return types.SimpleNamespace(scene=scene, object=obj, active_object=obj, selected_objects=list(selected),
                                 view_layer=bpy.context.view_layer, space_data=None, mode="OBJECT",
                                 screen=None, evaluated_depsgraph_get=bpy.context.evaluated_depsgraph_get)


def _cube(name="Cube"):
    v = [(x, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    f = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    return make_mesh_object(name, v, f)


# ------------------------------------------------------------------------------------------ poll messages

REFUSALS = {  # operator -> [(scene set-up, words of its poll message)]
    "shlight.bake_visibility": [("empty", "Nothing to bake"), ("no_embree", "embreex")],
    "shlight.add_volume": [("empty", "Nothing to fit the volume to")],
    "shlight.bake_volume": [("empty", "No SH Volume to bake"), ("no_embree", "embreex")],
    "shlight.fit_spheres": [("empty", "Make the mesh"), ("camera_active", "is not a mesh")],
    "shlight.clear_spheres": [("empty", "No active object"), ("mesh_active", "has no Shadow Spheres")],
    "shlight.show_spheres": [("empty", "no Shadow Spheres")],
    "shlight.render_preview": [("empty", "no camera")],
    "shlight.set_role": [("empty", "Select the objects")],
    "shlight.volume_preset_add": [("mesh_active", "Make an SH Volume the active object")],
}
ALWAYS_AVAILABLE = {"shlight.bake_preset_add"}   # needs only a scene


def _setup(scene, case, monkeypatch):
    if case == "no_embree":
        from shlight_addon.bake import ray_engine
        from shlight_addon.blender import ops_volume
        msg = "Baking needs the embreex package (test)"
        for mod in (ray_engine, ops_bake, ops_volume):
            monkeypatch.setattr(mod, "embree_status", lambda: (False, msg))
        cube = _cube()
        select_only([cube], active=cube)
        e = bpy.data.objects.new("SH Volume", None)
        e.shlight.kind = "VOLUME"
        scene.collection.objects.link(e)
    elif case == "camera_active":
        cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
        scene.collection.objects.link(cam)
        select_only([cam], active=cam)
    elif case == "mesh_active":
        cube = _cube()
        select_only([cube], active=cube)


def test_every_operator_has_a_poll_with_a_message():
    ops = _operator_ids()
    assert set(REFUSALS) | ALWAYS_AVAILABLE == ops
    for cls in _classes(bpy.types.Operator):
        assert callable(getattr(cls, "poll", None)), cls


@pytest.mark.parametrize("idname,case,words", [(i, c, w) for i, cases in REFUSALS.items() for c, w in cases])
def test_poll_refuses_with_its_reason(blank, monkeypatch, idname, case, words):
    _setup(blank, case, monkeypatch)
    category, name = idname.split(".")
    op = getattr(getattr(bpy.ops, category), name)
    assert not op.poll()
    with pytest.raises(RuntimeError, match=re.escape(words)):
        op()


def test_polls_accept_when_the_work_is_possible(blank):
    cube = _cube()
    cam = bpy.data.objects.new("Cam", bpy.data.cameras.new("Cam"))
    blank.collection.objects.link(cam)
    blank.camera = cam
    select_only([cube], active=cube)
    for idname in ("bake_visibility", "add_volume", "fit_spheres", "render_preview", "set_role"):
        assert getattr(bpy.ops.shlight, idname).poll(), idname
    assert bpy.ops.shlight.add_volume() == {"FINISHED"}
    assert bpy.ops.shlight.bake_volume.poll() and bpy.ops.shlight.volume_preset_add.poll()


# ------------------------------------------------------------------------------------------ menu and search

def test_object_menu_lists_every_operator():
    """Object > SH Light holds every operator (so F3 search finds them); the presets' add operators live in
    the presets' own popovers, as Blender's do."""
    assert menus.draw_object_menu in bpy.types.VIEW3D_MT_object._dyn_ui_initialize()
    top = draw(types.SimpleNamespace(draw=menus.draw_object_menu), None)
    assert [a[0] for a, _k in top.of("menu")] == ["SHLIGHT_MT_object"]
    assert bpy.types.SHLIGHT_MT_object.bl_label == "SH Light"
    listed = set(draw(bpy.types.SHLIGHT_MT_object, types.SimpleNamespace(scene=bpy.context.scene)).operators())
    assert listed == _operator_ids() - {"shlight.bake_preset_add", "shlight.volume_preset_add"}


def _menu_items():
    """Labels of the Object > SH Light menu's items (operator labels, text overrides, enum menus)."""
    rec = draw(bpy.types.SHLIGHT_MT_object, types.SimpleNamespace(scene=bpy.context.scene))
    labels = set()
    for a, k in rec.of("operator") + rec.of("operator_menu_enum"):
        category, name = a[0].split(".")
        rna = getattr(getattr(bpy.ops, category), name).get_rna_type()
        labels.add(k.get("text") or rna.name)
    return labels


def test_messages_point_only_to_menu_paths_that_exist():
    items = _menu_items()
    assert "Set Role" in items
    paths = []
    for path in glob.glob(os.path.join(ROOT, "shlight_addon", "**", "*.py"), recursive=True):
        text = open(path).read()
        paths += re.findall(r"Object > SH Light > ([A-Z][\w ]*\w)", text.replace('"\n', "").replace('" "', ""))
    assert paths, "no message names a menu path"
    assert set(paths) <= items, set(paths) - items


# ------------------------------------------------------------------------------------------ panels

def _panels():
    return [c for c in _classes(bpy.types.Panel) if getattr(c, "bl_region_type", "") == "UI"]


def _draw_all(scene, obj, selected=()):
    """``{panel id: recorder}`` of every sidebar panel's body and headers drawn in one context."""
    ctx = _context(scene, obj, selected)
    out = {}
    for cls in _panels():
        rec = draw(cls, ctx)
        for method in ("draw_header", "draw_header_preset"):
            if hasattr(cls, method):
                rec.calls.extend(draw(cls, ctx, method).calls)
        out[cls.bl_idname] = rec
    return out


def _scene_with_everything(scene):
    cube = _cube("Room")
    vol = bpy.data.objects.new("SH Volume", None)
    vol.shlight.kind = "VOLUME"
    sph = bpy.data.objects.new("Room_sphere_000", None)
    sph.shlight.kind = "BLOCKER"
    sph.shlight.proxy_source = "Room"
    for ob in (vol, sph):
        scene.collection.objects.link(ob)
    return cube, vol, sph


def test_one_place_for_each_setting_and_the_viewport_toggle_in_its_header(blank):
    cube, vol, sph = _scene_with_everything(blank)
    seen = {}
    for obj in (cube, vol, sph, None):
        for panel, rec in _draw_all(blank, obj, [cube]).items():
            for owner, prop in rec.props():
                key = (type(owner).__name__, prop)
                seen.setdefault(key, set()).add(panel)
    doubled = {k: v for k, v in seen.items() if len(v) > 1}
    assert not doubled, doubled
    viewport = bpy.types.SHLIGHT_PT_viewport
    header = draw(viewport, _context(blank, cube), "draw_header")
    assert [p for _o, p in header.props()] == ["viewport_enabled"]
    assert "viewport_enabled" not in [p for _o, p in draw(viewport, _context(blank, cube)).props()]
    shading = draw(bpy.types.SHLIGHT_PT_shading, _context(blank, cube))
    assert "shlight.render_preview" not in shading.operators()
    assert {p for _o, p in shading.props()} >= {"order", "shadow_strength", "light_model", "exp_method"}
    # every setting of the scene group that users change is somewhere in the panels
    shown = {p for (owner, p) in seen if owner == "SHLIGHT_PG_scene"}
    assert set(blank.shlight.bl_rna.properties.keys()) - {"rna_type", "name"} <= shown


def test_property_split_and_distinct_icons(blank):
    cube, vol, sph = _scene_with_everything(blank)
    icons = {}
    for obj in (cube, vol):
        for panel, rec in _draw_all(blank, obj, [cube]).items():
            props = rec.props()
            if len(props) >= 2:   # a panel of settings: label column on the left, as Blender's
                assert ("set", ("use_property_split", True), {}) in rec.calls, panel
            for a, k in rec.of("operator"):
                if k.get("icon"):
                    icons.setdefault(k["icon"], set()).add((a[0], k.get("text")))
    shared = {i: v for i, v in icons.items() if len({op for op, _t in v}) > 1}
    assert not shared, shared


def _user_facing_strings():
    out = []
    for cls in _classes(bpy.types.Panel) + _classes(bpy.types.Menu):
        out.append(("label", cls.bl_label))
    for cls in _classes(bpy.types.Operator):
        category, name = cls.bl_idname.split(".")
        rna = getattr(getattr(bpy.ops, category), name).get_rna_type()
        out += [("label", rna.name), ("tooltip", rna.description)]
        out += [("label", p.name) for p in rna.properties if p.identifier != "rna_type" and not p.is_hidden]
    from shlight_addon.blender import properties
    for pg in (properties.SHLIGHT_PG_object, properties.SHLIGHT_PG_scene):
        for p in pg.bl_rna.properties:
            if p.identifier in ("rna_type", "name"):
                continue
            out += [("label", p.name), ("tooltip", p.description)]
            for item in getattr(p, "enum_items", ()):
                out += [("label", item.name), ("tooltip", item.description)]
    return out


def test_labels_title_case_without_jargon_and_one_name_for_the_spheres():
    for kind, text in _user_facing_strings():
        assert not OLD_SPHERE_NAMES.search(text), text
        if kind != "label" or not text:
            continue
        assert not JARGON.search(text), text
        words = text.replace("(", " ").replace(")", " ").split()
        for i, w in enumerate(words):
            if w[0].isalpha() and (i == 0 or w.lower() not in SMALL_WORDS):
                assert w[0].isupper(), (text, w)


def test_main_panel_shows_the_resolved_role(blank):
    cube = _cube("Crate")
    cube.keyframe_insert("location", frame=1)
    rec = draw(bpy.types.SHLIGHT_PT_main, _context(blank, cube, [cube]))
    texts = [k.get("text") for _a, k in rec.of("label")]
    assert "Static Moving (animated transform)" in texts
    assert "shlight.set_role" in rec.operators()


# ------------------------------------------------------------------------------------------ stale checks

def test_stale_checks_are_cached_for_redraws_and_redone_after_an_edit(blank, monkeypatch):
    """Drawing the bake panel and the viewport's status lines hashes no geometry again until the mesh is
    edited (a depsgraph update) or, for a Scene bake, the object moves."""
    from shlight_addon.blender import bake_cache, viewport
    floor = _cube("Floor")
    select_only([floor], active=floor)
    assert bpy.ops.shlight.bake_visibility(order=2, rays=16, refine=False) == {"FINISHED"}   # per vertex
    blank.shlight.order = 2
    blank.shlight.viewport_enabled = True
    calls = []
    real = prt_storage.geometry_hash
    monkeypatch.setattr(prt_storage, "geometry_hash", lambda obj, mode: calls.append(obj.name) or real(obj, mode))
    ctx = _context(blank, floor, [floor])

    def redraw():
        rec = draw(bpy.types.SHLIGHT_PT_prt_bake, ctx)
        viewport.status_lines(ctx)
        return [k.get("text") for _a, k in rec.of("label")]

    assert any(t.startswith("Visibility bake (scene)") for t in redraw())
    assert calls == ["Floor"]
    for _ in range(5):
        redraw()
    assert calls == ["Floor"]                     # cached: no per-vertex work on redraw
    floor.data.vertices[0].co.z += 0.3
    floor.data.update()
    bpy.context.view_layer.update()               # the depsgraph update drops the cached hash
    texts = redraw()
    assert calls == ["Floor", "Floor"]
    assert any("stale" in t for t in texts), texts
    redraw()
    assert calls == ["Floor", "Floor"]
    floor.location.x += 1.0                       # a Scene bake moved: the matrix is compared on each call
    bpy.context.view_layer.update()
    redraw()
    assert len(calls) == 3
    bake_cache.clear()


def test_shadow_spheres_of_an_older_file_are_found_and_renamed(blank):
    """Files saved before the name "Shadow Spheres" keep their spheres in "SH Blockers / <object>": show and
    hide, the panel's fit report and a new fit find them; the new fit gives the collections the new name."""
    from shlight_addon.blender import ops_spheres
    box = _cube("Box")
    select_only([box], active=box)
    assert bpy.ops.shlight.fit_spheres(count=3) == {"FINISHED"}
    root = bpy.data.collections["Shadow Spheres"]
    coll = bpy.data.collections["Shadow Spheres / Box"]
    root.name, coll.name = "SH Blockers", "SH Blockers / Box"          # as an older file has them
    assert ops_spheres.fit_collection("Box") == coll
    assert bpy.ops.shlight.show_spheres(show=False) == {"FINISHED"}
    assert root.hide_viewport and coll.hide_viewport
    texts = [k.get("text") for _a, k in draw(bpy.types.SHLIGHT_PT_spheres, _context(blank, box, [box])).of("label")]
    assert "3 Spheres" in texts
    assert bpy.ops.shlight.fit_spheres(count=2) == {"FINISHED"}
    assert "SH Blockers" not in bpy.data.collections and "SH Blockers / Box" not in bpy.data.collections
    assert len(bpy.data.collections["Shadow Spheres / Box"].objects) == 2
    assert bpy.data.collections["Shadow Spheres / Box"].name in bpy.data.collections["Shadow Spheres"].children
