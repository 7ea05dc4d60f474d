"""A stand-in for ``bpy.types.UILayout`` that records what a panel or menu draws (the wheel has no window).

``Recorder.calls`` lists ``(method, args, kwargs)`` of every layout call, nested rows/columns/boxes included;
``operator`` returns an object that takes property assignments like Blender's ``OperatorProperties``.
"""
import types


class Recorder:
    def __init__(self, calls=None):
        object.__setattr__(self, "calls", [] if calls is None else calls)

    def __setattr__(self, name, value):       # use_property_split, enabled, emboss, operator_context ...
        self.calls.append(("set", (name, value), {}))

    def _child(self, *args, **kwargs):
        return Recorder(self.calls)

    row = column = box = split = grid_flow = column_flow = _child

    def operator(self, idname, **kwargs):
        props = types.SimpleNamespace()
        self.calls.append(("operator", (idname,), dict(kwargs, props=props)))
        return props

    def __getattr__(self, name):
        def record(*args, **kwargs):
            self.calls.append((name, args, kwargs))
        return record

    # -- queries
    def of(self, method):
        return [(a, k) for m, a, k in self.calls if m == method]

    def props(self):
        """``[(owner, property name)]`` of every ``prop`` call."""
        return [(a[0], a[1]) for a, _k in self.of("prop")]

    def operators(self):
        return [a[0] for a, _k in self.of("operator")] + [a[0] for a, _k in self.of("operator_menu_enum")]


class _Self:
    """``self`` of a panel or menu draw: ``layout`` plus the class's attributes and methods."""

    def __init__(self, cls, layout):
        self._cls, self.layout = cls, layout
        self.bl_idname = getattr(cls, "bl_idname", getattr(cls, "__name__", ""))

    def __getattr__(self, name):
        value = getattr(self._cls, name)
        if callable(value) and not isinstance(value, type) and hasattr(value, "__get__"):
            return value.__get__(self)
        return value


def draw(cls, context, method="draw"):
    """Run ``cls.<method>`` (a Panel or Menu class) against a :class:`Recorder`; returns it."""
    layout = Recorder()
    fn = cls.__dict__.get(method) or getattr(cls, method)
    fn(_Self(cls, layout), context)
    return layout
