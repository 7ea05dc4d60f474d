"""A picture of the "SH Light" sidebar panel, drawn headlessly (the bpy wheel cannot draw Blender's UI).

    .venv/bin/python tools/panel_picture.py [--blend out/demo.blend] [--object Holodeck]
                                            [--out docs/images/panel.png] [--width 320]

Every SH Light panel's real ``draw()`` (``SHLIGHT_PT_main`` and its sub-panels, in registration order) runs
against :class:`RecordingLayout`, a stand-in for ``bpy.types.UILayout`` that records label / prop /
operator / row / column / box / separator / split calls, with a context of the opened file (default:
the demo's ``out/demo.blend``, the room active). The recorded tree is then laid out (rows share their
width, columns stack, boxes inset) and drawn into a ``gpu.types.GPUOffScreen``: flat rectangles in
Blender's dark theme colours, text with ``blf``, property values read through RNA (enum item names,
check boxes, numbers). Icons are small coloured marks, not Blender's icon images. It is a rendering of
the panel's *layout*, not a screenshot.
"""
import argparse
import os
import sys
from types import SimpleNamespace

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# Blender's default dark theme (approximate sRGB values)
THEME = {
    "region": (0.188, 0.188, 0.188, 1.0),   # sidebar background
    "panel": (0.239, 0.239, 0.239, 1.0),    # panel body
    "header": (0.200, 0.200, 0.200, 1.0),   # panel header
    "sub_header": (0.216, 0.216, 0.216, 1.0),
    "box": (0.200, 0.200, 0.200, 1.0),
    "field": (0.114, 0.114, 0.114, 1.0),     # number fields, check boxes
    "button": (0.329, 0.329, 0.329, 1.0),    # operator buttons, menus
    "text": (0.90, 0.90, 0.90, 1.0),
    "text_dim": (0.62, 0.62, 0.62, 1.0),
    "check": (0.278, 0.447, 0.702, 1.0),     # blue of a ticked check box
    "tab": (0.157, 0.157, 0.157, 1.0),
}
ICON_COLOURS = {"ERROR": (0.93, 0.55, 0.20, 1.0), "CHECKMARK": (0.38, 0.75, 0.38, 1.0),
                "INFO": (0.45, 0.65, 0.95, 1.0), "PRESET": (0.70, 0.70, 0.70, 1.0)}
ROW_H, PAD, GAP, FONT = 22, 8, 2, 11


class RecordingLayout:
    """Stands in for ``UILayout``: records the calls a panel's ``draw()`` makes as a tree.

    ``kind`` is 'column' (children stacked), 'row' (children side by side) or 'box' (a column in a frame).
    Leaves are dicts: ``{"type": "label"|"prop"|"operator"|"separator", ...}``. Attributes a panel sets
    (``enabled``, ``active``, ``alert``, ``scale_y``) are kept; unknown layout methods are recorded as
    ``{"type": "unknown", "name": ...}`` so a new call shows up instead of failing.
    """

    def __init__(self, kind="column", align=False):
        self.kind, self.align = kind, align
        self.items = []
        self.enabled = self.active = True
        self.alert = False
        self.scale_y = 1.0
        self.use_property_split = self.use_property_decorate = False

    def _child(self, kind, align=False):
        c = RecordingLayout(kind, align)
        c.enabled = self.enabled
        c.use_property_split = self.use_property_split
        self.items.append(c)
        return c

    def row(self, align=False, heading="", **_kw):
        return self._child("row", align)

    def column(self, align=False, heading="", **_kw):
        return self._child("column", align)

    def box(self):
        return self._child("box")

    def split(self, factor=0.0, align=False):
        return self._child("row", align)

    def grid_flow(self, **_kw):
        return self._child("column")

    def column_flow(self, **_kw):
        return self._child("column")

    def label(self, text="", icon="NONE", **_kw):
        self.items.append({"type": "label", "text": text, "icon": icon, "enabled": self.enabled})

    def separator(self, factor=1.0, **_kw):
        self.items.append({"type": "separator", "factor": factor})

    def prop(self, data, property, text=None, icon="NONE", expand=False, toggle=-1, **_kw):
        self.items.append({"type": "prop", "data": data, "property": property, "text": text, "icon": icon,
                           "enabled": self.enabled, "split": self.use_property_split and text != ""})

    def operator(self, operator, text=None, icon="NONE", **_kw):
        props = SimpleNamespace()
        self.items.append({"type": "operator", "idname": operator, "text": text, "icon": icon,
                           "props": props, "enabled": self.enabled})
        return props

    def operator_menu_enum(self, operator, property, text=None, icon="NONE", **_kw):
        """A menu button listing an operator's enum values: drawn as a button with a menu arrow."""
        self.operator(operator, text=text, icon=icon)
        self.items[-1]["menu"] = True

    def popover(self, panel, text="", icon="NONE", **_kw):
        self.items.append({"type": "popover", "panel": panel, "icon": icon})

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)

        def call(*args, **kwargs):
            self.items.append({"type": "unknown", "name": name})
            return self
        return call


def sh_light_panels():
    """``[(panel class, [sub-panel classes])]``: the registered SH Light panels in registration order."""
    import bpy
    from shlight_addon import blender as glue
    classes = [c for mod in glue._modules() for c in getattr(mod, "classes", ())
               if isinstance(c, type) and issubclass(c, bpy.types.Panel)
               and getattr(c, "bl_category", "") == "SH Light"]
    top = [c for c in classes if not getattr(c, "bl_parent_id", "")]
    return [(p, [c for c in classes if getattr(c, "bl_parent_id", "") == p.bl_idname]) for p in top]


def record(panel_cls, context, method="draw"):
    """Run ``panel_cls.<method>`` (``draw``, ``draw_header``, ``draw_header_preset``) against a
    :class:`RecordingLayout`; returns the layout (None when the panel's poll refuses or it has no such
    method)."""
    layout = RecordingLayout()
    if hasattr(panel_cls, "poll") and not panel_cls.poll(context):
        return None
    if not hasattr(panel_cls, method):
        return None
    getattr(panel_cls, method)(SimpleNamespace(layout=layout, bl_label=panel_cls.bl_label), context)
    return layout


def _header(panel_cls, context, x, y, w, label_x, cmds):
    """The header's own widgets (a check box before the title, a preset icon at the right); returns the
    title's x."""
    head = record(panel_cls, context, "draw_header")
    for it in (head.items if head else ()):
        if isinstance(it, dict) and it["type"] == "prop" and prop_widgets(it)[0] == "bool":
            on = prop_widgets(it)[2]
            cmds.append(("rect", label_x, y + 6, 14, 14, THEME["check"] if on else THEME["field"]))
            if on:
                cmds.append(("text", label_x + 2, y + 17, "v", THEME["text"]))
            label_x += 20
    preset = record(panel_cls, context, "draw_header_preset")
    if preset is not None and any(isinstance(i, dict) and i["type"] == "popover" for i in preset.items):
        cmds.append(("icon", x + w - 20, y + 8, "PRESET"))
    return label_x


# ------------------------------------------------------------------------------------------ text of items

def _operator_label(idname):
    import bpy
    mod, name = idname.split(".", 1)
    try:
        return getattr(getattr(bpy.ops, mod), name).get_rna_type().name
    except (AttributeError, KeyError):
        return idname


def _fmt_number(value, prop):
    if prop.type == "INT":
        return "%d" % value
    if getattr(prop, "subtype", "") == "FACTOR":
        return "%.3f" % value
    if getattr(prop, "unit", "NONE") == "LENGTH":
        return "%g m" % round(value, 3)
    return "%.3g" % value


def prop_widgets(item):
    """``(kind, label, value)`` for a prop item: kind 'enum' | 'bool' | 'number' | 'vector' | 'text'."""
    data, name = item["data"], item["property"]
    prop = data.bl_rna.properties[name]
    label = prop.name if item["text"] is None else item["text"]
    value = getattr(data, name)
    if prop.type == "ENUM":
        return "enum", label, prop.enum_items[value].name if value else ""
    if prop.type == "BOOLEAN" and not getattr(prop, "is_array", False):
        return "bool", label, bool(value)
    if prop.type in ("INT", "FLOAT"):
        if getattr(prop, "is_array", False) and prop.array_length > 1:
            return "vector", label, [_fmt_number(v, prop) for v in value]
        return "number", label, _fmt_number(value, prop)
    return "text", label, str(value)


# -------------------------------------------------------------------------------------------------- layout

def _rows(layout, x, y, w, out):
    """Lay out ``layout`` at top-left (x, y) with width w (pixels, y down); appends draw commands to
    ``out``; returns the height used."""
    if layout.kind == "row":
        items = layout.items
        if not items:
            return 0
        gap = 0 if layout.align else GAP * 2
        cw = (w - gap * (len(items) - 1)) / len(items)
        heights = [_item(it, x + i * (cw + gap), y, cw, out) for i, it in enumerate(items)]
        return max(heights)
    pad = 6 if layout.kind == "box" else 0
    start = len(out)
    h = pad
    for it in layout.items:
        used = _item(it, x + pad, y + h, w - 2 * pad, out)
        h += used + (0 if layout.align else GAP)
    h += pad
    if layout.kind == "box":
        out.insert(start, ("rect", x, y, w, h, THEME["box"]))
    return h


def _item(it, x, y, w, out):
    if isinstance(it, RecordingLayout):
        return _rows(it, x, y, w, out)
    t = it["type"]
    dim = not it.get("enabled", True)
    text_col = THEME["text_dim"] if dim else THEME["text"]
    if t == "separator":
        return int(8 * it.get("factor", 1.0))
    if t == "label":
        tx = x
        if it["icon"] not in ("NONE", None):
            out.append(("icon", x + 2, y + 6, it["icon"]))
            tx += 18
        out.append(("text", tx, y + 15, it["text"], text_col))
        return ROW_H
    if t == "operator":
        out.append(("rect", x, y + 1, w, ROW_H - 2, THEME["button"]))
        label = it["text"] if it["text"] is not None else _operator_label(it["idname"])
        out.append(("text_c", x + w / 2, y + 15, label, text_col, it["icon"]))
        if it.get("menu"):
            out.append(("text_r", x + w - 5, y + 15, "v", THEME["text_dim"]))
        return ROW_H
    if t == "popover":
        return 0
    if t == "prop" and it.get("split"):
        # property split: the label right-aligned in the left 40 %, the widget in the rest
        kind, label, value = prop_widgets(it)
        lw = w * 0.4
        if kind == "bool":      # a check box in the right column, its name after it (as Blender draws it)
            out.append(("rect", x + lw + 2, y + 4, 14, 14, THEME["check"] if value else THEME["field"]))
            if value:
                out.append(("text", x + lw + 4, y + 15, "v", THEME["text"]))
            out.append(("text", x + lw + 22, y + 15, label, text_col))
            return ROW_H
        if kind != "vector":
            out.append(("text_r", x + lw - 6, y + 15, label, text_col))
        if kind == "vector":
            for i, v in enumerate(value):
                out.append(("text_r", x + lw - 6, y + i * ROW_H + 15, (label if i == 0 else "XYZ"[i % 3]),
                            text_col))
                out.append(("rect", x + lw, y + i * ROW_H + 1, w - lw, ROW_H - 2, THEME["field"]))
                out.append(("text_c", x + lw + (w - lw) / 2, y + i * ROW_H + 15, v, text_col, "NONE"))
            return ROW_H * len(value)
        out.append(("rect", x + lw, y + 1, w - lw, ROW_H - 2, THEME["button" if kind == "enum" else "field"]))
        if kind == "enum":
            out.append(("text", x + lw + 6, y + 15, value, text_col))
            out.append(("text_r", x + w - 5, y + 15, "v", THEME["text_dim"]))
        elif getattr(it["data"].bl_rna.properties[it["property"]], "subtype", "") == "FACTOR":
            frac = float(getattr(it["data"], it["property"]))
            out.append(("rect", x + lw, y + 1, (w - lw) * frac, ROW_H - 2, THEME["check"]))
            out.append(("text_c", x + lw + (w - lw) / 2, y + 15, value, text_col, "NONE"))
        else:
            out.append(("text_c", x + lw + (w - lw) / 2, y + 15, value, text_col, "NONE"))
        return ROW_H
    if t == "prop":
        kind, label, value = prop_widgets(it)
        if kind == "bool":
            out.append(("rect", x + 2, y + 4, 14, 14, THEME["check"] if value else THEME["field"]))
            if value:
                out.append(("text", x + 4, y + 15, "v", THEME["text"]))
            out.append(("text", x + 22, y + 15, label, text_col))
        elif kind == "enum":
            lw = w * 0.42
            out.append(("text_r", x + lw - 6, y + 15, label, text_col))
            out.append(("rect", x + lw, y + 1, w - lw, ROW_H - 2, THEME["button"]))
            out.append(("text", x + lw + 6, y + 15, value, text_col))
            out.append(("text_r", x + w - 5, y + 15, "v", THEME["text_dim"]))
        elif kind == "vector":
            out.append(("text", x, y + 15, label + ":", text_col))
            n = len(value)
            cw = (w - 2 * (n - 1)) / n
            for i, v in enumerate(value):
                out.append(("rect", x + i * (cw + 2), y + ROW_H + 1, cw, ROW_H - 2, THEME["field"]))
                out.append(("text_c", x + i * (cw + 2) + cw / 2, y + ROW_H + 15, v, text_col, "NONE"))
            return 2 * ROW_H
        else:
            out.append(("rect", x, y + 1, w, ROW_H - 2, THEME["field"]))
            out.append(("text", x + 6, y + 15, label, text_col))
            out.append(("text_r", x + w - 6, y + 15, value, text_col))
        return ROW_H
    out.append(("text", x, y + 15, "[%s]" % it.get("name", t), THEME["text_dim"]))
    return ROW_H


def layout_panels(context, width):
    """Draw commands of the whole sidebar (headers, bodies, sub-panels) and the height they need."""
    out = []
    y = 30  # the tab strip
    out.append(("rect", 0, 0, width, 26, THEME["tab"]))
    out.append(("text", 10, 18, "Item   Tool   View   SH Light", THEME["text_dim"]))
    x0, w = 6, width - 12
    for panel, subs in sh_light_panels():
        lay = record(panel, context)
        if lay is None:
            continue
        body_cmds = []
        h = _rows(lay, x0 + PAD, y + 28 + PAD, w - 2 * PAD, body_cmds)
        yy = y + 28 + PAD + h + PAD
        sub_cmds = []
        for sp in subs:
            sl = record(sp, context)
            if sl is None:
                continue
            sub_cmds.append(("rect", x0 + 4, yy, w - 8, 24, THEME["sub_header"]))
            closed = "DEFAULT_CLOSED" in getattr(sp, "bl_options", ())
            sub_cmds.append(("tri_r" if closed else "tri", x0 + 12, yy + 12))
            tx = _header(sp, context, x0 + 4, yy - 2, w - 8, x0 + 24, sub_cmds)
            sub_cmds.append(("text", tx + 2, yy + 16, sp.bl_label, THEME["text"]))
            if closed:
                yy += 24 + GAP * 2
                continue
            sh = _rows(sl, x0 + PAD + 6, yy + 24 + PAD, w - 2 * PAD - 12, sub_cmds)
            yy += 24 + PAD + sh + PAD
        out.append(("rect", x0, y, w, yy - y + 4, THEME["panel"]))
        out.append(("rect", x0, y, w, 28, THEME["header"]))
        out.append(("tri", x0 + 10, y + 14))
        out.append(("text", x0 + 24, y + 19, panel.bl_label, THEME["text"]))
        out += body_cmds + sub_cmds
        y = yy + 10
    return out, int(y + 4)


# ------------------------------------------------------------------------------------------------ drawing

def _srgb_to_linear(c):
    return tuple(((v + 0.055) / 1.055) ** 2.4 if v > 0.04045 else v / 12.92 for v in c[:3]) + (c[3],)


def draw_commands(cmds, width, height):
    """Draw the commands into an offscreen; returns ``(H, W, 4)`` uint8 top-down sRGB pixels."""
    import blf
    import gpu
    import numpy as np
    from gpu_extras.batch import batch_for_shader
    from mathutils import Matrix
    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    font = 0
    off = gpu.types.GPUOffScreen(width, height, format="RGBA8")
    try:
        with off.bind():
            fb = gpu.state.active_framebuffer_get()
            fb.clear(color=THEME["region"][:3] + (1.0,))
            with gpu.matrix.push_pop():
                gpu.matrix.load_matrix(Matrix.Identity(4))
                proj = Matrix.Identity(4)  # pixels (x right, y down) -> clip space
                proj[0][0], proj[0][3] = 2.0 / width, -1.0
                proj[1][1], proj[1][3] = -2.0 / height, 1.0
                with gpu.matrix.push_pop_projection():
                    gpu.matrix.load_projection_matrix(proj)
                    gpu.state.blend_set("ALPHA")
                    blf.size(font, FONT)

                    def rect(x, y, w, h, col):
                        v = ((x, y), (x + w, y), (x + w, y + h), (x, y + h))
                        batch = batch_for_shader(shader, "TRIS", {"pos": v}, indices=((0, 1, 2), (0, 2, 3)))
                        shader.bind()
                        shader.uniform_float("color", col)
                        batch.draw(shader)

                    def text(x, y, s, col):
                        # blf draws with y up: flip around the baseline through a local matrix
                        with gpu.matrix.push_pop():
                            gpu.matrix.translate((x, y))
                            gpu.matrix.scale((1.0, -1.0))
                            blf.color(font, *col)
                            blf.position(font, 0, 0, 0)
                            blf.draw(font, s)

                    for c in cmds:
                        kind = c[0]
                        if kind == "rect":
                            rect(c[1], c[2], c[3], c[4], c[5])
                        elif kind == "text":
                            text(c[1], c[2], c[3], c[4])
                        elif kind == "text_r":
                            tw = blf.dimensions(font, c[3])[0]
                            text(c[1] - tw, c[2], c[3], c[4])
                        elif kind == "text_c":
                            s, icon = c[3], c[5]
                            tw = blf.dimensions(font, s)[0] + (16 if icon not in ("NONE", None) else 0)
                            x = c[1] - tw / 2
                            if icon not in ("NONE", None):
                                rect(x, c[2] - 10, 10, 10, ICON_COLOURS.get(icon, (0.75, 0.75, 0.75, 1.0)))
                                x += 16
                            text(x, c[2], s, c[4])
                        elif kind == "icon":
                            rect(c[1], c[2], 11, 11, ICON_COLOURS.get(c[3], (0.75, 0.75, 0.75, 1.0)))
                        elif kind in ("tri", "tri_r"):
                            x, y = c[1], c[2]
                            v = (((x - 4, y - 2), (x + 4, y - 2), (x, y + 3)) if kind == "tri" else
                                 ((x - 2, y - 4), (x - 2, y + 4), (x + 3, y)))
                            batch = batch_for_shader(shader, "TRIS", {"pos": v})
                            shader.bind()
                            shader.uniform_float("color", THEME["text_dim"])
                            batch.draw(shader)
                    gpu.state.blend_set("NONE")
            px = np.array(fb.read_color(0, 0, width, height, 4, 0, "UBYTE").to_list(), np.uint8)
    finally:
        off.free()
    return px.reshape(height, width, 4)[::-1]


def ensure_gpu():
    """A GPU context in background mode for drawing outside a render (one tiny Workbench render of a
    throw-away scene, as blender_tests/helpers.py does)."""
    import bpy
    import gpu
    try:
        gpu.types.GPUOffScreen(4, 4).free()
        return
    except Exception:
        pass
    scene = bpy.data.scenes.new("panel_picture_gpu")
    cam = bpy.data.objects.new("panel_picture_gpu", bpy.data.cameras.new("panel_picture_gpu"))
    try:
        scene.collection.objects.link(cam)
        scene.camera = cam
        scene.render.engine = "BLENDER_WORKBENCH"
        scene.render.resolution_x = scene.render.resolution_y = 4
        bpy.ops.render.render(write_still=False, scene=scene.name)
    finally:
        cam_data = cam.data
        bpy.data.scenes.remove(scene)
        bpy.data.objects.remove(cam)
        bpy.data.cameras.remove(cam_data)


def picture(context, width=320):
    """``(H, W, 4)`` uint8 picture of the SH Light panels for ``context`` (object, scene, view_layer)."""
    ensure_gpu()
    cmds, height = layout_panels(context, width)
    return draw_commands(cmds, width, height)


def demo_context(obj_name=None):
    """A context stand-in of the open file: ``object``/``active_object`` = ``obj_name`` (or the active one)."""
    import bpy
    scene = bpy.context.scene
    obj = bpy.data.objects.get(obj_name) if obj_name else bpy.context.view_layer.objects.active
    return SimpleNamespace(scene=scene, object=obj, active_object=obj, view_layer=bpy.context.view_layer,
                           screen=None, window=None, selected_objects=[obj] if obj else [], mode="OBJECT",
                           space_data=None,
                           collection=scene.collection, evaluated_depsgraph_get=bpy.context.evaluated_depsgraph_get)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:
        argv = argv[argv.index("--") + 1:]
    p = argparse.ArgumentParser(description="Render the SH Light panel's layout to a PNG.")
    p.add_argument("--blend", default=os.path.join(ROOT, "out", "demo.blend"))
    p.add_argument("--object", default="Holodeck", help="the active object shown in the panel")
    p.add_argument("--out", default=os.path.join(ROOT, "docs", "images", "panel.png"))
    p.add_argument("--width", type=int, default=320)
    args = p.parse_args(argv)
    import bpy
    if not hasattr(bpy.types.Object, "shlight"):
        bpy.ops.wm.read_factory_settings(use_empty=True)
        if ROOT not in sys.path:
            sys.path.insert(0, ROOT)
        import shlight_addon
        shlight_addon.register()
    if not os.path.exists(args.blend):
        print("panel_picture: %s not found (run make demo first, or pass --blend)" % args.blend)
        return 1
    bpy.ops.wm.open_mainfile(filepath=args.blend)
    if args.object and args.object not in bpy.data.objects:
        print("panel_picture: no object %r in %s" % (args.object, args.blend))
        return 1
    img = picture(demo_context(args.object), args.width)
    from png_io import save_png  # tools/ (this script's folder)
    save_png(args.out, img)
    print("panel_picture: %dx%d -> %s" % (img.shape[1], img.shape[0], args.out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
