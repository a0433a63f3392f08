"""A small reader for uncompressed, single-part, scanline OpenEXR files (numpy only).

Blender hands rendered pixels back only through files in background mode; the
renderer writes a multilayer EXR with ``exr_codec='NONE'`` and
``use_exr_interleave=True`` (one part, every pass a set of channels such as
``ViewLayer.Combined.R`` and ``ViewLayer.Depth.Z``), which this module reads in a few
milliseconds. The OpenEXR wheel is not needed and OpenCV cannot read multilayer files.

File layout (OpenEXR 2 "file layout" document): magic ``76 2f 31 01``, a version
int32 whose low byte is 2 and whose flag bits mark tiled / multi-part / deep files;
a header of ``name\\0 type\\0 size:int32 value`` attributes ending with a NUL byte; an
offset table with one uint64 per chunk; then chunks of ``y:int32, size:int32, data``
where, without compression, a chunk is one scanline holding every channel in header
order (alphabetical), each as ``width`` samples.

This module does not import bpy.
"""

from __future__ import annotations

import struct

import numpy as np

from ..core.errors import InputError

_MAGIC = 20000630
_TILED, _NON_IMAGE, _MULTIPART = 0x200, 0x800, 0x1000
# OpenEXR pixel types: UINT, HALF, FLOAT.
_DTYPES = {0: np.dtype("<u4"), 1: np.dtype("<f2"), 2: np.dtype("<f4")}
_NO_COMPRESSION = 0


def _cstring(buf: bytes, pos: int, path) -> tuple:
    end = buf.find(b"\0", pos)
    if end < 0:
        raise InputError(path, "truncated EXR header")
    return buf[pos:end].decode("latin-1"), end + 1


def _parse_header(buf: bytes, path):
    """(attributes dict name -> (type, raw bytes), position after the header)."""
    if len(buf) < 8 or struct.unpack_from("<i", buf, 0)[0] != _MAGIC:
        raise InputError(path, "not an OpenEXR file")
    version = struct.unpack_from("<i", buf, 4)[0]
    if version & 0xFF != 2:
        raise InputError(path, f"unsupported OpenEXR version {version & 0xFF}")
    if version & (_TILED | _NON_IMAGE | _MULTIPART):
        raise InputError(
            path, "only single-part scanline EXR files can be read (this one is tiled, deep or multi-part)"
        )
    attrs, pos = {}, 8
    while True:
        name, pos = _cstring(buf, pos, path)
        if not name:
            return attrs, pos
        kind, pos = _cstring(buf, pos, path)
        if pos + 4 > len(buf):
            raise InputError(path, "truncated EXR header")
        size = struct.unpack_from("<i", buf, pos)[0]
        pos += 4
        if size < 0 or pos + size > len(buf):
            raise InputError(path, f"EXR attribute {name!r} runs past the end of the file")
        attrs[name] = (kind, buf[pos : pos + size])
        pos += size


def _channels(raw: bytes, path):
    """[(name, numpy dtype)] from a ``chlist`` attribute, in file order."""
    out, pos = [], 0
    while pos < len(raw) and raw[pos] != 0:
        name, pos = _cstring(raw, pos, path)
        pixel_type, _linear, x_sampling, y_sampling = struct.unpack_from("<iB3xii", raw, pos)
        pos += 16
        if pixel_type not in _DTYPES:
            raise InputError(path, f"EXR channel {name!r} has unknown pixel type {pixel_type}")
        if (x_sampling, y_sampling) != (1, 1):
            raise InputError(path, f"EXR channel {name!r} is subsampled")
        out.append((name, _DTYPES[pixel_type]))
    return out


def read_exr(path) -> dict:
    """All channels of an uncompressed single-part scanline EXR file.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    dict mapping channel name (e.g. ``"ViewLayer.Depth.Z"``) to an (H, W) array of the
    channel's type (float32 for FLOAT, float16 for HALF, uint32 for UINT); row 0 is the
    top of the image (the data window's minimum y).

    Raises
    ------
    InputError
        For a file that is not EXR, is compressed, tiled, deep, multi-part or truncated.
    """
    try:
        with open(path, "rb") as fh:
            buf = fh.read()
    except OSError as e:
        raise InputError(path, f"cannot read the EXR file ({e.strerror})") from e
    attrs, pos = _parse_header(buf, path)
    for needed in ("channels", "compression", "dataWindow"):
        if needed not in attrs:
            raise InputError(path, f"EXR header has no {needed!r} attribute")
    if attrs["compression"][1][0] != _NO_COMPRESSION:
        raise InputError(path, "EXR file is compressed; write it with exr_codec='NONE'")
    channels = _channels(attrs["channels"][1], path)
    x0, y0, x1, y1 = struct.unpack("<4i", attrs["dataWindow"][1])
    width, height = x1 - x0 + 1, y1 - y0 + 1
    if width < 1 or height < 1:
        raise InputError(path, f"EXR data window {width}x{height} is empty")

    # Without compression every chunk holds exactly one scanline.
    row_bytes = width * sum(dt.itemsize for _, dt in channels)
    table_end = pos + 8 * height
    if table_end > len(buf):
        raise InputError(path, "EXR offset table runs past the end of the file")
    offsets = np.frombuffer(buf, dtype="<u8", count=height, offset=pos).astype(np.int64)
    if offsets.min() < table_end or offsets.max() + 8 + row_bytes > len(buf):
        raise InputError(path, "EXR scanline offsets point outside the file")
    data = np.frombuffer(buf, dtype=np.uint8)
    rows = np.empty((height, row_bytes), dtype=np.uint8)
    seen = np.zeros(height, dtype=bool)
    for off in offsets.tolist():
        # A chunk: y (int32), byte count (int32), then the scanline.
        y, size = struct.unpack_from("<ii", buf, off)
        y -= y0
        if size != row_bytes or not 0 <= y < height or seen[y]:
            raise InputError(path, "EXR scanlines are malformed (sizes or y coordinates)")
        seen[y] = True
        rows[y] = data[off + 8 : off + 8 + row_bytes]

    out, start = {}, 0
    for name, dt in channels:
        stop = start + width * dt.itemsize
        out[name] = np.ascontiguousarray(rows[:, start:stop]).view(dt).reshape(height, width)
        start = stop
    return out
