"""The readers' boundary: every input either loads as a valid value or raises InputError.

Fuzzing the readers (``tests/fuzz.py``) found inputs that slipped past the parsers'
own checks: numbers that overflow, truncated zip members, recursive JSON, directories
where files belong, NaN colours, zero depth shifts, long multi-line messages. Rather than
trusting every code path of every parser, each public reader is wrapped by
:func:`guarded`: an unexpected exception becomes an InputError naming the file, and the
returned value is checked against the reader's contract (finite vertices, faces in range,
colours in [0, 1], sane intrinsics, rigid poses ...). Genuine bugs still surface, as a
message naming the file and the exception, instead of a traceback from deep inside numpy.
"""

from __future__ import annotations

import functools
import math
import zipfile
import zlib

import numpy as np

from .errors import InputError
from .geometry import is_rigid

MAX_MESSAGE = 300  # characters: an InputError stays one readable line
MAX_IMAGE_SIDE = 1 << 16  # pixels: wider or taller images are nonsense

# What a malformed file can make a parser raise. MemoryError too: a header that claims
# billions of elements must fail as bad input, not take the tool down.
_FILE_ERRORS = (
    ValueError,
    TypeError,
    IndexError,
    KeyError,
    OverflowError,
    OSError,
    UnicodeError,
    RecursionError,
    NotImplementedError,
    RuntimeError,
    EOFError,
    AttributeError,
    MemoryError,
    zipfile.BadZipFile,
    zlib.error,
    ZeroDivisionError,
)


def _one_line(message: str) -> str:
    line = " ".join(str(message).split())
    return line if len(line) <= MAX_MESSAGE else line[: MAX_MESSAGE - 3] + "..."


def guarded(check=None):
    """Decorator for a reader whose first argument names the file or folder it reads.

    ``check(value, path)`` validates the returned value and raises InputError.
    """

    def wrap(fn):
        @functools.wraps(fn)
        def reader(path, *args, **kwargs):
            try:
                value = fn(path, *args, **kwargs)
                if check is not None:
                    check(value, path)
                return value
            except InputError as e:
                if e.path is None and path is not None:
                    raise InputError(path, _one_line(e.problem)) from None
                if _one_line(str(e)) != str(e):
                    raise InputError(e.path, _one_line(e.problem)) from None
                raise
            except _FILE_ERRORS as e:
                what = (
                    "too large to read" if isinstance(e, MemoryError) else f"cannot be read ({type(e).__name__}: {e})"
                )
                raise InputError(path, _one_line(what)) from None

        return reader

    return wrap


def _finite(x) -> bool:
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, bool) and math.isfinite(x)


def check_scan(scan, path) -> None:
    """A mesh: finite (n >= 1, 3) vertices, faces in range, colours finite in [0, 1]."""
    v, f, c = scan.vertices, scan.faces, scan.colors
    if len(v) == 0 or not np.isfinite(v).all():
        raise InputError(path, "the mesh has no vertices or non-finite vertex positions")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(path, "faces index vertices that do not exist")
    if c.shape != v.shape or not np.isfinite(c).all():
        raise InputError(path, "vertex colours are missing or not finite numbers")
    if c.min() < 0 or c.max() > 1:
        raise InputError(path, f"vertex colours lie outside [0, 1] ({c.min():.3g} .. {c.max():.3g})")
    if scan.frames is not None:
        check_frames(scan.frames, path)


def check_intrinsics(intr, path, what="intrinsics") -> None:
    if not all(_finite(x) for x in (intr.fx, intr.fy, intr.cx, intr.cy)) or intr.fx <= 0 or intr.fy <= 0:
        raise InputError(
            path,
            f"{what} must be finite with positive focal lengths "
            f"(fx={intr.fx}, fy={intr.fy}, cx={intr.cx}, cy={intr.cy})",
        )
    if not all(isinstance(s, (int, np.integer)) and 1 <= s <= MAX_IMAGE_SIDE for s in (intr.width, intr.height)):
        raise InputError(
            path, f"{what}: image size {intr.width} x {intr.height} is not a size of 1..{MAX_IMAGE_SIDE} pixels"
        )


def check_frames(frames, path) -> None:
    """Posed frames: sane intrinsics, rigid finite poses, a positive finite depth shift."""
    if frames is None:
        return
    check_intrinsics(frames.intrinsics, path, "colour intrinsics")
    if frames.depth_intrinsics is not None:
        check_intrinsics(frames.depth_intrinsics, path, "depth intrinsics")
    if len(frames.poses) == 0 or not all(is_rigid(p) for p in frames.poses):
        raise InputError(path, "a camera pose is not a finite rigid 4x4 transform")
    if not (_finite(frames.depth_shift) and frames.depth_shift > 0):
        raise InputError(path, f"depth shift must be a positive number, not {frames.depth_shift!r}")


def check_transform(T, path) -> None:
    if not (isinstance(T, np.ndarray) and T.shape == (4, 4) and is_rigid(T)):
        raise InputError(path, "the transform is not a finite rigid 4x4 matrix")


def check_index(entries, path) -> None:
    """``3RScan.json``: entries with string ids; transforms of 16 finite numbers."""
    for e in entries:
        if not (isinstance(e, dict) and isinstance(e.get("reference"), str)):
            raise InputError(path, "an entry's 'reference' is not a scan id (a string)")
        scans = e.get("scans", [])
        if not isinstance(scans, list):
            raise InputError(path, f"'scans' of {e['reference']} is not a list")
        for s in scans:
            if not (isinstance(s, dict) and isinstance(s.get("reference"), str)):
                raise InputError(path, f"a rescan of {e['reference']} has no string id")
            t = s.get("transform")
            if t is not None and not (isinstance(t, list) and len(t) == 16 and all(_finite(x) for x in t)):
                raise InputError(path, f"the transform of rescan {s['reference']} is not 16 finite numbers")


def check_pair(pair, path) -> None:
    check_scan(pair.reference, path)
    check_scan(pair.rescan, path)
    check_transform(pair.transform, path)


def check_ply_properties(props, path) -> None:
    lengths = {len(v) for v in props.values()}
    if len(lengths) > 1:
        raise InputError(path, "vertex properties of different lengths")
