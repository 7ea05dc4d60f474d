"""One description per uniform block: the GLSL ``struct`` and the numpy packing come from it (numpy only).

A :class:`Block` lists its fields (:class:`Field`: name, GLSL type, optional array length) in order.
``block.glsl()`` is the struct for ``GPUShaderCreateInfo.typedef_source`` (declared with
``info.uniform_buf(slot, block.name, instance)``), ``block.pack(values)`` the bytes for
``gpu.types.GPUUniformBuf``; both follow the same offsets (:attr:`Block.offsets`). Packers that fill
arrays in place (per-frame blocks) write into ``buf = block.zeros()`` through ``block.field(buf, name)``
views and upload ``buf.tobytes()``, the path ``pack`` takes too.

Layout: std140, the rules GLSL applies to a ``layout(std140)`` block (which is how Blender declares a
``uniform_buf``):

* ``float``/``int`` 4 bytes aligned to 4; ``vec2`` 8 aligned to 8; ``vec4``/``ivec4`` 16 aligned to 16;
* ``vec3`` aligned to 16 and here given the whole 16 bytes: the struct text carries an explicit padding
  float after it, so nothing is packed into its last four bytes (std140 would put a following scalar
  there, Metal's ``float3`` would not: with the padding both read the same offsets);
* ``mat4`` four ``vec4`` columns (64 bytes, aligned to 16), packed column-major as Blender uploads a
  matrix: ``pack`` takes the matrix the usual (row, column) way and writes its transpose's rows;
* an array's elements each start on 16 bytes (a ``float a[3]`` takes 48 bytes, one value per 16);
* the struct's size is a multiple of 16.

Values: floats and ints as Python numbers or arrays; a field of n components takes ``(..., n)`` (an array
field ``(length, n)``, a scalar array ``(length,)``, a ``mat4`` ``(4, 4)`` or ``(length, 4, 4)``). Fields
left out of ``values`` are zero.
"""
from dataclasses import dataclass

import numpy as np

#: GLSL type -> (components, alignment in bytes, size in bytes, numpy scalar type)
TYPES = {
    "float": (1, 4, 4, np.float32),
    "vec2": (2, 8, 8, np.float32),
    "vec3": (3, 16, 16, np.float32),
    "vec4": (4, 16, 16, np.float32),
    "mat4": (16, 16, 64, np.float32),
    "int": (1, 4, 4, np.int32),
    "ivec4": (4, 16, 16, np.int32),
}


@dataclass(frozen=True)
class Field:
    """One member: ``name``, GLSL ``type`` (a key of :data:`TYPES`), ``length`` (None: not an array)."""

    name: str
    type: str
    length: int = None

    def __post_init__(self):
        if self.type not in TYPES:
            raise ValueError("uniform field %s: type %r is not one of %s" % (self.name, self.type, ", ".join(TYPES)))
        if self.length is not None and int(self.length) < 1:
            raise ValueError("uniform field %s: array length must be at least 1" % self.name)


def _round_up(n, k):
    return (n + k - 1) // k * k


class Block:
    """A std140 uniform block: ``Block("ShlVolumeBlock", [Field("info", "vec4"), ...])``."""

    def __init__(self, name, fields):
        self.name = name
        self.fields = tuple(fields)
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError("uniform block %s repeats a field name" % name)
        self.offsets = {}
        self._views = {}           # name -> (first float, elements, floats per element, int field)
        offset = 0
        for f in self.fields:
            _n, align, size, scalar = TYPES[f.type]
            count, stride = 1, size
            if f.length is not None:
                count, stride = int(f.length), _round_up(size, 16)
                align, size = max(align, 16), stride * count
            offset = _round_up(offset, align)
            self.offsets[f.name] = offset
            self._views[f.name] = (offset // 4, count, stride // 4, scalar is np.int32)
            offset += size
        #: bytes of the block (a multiple of 16)
        self.size = _round_up(max(offset, 16), 16)

    def glsl(self):
        """The ``struct`` text (vec3 members followed by an explicit padding float, see the module notes)."""
        lines = ["struct %s {" % self.name]
        for f in self.fields:
            lines.append("  %s %s%s;" % (f.type, f.name, "" if f.length is None else "[%d]" % f.length))
            if f.type == "vec3" and f.length is None:
                lines.append("  float _pad_%s;" % f.name)
        return "\n".join(lines + ["};", ""])

    def zeros(self):
        """A zeroed buffer of the block, ``(size / 4,) float32``: write fields through :meth:`field`, upload
        ``buffer.tobytes()`` (what :meth:`pack` does, for packers that fill arrays in place)."""
        return np.zeros(self.size // 4, np.float32)

    def field(self, buffer, name):
        """Writable view of field ``name`` in ``buffer`` (from :meth:`zeros`): ``(count, stride / 4)``, element i
        in row i, its components in the first columns (a ``mat4`` its four columns one after another), the
        rest padding; float32, int32 for ``int`` / ``ivec4`` fields."""
        start, count, stride, is_int = self._views[name]
        return (buffer.view(np.int32) if is_int else buffer)[start:start + count * stride].reshape(count, stride)

    def pack(self, values):
        """``bytes`` of the block for ``values`` (``{field name: value}``; unknown names raise)."""
        unknown = set(values) - set(self.offsets)
        if unknown:
            raise ValueError("uniform block %s has no field %s" % (self.name, ", ".join(sorted(unknown))))
        out = self.zeros()
        for f in self.fields:
            if f.name not in values:
                continue
            n, _align, _size, scalar = TYPES[f.type]
            count = 1 if f.length is None else int(f.length)
            v = np.asarray(values[f.name], dtype=np.float64 if scalar is np.float32 else np.int64)
            if f.type == "mat4":
                v = np.swapaxes(v.reshape(count, 4, 4), -1, -2)      # column-major: columns contiguous
            try:
                v = v.reshape(count, n)
            except ValueError:
                raise ValueError("uniform field %s: %d value(s) of %d component(s) expected, got shape %s"
                                 % (f.name, count, n, np.shape(values[f.name]))) from None
            self.field(out, f.name)[:, :n] = v
        return out.tobytes()
