"""A small animated-GIF (GIF89a) writer in numpy + pure Python: median-cut palette, LZW, looping.

Blender's Python has no PIL, so the demo writes its walk GIF with this. Frames are ``(H, W, 3)`` uint8
arrays, rows top-down (image order, not Blender's bottom-up pixel order).

* Palette: one global palette for all frames, median cut (:func:`median_cut_palette`) over a sample of
  the pixels of every frame: the box with the widest channel range is split at its median (moved to the
  nearest change of value) until there are ``colors`` boxes; each palette entry is its box's mean.
* Mapping: every colour is quantised to 5 bits per channel and looked up in a 32768-entry table of the
  nearest palette entry (squared RGB distance), so mapping is two vectorised numpy steps per frame.
* LZW (:func:`lzw_encode`): GIF's variable-width codes (9..12 bits, clear code on a full table),
  packed least-significant bit first into 255-byte sub-blocks.

``write_gif(path, frames, fps=24, colors=256, loop=0)`` writes the file; :func:`decode_gif` reads the
files this module writes (global palette, full frames) back, for tests and checks.
"""
import struct

import numpy as np


def median_cut_palette(pixels, colors=256):
    """``(P, 3) uint8`` palette (P <= colors) of the ``(N, 3)`` uint8 ``pixels`` by median cut."""
    px = np.asarray(pixels, np.uint8).reshape(-1, 3)
    if len(px) == 0:
        raise ValueError("no pixels to build a palette from")
    if not 2 <= colors <= 256:
        raise ValueError("colors must be in 2..256, got %r" % (colors,))
    boxes = [px]
    spans = [px.max(axis=0).astype(int) - px.min(axis=0).astype(int)]
    while len(boxes) < colors:
        best = int(np.argmax([s.max() for s in spans]))
        if spans[best].max() == 0:  # every box holds one colour
            break
        b, span = boxes.pop(best), spans.pop(best)
        ch = int(np.argmax(span))
        b = b[np.argsort(b[:, ch], kind="stable")]
        # cut at the value change nearest the median, so one colour never ends up in two boxes
        cuts = np.flatnonzero(b[1:, ch] != b[:-1, ch]) + 1
        cut = int(cuts[np.argmin(np.abs(cuts - len(b) // 2))])
        for part in (b[:cut], b[cut:]):
            boxes.append(part)
            spans.append(part.max(axis=0).astype(int) - part.min(axis=0).astype(int))
    pal = np.array([np.round(b.astype(np.float64).mean(axis=0)) for b in boxes if len(b)], np.float64)
    return np.unique(pal.clip(0, 255).astype(np.uint8), axis=0)


def palette_lookup(palette):
    """``(32768,) uint8``: index of the nearest palette colour of every 5-bit-per-channel RGB cell."""
    pal = np.asarray(palette, np.float64)
    g = (np.arange(32) * 8 + 4).astype(np.float64)
    cells = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)  # index = r<<10 | g<<5 | b
    out = np.empty(len(cells), np.uint8)
    for s in range(0, len(cells), 4096):  # (4096, P) distance blocks
        d = ((cells[s:s + 4096, None, :] - pal[None]) ** 2).sum(-1)
        out[s:s + 4096] = d.argmin(axis=1)
    return out


def map_to_palette(frame, lut):
    """``(H, W) uint8`` palette indices of an ``(H, W, 3)`` uint8 frame through :func:`palette_lookup`'s table."""
    f = np.asarray(frame, np.uint8).astype(np.int32) >> 3
    return lut[(f[..., 0] << 10) | (f[..., 1] << 5) | f[..., 2]]


def lzw_encode(indices, min_code_size=8):
    """GIF LZW of a flat sequence of palette indices -> bytes (the packed code stream, no sub-blocks)."""
    data = bytes(np.asarray(indices, np.uint8).ravel())
    clear, eoi = 1 << min_code_size, (1 << min_code_size) + 1
    out = bytearray()
    acc = nbits = 0
    width = min_code_size + 1

    def emit(code):
        nonlocal acc, nbits
        acc |= code << nbits
        nbits += width
        while nbits >= 8:
            out.append(acc & 0xFF)
            acc >>= 8
            nbits -= 8

    emit(clear)
    table = {}
    next_code = eoi + 1
    if not data:
        emit(eoi)
        if nbits:
            out.append(acc & 0xFF)
        return bytes(out)
    prefix = data[0]
    for byte in data[1:]:
        key = (prefix << 8) | byte
        code = table.get(key)
        if code is not None:
            prefix = code
            continue
        emit(prefix)
        if next_code < 4096:
            table[key] = next_code
            next_code += 1
            if next_code > (1 << width) and width < 12:
                width += 1
        else:  # table full: start again
            emit(clear)
            table = {}
            next_code = eoi + 1
            width = min_code_size + 1
        prefix = byte
    emit(prefix)
    emit(eoi)
    if nbits:
        out.append(acc & 0xFF)
    return bytes(out)


def _sub_blocks(data):
    parts = [bytes([len(data[i:i + 255])]) + data[i:i + 255] for i in range(0, len(data), 255)]
    return b"".join(parts) + b"\x00"


def write_gif(path, frames, fps=24.0, colors=256, loop=0, sample=200000, seed=0):
    """Write ``frames`` (sequence of ``(H, W, 3)`` uint8, same size, top-down) as a looping GIF.

    ``fps`` sets the frame delay (GIF counts hundredths of a second: 24 fps -> 4 cs, i.e. 25 fps shown);
    ``loop`` 0 loops forever. Returns ``{"frames", "width", "height", "colors", "bytes"}``.
    """
    frames = [np.ascontiguousarray(np.asarray(f)[..., :3], np.uint8) for f in frames]
    if not frames:
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    if any(f.shape[:2] != (h, w) for f in frames):
        raise ValueError("all GIF frames must have the same size")
    if not (0 < w < 65536 and 0 < h < 65536):
        raise ValueError("GIF frame size %dx%d out of range" % (w, h))
    rng = np.random.default_rng(seed)
    allpx = np.concatenate([f.reshape(-1, 3) for f in frames])
    if len(allpx) > sample:
        allpx = allpx[rng.choice(len(allpx), sample, replace=False)]
    pal = median_cut_palette(allpx, colors)
    lut = palette_lookup(pal)
    bits = max(1, int(np.ceil(np.log2(max(len(pal), 2)))))
    table = np.zeros((1 << bits, 3), np.uint8)
    table[:len(pal)] = pal
    delay = max(1, int(round(100.0 / float(fps))))
    out = bytearray(b"GIF89a")
    out += struct.pack("<HHBBB", w, h, 0x80 | ((bits - 1) << 4) | (bits - 1), 0, 0)
    out += table.tobytes()
    out += b"\x21\xFF\x0BNETSCAPE2.0\x03\x01" + struct.pack("<H", loop) + b"\x00"
    min_code = max(2, bits)
    for f in frames:
        idx = map_to_palette(f, lut)
        out += b"\x21\xF9\x04" + struct.pack("<BHBB", 0x04, delay, 0, 0)  # disposal 1: keep
        out += b"\x2C" + struct.pack("<HHHHB", 0, 0, w, h, 0)
        out += bytes([min_code]) + _sub_blocks(lzw_encode(idx.ravel(), min_code))
    out += b"\x3B"
    with open(path, "wb") as fh:
        fh.write(out)
    return {"frames": len(frames), "width": w, "height": h, "colors": int(len(pal)), "bytes": len(out)}


# --------------------------------------------------------------------------------------------- reading

def _lzw_decode(data, min_code_size, count):
    """Decode a GIF LZW code stream (bytes, sub-blocks joined) into ``count`` indices."""
    clear, eoi = 1 << min_code_size, (1 << min_code_size) + 1
    bits = int.from_bytes(data, "little")
    total = len(data) * 8
    pos, width = 0, min_code_size + 1
    dic = [bytes([i]) for i in range(clear)] + [b"", b""]
    out = bytearray()
    prev = None
    while pos + width <= total:
        code = (bits >> pos) & ((1 << width) - 1)
        pos += width
        if code == clear:
            dic = dic[:eoi + 1]
            width = min_code_size + 1
            prev = None
            continue
        if code == eoi:
            break
        if code < len(dic):
            entry = dic[code]
            if prev is not None:
                dic.append(prev + entry[:1])
        elif prev is not None and code == len(dic):
            entry = prev + prev[:1]
            dic.append(entry)
        else:
            raise ValueError("corrupt LZW stream (code %d, table %d)" % (code, len(dic)))
        out += entry
        prev = entry
        if len(dic) == (1 << width) and width < 12:
            width += 1
    if len(out) < count:
        raise ValueError("LZW stream too short: %d of %d pixels" % (len(out), count))
    return np.frombuffer(bytes(out[:count]), np.uint8)


def decode_gif(path):
    """Frames of a GIF written by :func:`write_gif` (global palette, full-size frames):
    ``(frames (F, H, W, 3) uint8, delays_cs list, loop)``."""
    with open(path, "rb") as fh:
        b = fh.read()
    if b[:6] not in (b"GIF89a", b"GIF87a"):
        raise ValueError("%s is not a GIF" % path)
    w, h, flags = struct.unpack("<HHB", b[6:11])
    pos = 13
    if not flags & 0x80:
        raise ValueError("only GIFs with a global palette are supported")
    n = 2 << (flags & 7)
    pal = np.frombuffer(b[pos:pos + 3 * n], np.uint8).reshape(n, 3)
    pos += 3 * n
    frames, delays, loop, delay = [], [], None, 0
    while pos < len(b):
        tag = b[pos]
        if tag == 0x3B:
            break
        if tag == 0x21:
            label = b[pos + 1]
            pos += 2
            blocks = []
            while b[pos]:
                blocks.append(b[pos + 1:pos + 1 + b[pos]])
                pos += 1 + b[pos]
            pos += 1
            if label == 0xF9:
                delay = struct.unpack("<H", blocks[0][1:3])[0]
            elif label == 0xFF and blocks and blocks[0] == b"NETSCAPE2.0":
                loop = struct.unpack("<H", blocks[1][1:3])[0]
        elif tag == 0x2C:
            x, y, fw, fh_, fl = struct.unpack("<HHHHB", b[pos + 1:pos + 10])
            if (x, y, fw, fh_) != (0, 0, w, h) or fl & 0xC0:
                raise ValueError("only full-size, non-interlaced frames without local palettes are supported")
            pos += 10
            mcs = b[pos]
            pos += 1
            data = bytearray()
            while b[pos]:
                data += b[pos + 1:pos + 1 + b[pos]]
                pos += 1 + b[pos]
            pos += 1
            frames.append(pal[_lzw_decode(bytes(data), mcs, w * h)].reshape(h, w, 3))
            delays.append(delay)
        else:
            raise ValueError("unexpected GIF block 0x%02x at byte %d" % (tag, pos))
    return np.stack(frames), delays, loop
