"""Mesh files in and out: PLY, OBJ (vertex colours or a texture), glTF/GLB.

Every reader returns a :class:`~.scan.Scan` whose vertices are **in the file's vertex
order**: nothing is merged, deduplicated or reordered, because every output that names
vertices (``changes.json``, the label PLYs, 3RScan's ``objectId`` labels) uses these
indices. Polygons are fan-triangulated. Bad input raises :class:`~.errors.InputError`
naming the file and the problem.

The PLY and OBJ parsers are our own and vectorised (numpy structured dtypes for binary
PLY, ``np.fromstring`` on joined text blocks for ASCII PLY and OBJ), so a scan of a
million vertices loads in about a second. glTF goes through trimesh (``process=False``).
"""

from __future__ import annotations

import logging
import re
import struct
import warnings
from pathlib import Path

import numpy as np

from .errors import InputError
from .scan import Scan

log = logging.getLogger(__name__)

GREY = 0.5  # colour of vertices whose file gives none

# PLY scalar type names (both spellings of the spec) -> numpy type code.
_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}
# numpy dtype -> PLY type name, for writing.
_PLY_NAMES = {
    "i1": "char",
    "u1": "uchar",
    "i2": "short",
    "u2": "ushort",
    "i4": "int",
    "u4": "uint",
    "f4": "float",
    "f8": "double",
}
_FACE_LISTS = ("vertex_indices", "vertex_index")


# --------------------------------------------------------------------------- public API


def read_mesh(path) -> Scan:
    """Read a mesh file into a :class:`Scan`, dispatching on the extension.

    Parameters
    ----------
    path : str or os.PathLike
        ``.ply``, ``.obj``, ``.glb`` or ``.gltf``.

    Returns
    -------
    Scan
        ``id`` = the file's stem; vertices (n, 3) float64 metres in file order; faces
        (m, 3) int64; colours (n, 3) float32 in [0, 1] (grey 0.5 where the file has none);
        no frames.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found" if not path.exists() else "not a file")
    ext = path.suffix.lower()
    if ext == ".ply":
        vertices, faces, colors = _read_ply_mesh(path)
    elif ext == ".obj":
        vertices, faces, colors = _read_obj(path)
    elif ext in (".glb", ".gltf"):
        vertices, faces, colors = _read_gltf(path)
    else:
        raise InputError(path, f"unknown mesh format '{path.suffix}' (use .ply, .obj, .glb or .gltf)")
    _validate_mesh(path, vertices, faces)
    if colors is None:
        colors = np.full((len(vertices), 3), GREY, np.float32)
    return Scan(id=path.stem, vertices=vertices, faces=faces, colors=_unit_colors(path, colors), path=str(path))


def _unit_colors(path, colors: np.ndarray) -> np.ndarray:
    """(n, 3) float32 colours in [0, 1] from a file's colour values, never silently clipped.

    Values in [0, 1] are taken as they are; whole numbers up to 255 as 0-255 (files that
    store bytes as floats); anything else (negative, NaN, fractions above 1, above 255)
    is refused, naming the file and the largest value.
    """
    c = np.asarray(colors, np.float64)
    if c.size == 0:
        return c.astype(np.float32).reshape(-1, 3)
    if not np.isfinite(c).all():
        raise InputError(path, "vertex colours hold NaN or infinite values")
    lo, hi = float(c.min()), float(c.max())
    if lo < 0.0:
        raise InputError(path, f"vertex colours hold negative values (down to {lo:g}); colours must be 0-1 or 0-255")
    if hi > 1.0:
        if hi <= 255.0 and np.array_equal(c, np.round(c)):
            c = c / 255.0
        else:
            raise InputError(
                path,
                f"vertex colours go up to {hi:g}, which is neither 0-1 nor whole numbers 0-255; rescale them to 0-1",
            )
    return c.astype(np.float32)


def read_ply_properties(path) -> dict:
    """All per-vertex properties of a PLY file, by name, in their stored dtype.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    dict str -> (n,) ndarray
        E.g. ``x``, ``y``, ``z``, ``red`` ... and 3RScan's ``objectId``. List-valued
        vertex properties are not returned.
    """
    path = Path(path)
    elements = _read_ply(path, wanted=("vertex",))
    if "vertex" not in elements:
        raise InputError(path, "PLY file has no 'vertex' element")
    return {k: v for k, v in elements["vertex"].items() if isinstance(v, np.ndarray)}


def write_ply(path, vertices, faces=None, colors=None, vertex_properties=None) -> None:
    """Write a binary little-endian PLY.

    Parameters
    ----------
    path : str or os.PathLike
    vertices : (n, 3) float
        Written as ``double`` x, y, z so positions round-trip exactly.
    faces : (m, k) int or None
        Polygons (triangles for a Scan), written as ``list uchar int vertex_indices``.
    colors : (n, 3) float in [0, 1] or None
        Written as ``uchar`` red, green, blue (rounded).
    vertex_properties : dict str -> (n,) array or None
        Extra per-vertex scalar properties (e.g. ``change_id`` int32, ``objectId``
        uint16); dtypes int8/16/32, uint8/16/32, float32/64 are kept, bool becomes uchar,
        int64 becomes int32 when its values fit.
    """
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    n = len(vertices)
    fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
    columns = [vertices[:, 0], vertices[:, 1], vertices[:, 2]]
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
        if len(colors) != n:
            raise ValueError(f"colors has {len(colors)} rows for {n} vertices")
        rgb = np.round(np.clip(colors, 0.0, 1.0) * 255.0).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        columns += [rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    for name, values in (vertex_properties or {}).items():
        if not re.fullmatch(r"\S+", name) or name in {f[0] for f in fields}:
            raise ValueError(f"bad or duplicate vertex property name {name!r}")
        values = _ply_scalar_array(name, values)
        if len(values) != n:
            raise ValueError(f"vertex property {name!r} has {len(values)} values for {n} vertices")
        fields.append((name, values.dtype.newbyteorder("<").str))
        columns.append(values)
    vdata = np.empty(n, dtype=fields)
    for (name, _), col in zip(fields, columns):
        vdata[name] = col

    header = ["ply", "format binary_little_endian 1.0", "comment written by Scan Changes", f"element vertex {n}"]
    header += [f"property {_PLY_NAMES[np.dtype(t).str[1:]]} {name}" for name, t in fields]
    fdata = None
    if faces is not None:
        faces = _face_array(faces)
        k = faces.shape[1]
        if not 3 <= k <= 255:
            raise ValueError(f"faces must have 3..255 corners, got {k}")
        if faces.size and (faces.min() < 0 or faces.max() >= n):
            raise ValueError("faces index past the vertices")
        fdata = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (k,))])
        fdata["n"] = k
        fdata["idx"] = faces
        header += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vdata.tobytes())
        if fdata is not None:
            fh.write(fdata.tobytes())


def write_obj(path, vertices, faces, colors=None, decimals=None) -> None:
    """Write a Wavefront OBJ with optional ``v x y z r g b`` vertex colours.

    Parameters
    ----------
    path : str or os.PathLike
    vertices : (n, 3) float
        Written with 17 significant digits, so float64 positions round-trip exactly
        (unless ``decimals`` is given).
    faces : (m, k) int
        0-based polygons (written 1-based).
    colors : (n, 3) float in [0, 1] or None
    decimals : int or None
        Write positions with this many decimals (e.g. 5 = 10 µm) for a file about half
        the size; colours then get 4 decimals.
    """
    xyz, rgb = ("%.17g", "%.9g") if decimals is None else (f"%.{int(decimals)}f", "%.4f")
    vertices = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    faces = _face_array(faces)
    if colors is not None:
        colors = np.asarray(colors, dtype=np.float64).reshape(-1, 3)
        if len(colors) != len(vertices):
            raise ValueError(f"colors has {len(colors)} rows for {len(vertices)} vertices")
        vblock = np.hstack([vertices, colors])
        vline = "v " + " ".join([xyz] * 3 + [rgb] * 3) + "\n"
    else:
        vblock, vline = vertices, "v " + " ".join([xyz] * 3) + "\n"
    # One %-format over a repeated template runs in C: ~10x faster than np.savetxt.
    with open(path, "w", encoding="ascii") as fh:
        fh.write("# written by Scan Changes\n")
        fh.write((vline * len(vblock)) % tuple(vblock.ravel()))
        if faces.size:
            fline = "f" + " %d" * faces.shape[1] + "\n"
            fh.write((fline * len(faces)) % tuple((faces + 1).ravel()))


# --------------------------------------------------------------------------- validation


def _validate_mesh(path, vertices: np.ndarray, faces: np.ndarray) -> None:
    """InputError for an empty mesh, non-finite vertices or out-of-range faces."""
    if len(vertices) == 0:
        raise InputError(path, "the mesh is empty (no vertices)")
    bad = ~np.isfinite(vertices).all(axis=1)
    if bad.any():
        raise InputError(
            path, f"{int(bad.sum())} vertices have NaN or infinite coordinates (first: vertex {int(np.argmax(bad))})"
        )
    if len(faces):
        lo, hi = int(faces.min()), int(faces.max())
        if lo < 0 or hi >= len(vertices):
            worst = lo if lo < 0 else hi
            raise InputError(
                path,
                f"a face refers to vertex {worst} but the mesh has "
                f"{len(vertices)} vertices (valid: 0..{len(vertices) - 1})",
            )


def _face_array(faces) -> np.ndarray:
    """(m, k) int64 polygons for the writers (a caller's programming error otherwise)."""
    faces = np.asarray(faces)
    if faces.size == 0:
        return np.zeros((0, faces.shape[-1] if faces.ndim == 2 else 3), np.int64)
    if faces.ndim != 2 or faces.dtype.kind not in "iu":
        raise ValueError(f"faces must be an (m, k) integer array, got shape {faces.shape} {faces.dtype}")
    return faces.astype(np.int64)


def _ply_scalar_array(name: str, values) -> np.ndarray:
    """A 1-D array in a dtype PLY can store (for :func:`write_ply`)."""
    values = np.asarray(values).reshape(-1)
    if values.dtype == bool:
        return values.astype(np.uint8)
    if values.dtype.kind in "iu" and values.dtype.itemsize == 8:
        if values.size and (values.min() < np.iinfo(np.int32).min or values.max() > np.iinfo(np.int32).max):
            raise ValueError(f"vertex property {name!r} does not fit in int32")
        return values.astype(np.int32)
    if values.dtype.str[1:] not in _PLY_NAMES:
        raise ValueError(f"vertex property {name!r} has unsupported dtype {values.dtype}")
    return values


def fan_triangulate(flat: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Fan-triangulate polygons given as concatenated corner lists.

    Parameters
    ----------
    flat : (sum(counts),) int
        Vertex indices of all polygons, one after another.
    counts : (m,) int
        Corners per polygon; polygons with fewer than 3 corners yield no triangle.

    Returns
    -------
    (t, 3) int64 triangles, polygon by polygon: ``(p0, p1, p2), (p0, p2, p3), ...``.
    """
    flat = np.asarray(flat, dtype=np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    starts = np.cumsum(counts) - counts
    ntri = np.maximum(counts - 2, 0)
    first = np.repeat(starts, ntri)
    # Index of each triangle inside its polygon's fan: 0 .. ntri-1.
    local = np.arange(int(ntri.sum())) - np.repeat(np.cumsum(ntri) - ntri, ntri)
    return np.stack([flat[first], flat[first + local + 1], flat[first + local + 2]], axis=1)


def _parse_numbers(text: bytes, dtype=np.float64) -> np.ndarray:
    """Whitespace-separated numbers in ``text`` as a 1-D array, parsed in C.

    ``np.fromstring`` stops at the first token that is not a number (warning that it
    did); callers compare the result's length with what they expected.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return np.fromstring(text, dtype=dtype, sep=" ")


def _token_starts(block: np.ndarray) -> np.ndarray:
    """(k,) bool, True at the first byte of each whitespace-separated token.

    Bytes up to 32 (space, tab, CR, LF and other control bytes) separate tokens: one
    comparison instead of one per whitespace character.
    """
    gap = block <= 32
    first = ~gap
    first[1:] &= gap[:-1]
    return first


class _TextLines:
    """The lines of a text file as byte offsets, so whole groups of lines can be cut out
    and tokenised with numpy instead of a Python loop per line.

    Attributes
    ----------
    buf : (nbytes + 1,) uint8, the text plus a final newline
    start, end : (L,) int64, each line's first byte and its newline's offset
    """

    def __init__(self, data: bytes):
        self.buf = np.frombuffer(data + b"\n", np.uint8)
        self.end = np.flatnonzero(self.buf == 10)
        self.start = np.concatenate([[0], self.end[:-1] + 1]).astype(np.int64)
        self._ntok = None

    def __len__(self) -> int:
        return len(self.end)

    def text(self, i: int) -> bytes:
        """Line ``i`` without its newline."""
        return self.buf[self.start[i] : self.end[i]].tobytes()

    def head(self, i: int) -> np.ndarray:
        """(L,) uint8, byte ``i`` of every line (0 past a line's end)."""
        pos = self.start + i
        return np.where(pos < self.end, self.buf[np.minimum(pos, len(self.buf) - 1)], 0)

    def ntok(self) -> np.ndarray:
        """(L,) int64, whitespace-separated tokens on each line (computed once)."""
        if self._ntok is None:
            # Every line holds at least its newline, so the reduceat segments are never empty.
            # (int32 accumulation: measured several times faster here than int64.)
            self._ntok = np.add.reduceat(_token_starts(self.buf), self.start, dtype=np.int32).astype(np.int64)
        return self._ntok

    def block(self, index: np.ndarray, skip: int = 0) -> np.ndarray:
        """(k,) uint8 copy of lines ``index`` one after another, each with its newline,
        and the first ``skip`` bytes of each line (a keyword such as ``v``) blanked.

        Lines of one kind usually form a few runs of consecutive lines: each run is
        one slice, so no per-byte index array is built.
        """
        index = np.asarray(index, dtype=np.int64)
        if len(index) == 0:
            return np.zeros(0, np.uint8)
        breaks = np.flatnonzero(np.diff(index) != 1) + 1
        run_first = np.concatenate([[0], breaks])
        run_last = np.concatenate([breaks - 1, [len(index) - 1]])
        block = np.concatenate(
            [self.buf[self.start[index[a]] : self.end[index[b]] + 1] for a, b in zip(run_first, run_last)]
        )
        if skip:
            lengths = self.end[index] - self.start[index] + 1
            offsets = np.cumsum(lengths) - lengths
            for j in range(skip):
                pos = offsets + np.minimum(j, lengths - 1)
                block[pos] = np.where(block[pos] == 10, 10, 32)  # never blank a newline
        return block

    def numbers(self, index: np.ndarray, skip: int = 0, dtype=np.float64) -> np.ndarray:
        """(t,) the numbers on lines ``index`` (after ``skip`` keyword bytes), line after
        line; shorter than the token count when a token is not a number."""
        return _parse_numbers(self.block(index, skip).tobytes(), dtype)


# --------------------------------------------------------------------------- PLY


class _PlyProp:
    """One property of a PLY element: a scalar, or a list with a count type."""

    def __init__(self, name: str, dtype: str, count_dtype: "str | None" = None):
        self.name, self.dtype, self.count_dtype = name, dtype, count_dtype

    @property
    def is_list(self) -> bool:
        return self.count_dtype is not None


def _parse_ply_header(path, data: bytes):
    """Parse a PLY header.

    Returns
    -------
    fmt : 'ascii' | 'binary_little_endian' | 'binary_big_endian'
    elements : list of (name, count, [_PlyProp])
    body_start : int, byte offset of the first data byte
    """
    if not data.startswith(b"ply"):
        raise InputError(path, "not a PLY file (it does not start with 'ply')")
    m = re.search(rb"end_header[ \t]*\r?\n", data[: 1 << 20])
    if m is None:
        raise InputError(path, "malformed PLY header: no 'end_header' line")
    try:
        lines = data[: m.start()].decode("ascii").splitlines()
    except UnicodeDecodeError:
        raise InputError(path, "malformed PLY header: it is not ASCII text") from None
    fmt, elements = None, []
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        bad = f"malformed PLY header, line {number}: '{line.strip()}'"
        if words[0] == "format":
            if len(words) != 3 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(path, bad)
            fmt = words[1]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(path, bad)
            if any(e[0] == words[1] for e in elements):
                raise InputError(path, bad + f" (element '{words[1]}' declared twice)")
            elements.append((words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise InputError(path, bad + " (a property before any element)")
            if len(words) == 5 and words[1] == "list" and words[2] in _PLY_TYPES and words[3] in _PLY_TYPES:
                elements[-1][2].append(_PlyProp(words[4], _PLY_TYPES[words[3]], _PLY_TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1][2].append(_PlyProp(words[2], _PLY_TYPES[words[1]]))
            else:
                raise InputError(path, bad + " (unknown property type)")
        else:
            raise InputError(path, bad)
    if fmt is None:
        raise InputError(path, "malformed PLY header: no 'format' line")
    return fmt, elements, m.end()


def _read_ply(path, wanted=("vertex", "face")) -> dict:
    """Parse the elements of a PLY file up to the last one in ``wanted``.

    Returns
    -------
    dict element name -> dict property name -> value
        Scalar properties are (count,) arrays in their stored dtype (native byte order);
        list properties are ``(flat, counts)`` pairs of 1-D arrays.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "file not found" if not path.exists() else "not a file")
    with open(path, "rb") as fh:
        data = fh.read()
    fmt, elements, offset = _parse_ply_header(path, data)
    out = {}
    if fmt == "ascii":
        text = _TextLines(data[offset:])
        rows = np.flatnonzero(text.ntok())  # one record per non-blank line
        row = 0
        for name, count, props in elements:
            if all(w in out for w in wanted):
                break
            if row + count > len(rows):
                raise InputError(path, f"truncated PLY: element '{name}' needs {count} lines, {len(rows) - row} left")
            out[name] = _ply_ascii_element(path, name, text, rows[row : row + count], props)
            row += count
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        for name, count, props in elements:
            if all(w in out for w in wanted):
                break
            out[name], offset = _ply_binary_element(path, name, data, offset, count, props, endian)
    return out


def _ply_binary_element(path, name, data, offset, count, props, endian):
    """Decode one binary element; returns (property dict, offset after it)."""

    def dt(code):
        return np.dtype(endian + code) if code not in ("i1", "u1") else np.dtype(code)

    def truncated():
        return InputError(path, f"truncated PLY: binary data ends inside element '{name}' ({count} expected)")

    if count == 0:
        return {
            p.name: (np.zeros(0, p.dtype), np.zeros(0, np.int64)) if p.is_list else np.zeros(0, p.dtype) for p in props
        }, offset
    # A header may claim any count: each element needs at least this many bytes, so a
    # count the file cannot hold fails here instead of allocating gigabytes.
    min_record = sum(dt(p.count_dtype if p.is_list else p.dtype).itemsize for p in props)
    if count * min_record > len(data) - offset:
        raise truncated()
    # Fast path: every list has the length it has in the first element (triangle
    # meshes), so the whole element is one fixed-size structured record.
    lengths, pos = [], offset
    for p in props:
        if p.is_list:
            size = dt(p.count_dtype).itemsize
            if pos + size > len(data):
                raise truncated()
            k = int(np.frombuffer(data, dt(p.count_dtype), 1, pos)[0])
            lengths.append(k)
            pos += size + k * dt(p.dtype).itemsize
        else:
            pos += dt(p.dtype).itemsize
    fields, it = [], iter(lengths)
    for i, p in enumerate(props):
        if p.is_list:
            k = next(it)
            fields += [(f"n{i}", dt(p.count_dtype)), (f"v{i}", dt(p.dtype), (k,))]
        else:
            fields.append((f"v{i}", dt(p.dtype)))
    record = np.dtype(fields)
    if offset + count * record.itemsize <= len(data):
        arr = np.frombuffer(data, record, count, offset)
        list_index = [i for i, p in enumerate(props) if p.is_list]
        k_of = dict(zip(list_index, lengths))
        if all((arr[f"n{i}"] == k_of[i]).all() for i in list_index):
            result = {}
            for i, p in enumerate(props):
                v = arr[f"v{i}"].astype(p.dtype)  # native byte order, owned copy
                result[p.name] = (v.reshape(-1), np.full(count, k_of[i], np.int64)) if p.is_list else v
            return result, offset + count * record.itemsize
    # Mixed list lengths (e.g. triangles and quads): walk the records one by one with
    # struct (a few microseconds per record; binary meshes rarely need this path).
    codes = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}
    values = {p.name: [] for p in props}
    counts = {p.name: np.zeros(count, np.int64) for p in props if p.is_list}
    try:
        for r in range(count):
            for p in props:
                if p.is_list:
                    (k,) = struct.unpack_from(endian + codes[p.count_dtype], data, offset)
                    offset += dt(p.count_dtype).itemsize
                    fmt = f"{endian}{k}{codes[p.dtype]}"
                    values[p.name].extend(struct.unpack_from(fmt, data, offset))
                    counts[p.name][r] = k
                    offset += struct.calcsize(fmt)
                else:
                    fmt = endian + codes[p.dtype]
                    values[p.name].append(struct.unpack_from(fmt, data, offset)[0])
                    offset += struct.calcsize(fmt)
    except struct.error:
        raise truncated() from None
    result = {}
    for p in props:
        flat = np.array(values[p.name], dtype=p.dtype)
        result[p.name] = (flat, counts[p.name]) if p.is_list else flat
    return result, offset


def _ply_ascii_element(path, name, text: _TextLines, rows: np.ndarray, props) -> dict:
    """Decode one ASCII element from its data lines ``rows`` of ``text`` (one record each)."""
    count = len(rows)

    def malformed(detail):
        return InputError(path, f"malformed PLY data in element '{name}': {detail}")

    if count == 0:
        return {
            p.name: (np.zeros(0, p.dtype), np.zeros(0, np.int64)) if p.is_list else np.zeros(0, p.dtype) for p in props
        }
    ntok = text.ntok()[rows]
    flat = None
    if all(np.dtype(p.dtype).kind in "iu" for p in props):
        flat = text.numbers(rows, dtype=np.int64)  # integer parsing is twice as fast
    if flat is None or flat.size != ntok.sum():  # e.g. "3.0" written for an int
        flat = text.numbers(rows)
    if flat.size != ntok.sum():
        raise malformed("a value is not a number")
    if not any(p.is_list for p in props):
        if (ntok != len(props)).any():
            raise malformed(f"record {int(np.argmax(ntok != len(props)))} does not have {len(props)} values")
        table = flat.reshape(count, len(props))
        return {p.name: table[:, i].astype(p.dtype) for i, p in enumerate(props)}
    # Layout of the first record: where each property starts and how long its list is.
    pos, layout = 0, []
    for p in props:
        if p.is_list:
            if pos >= ntok[0]:
                raise malformed("the first record is too short")
            k = int(flat[pos])
            layout.append((pos + 1, k))
            pos += 1 + k
        else:
            layout.append((pos, 1))
            pos += 1
    if (ntok == pos).all():
        table = flat.reshape(count, pos)
        if all((table[:, s - 1] == k).all() for (s, k), p in zip(layout, props) if p.is_list):
            return {
                p.name: (table[:, s : s + k].astype(p.dtype).reshape(-1), np.full(count, k, np.int64))
                if p.is_list
                else table[:, s].astype(p.dtype)
                for (s, k), p in zip(layout, props)
            }
    # Mixed list lengths: walk each record's numbers.
    starts = np.cumsum(ntok) - ntok
    values = {p.name: [] for p in props}
    counts = {p.name: np.zeros(count, np.int64) for p in props if p.is_list}
    for r in range(count):
        rec = flat[starts[r] : starts[r] + ntok[r]]
        pos = 0
        for p in props:
            k = int(rec[pos]) if p.is_list and pos < len(rec) else 0
            if pos + (1 + k if p.is_list else 1) > len(rec):
                raise malformed(f"record {r} is too short")
            if p.is_list:
                values[p.name].append(rec[pos + 1 : pos + 1 + k])
                counts[p.name][r] = k
                pos += 1 + k
            else:
                values[p.name].append(rec[pos : pos + 1])
                pos += 1
    return {
        p.name: (np.concatenate(values[p.name]).astype(p.dtype), counts[p.name])
        if p.is_list
        else np.concatenate(values[p.name]).astype(p.dtype)
        for p in props
    }


def _color_channels(props: dict):
    """(n, 3) float32 colours in [0, 1] from red/green/blue-like properties, or None."""
    for names in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")):
        if all(n in props and isinstance(props[n], np.ndarray) for n in names):
            chans = [props[n] for n in names]
            kind = chans[0].dtype
            rgb = np.stack(chans, axis=1).astype(np.float64)
            if kind.kind in "iu":
                rgb /= float(np.iinfo(kind).max)  # uchar 255, ushort 65535
            return rgb.astype(np.float32)
    return None


def _read_ply_mesh(path):
    """(vertices (n,3) float64, faces (m,3) int64, colours (n,3) float32 or None)."""
    elements = _read_ply(path)
    if "vertex" not in elements:
        raise InputError(path, "PLY file has no 'vertex' element")
    vprops = elements["vertex"]
    missing = [c for c in "xyz" if not isinstance(vprops.get(c), np.ndarray)]
    if missing:
        raise InputError(path, f"PLY vertices have no '{missing[0]}' property")
    vertices = np.stack([vprops["x"], vprops["y"], vprops["z"]], axis=1).astype(np.float64)
    faces = np.zeros((0, 3), np.int64)
    fprops = elements.get("face", {})
    for key in _FACE_LISTS:
        if isinstance(fprops.get(key), tuple):
            flat, counts = fprops[key]
            if (counts < 3).any():
                log.warning("%s: skipped %d faces with fewer than 3 corners", path, int((counts < 3).sum()))
            faces = fan_triangulate(flat, counts)
            break
    return vertices, faces, _color_channels(vprops)


# --------------------------------------------------------------------------- OBJ


def _first_bad_line(path, text: _TextLines, index, what: str, min_numbers: int) -> InputError:
    """InputError naming the first of lines ``index`` that is not ``min_numbers`` numbers."""
    for i in index:
        words = text.text(i).split()[1:]
        try:
            [float(w) for w in words]
        except ValueError:
            return InputError(path, f"line {i + 1}: malformed {what} '{text.text(i).decode(errors='replace')}'")
        if len(words) < min_numbers:
            return InputError(path, f"line {i + 1}: a {what} needs at least {min_numbers} numbers")
    return InputError(path, f"malformed {what} lines")


def _number_table(path, text: _TextLines, index, skip: int, what: str, min_numbers: int):
    """The numbers after the keyword (``skip`` bytes) of each of lines ``index``.

    Returns
    -------
    flat : (total,) float64, all numbers line after line
    starts : (k,) int64, offset of each line's first number in ``flat``
    ntok : (k,) int64, numbers per line
    """
    flat, ntok = text.numbers(index, skip), text.ntok()[index] - 1  # minus the keyword
    if flat.size != ntok.sum() or (ntok < min_numbers).any():
        raise _first_bad_line(path, text, index, what, min_numbers)
    return flat, np.cumsum(ntok) - ntok, ntok


def _face_corners(path, text: _TextLines, f_index):
    """Corner indices of the ``f`` lines as written (1-based, maybe negative, 0 = absent).

    Returns
    -------
    corners : (c, 3) int64, columns v, vt, vn of every corner, face after face
    ncorner : (f,) int64, corners per face
    """
    block = text.block(f_index, skip=1)
    ncorner = text.ntok()[f_index] - 1  # minus the keyword
    total = int(ncorner.sum())
    corners = np.zeros((total, 3), np.int64)
    # Fast path: every corner has the slash form of the first one ("a", "a/b", "a/b/c",
    # "a//c"); checked exactly by counting the slashes of each token.
    token_pos = np.flatnonzero(_token_starts(block))
    slashes = (
        np.add.reduceat(block == ord("/"), token_pos, dtype=np.int32)
        if len(token_pos) == total and total
        else np.zeros(0, np.int64)
    )
    if len(slashes) and (slashes == slashes[0]).all() and slashes[0] <= 2:
        nfield = int(slashes[0]) + 1
        flat = _parse_numbers(block.tobytes().replace(b"//", b"/0/").replace(b"/", b" "), np.int64)
        if flat.size == total * nfield:
            corners[:, :nfield] = flat.reshape(total, nfield)
            return corners, ncorner
    # Mixed forms (or garbage): token by token, with the line number on failure.
    c = 0
    for i in f_index:
        for word in text.text(i).split()[1:]:
            try:
                parts = [int(p) if p else 0 for p in word.split(b"/")]
                if len(parts) > 3:
                    raise ValueError
            except ValueError:
                raise InputError(
                    path, f"line {i + 1}: malformed face corner '{word.decode(errors='replace')}'"
                ) from None
            corners[c, : len(parts)] = parts
            c += 1
    return corners, ncorner


def _resolve_obj_index(idx: np.ndarray, count_before: np.ndarray) -> np.ndarray:
    """OBJ indices -> 0-based: 1-based positive, or negative = counted back from the
    ``count_before`` elements defined before the face (0, 'absent', becomes -1)."""
    out = idx - 1
    neg = idx < 0
    out[neg] = count_before[neg] + idx[neg]
    return out


def _read_mtl(mtl_path: Path) -> dict:
    """Material name -> diffuse texture path (or None) of one .mtl file."""
    textures, current = {}, None
    for line in mtl_path.read_text(errors="replace").splitlines():
        words = line.split()
        if not words:
            continue
        key = words[0].lower()
        if key == "newmtl" and len(words) > 1:
            current = line.split(None, 1)[1].strip()
            textures[current] = None
        elif key == "map_kd" and current is not None and len(words) > 1:
            # Options (-s, -o, -bm ...) precede the file name; a name may hold spaces.
            rest = line.split(None, 1)[1].strip().replace("\\", "/")
            whole, last = mtl_path.parent / rest, mtl_path.parent / words[-1].replace("\\", "/")
            textures[current] = whole if whole.is_file() else last
    return textures


def _load_texture(path: Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] of a PNG/JPG texture."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(path, "cannot read this texture image")
    return img[:, :, ::-1].astype(np.float32) / 255.0


def sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup.

    Parameters
    ----------
    image : (H, W, C) float
        Row 0 is the top of the texture.
    uv : (n, 2) float
        OBJ/OpenGL texture coordinates: u right, v up, (0, 0) = bottom-left corner.
        Values outside [0, 1] repeat (the OBJ default).

    Returns
    -------
    (n, C) float32
    """
    h, w = image.shape[:2]
    uv = np.asarray(uv, dtype=np.float64)
    outside = (uv < 0.0) | (uv > 1.0)
    uv = np.where(outside, uv - np.floor(uv), uv)
    # Texel centres sit at (i + 0.5) / size; clamp to the edge texels inside [0, 1].
    x = np.clip(uv[:, 0] * w - 0.5, 0.0, w - 1.0)
    y = np.clip((1.0 - uv[:, 1]) * h - 0.5, 0.0, h - 1.0)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return (top * (1 - fy) + bottom * fy).astype(np.float32)


def _read_obj(path: Path):
    """(vertices (n,3) float64, faces (m,3) int64, colours (n,3) float32 or None)."""
    data = path.read_bytes()
    if b"\0" in data[:4096]:
        raise InputError(path, "not a text OBJ file (it holds binary data)")
    if b"\r" in data and b"\n" not in data:  # classic Mac line ends
        data = data.replace(b"\r", b"\n")
    text = _TextLines(data)
    if np.isin(text.head(0), (32, 9)).any():  # indented lines: classify after stripping
        text = _TextLines(b"\n".join(ln.lstrip() for ln in data.split(b"\n")))
    # Classify every line by its first bytes in one vectorised pass.
    c0, c1, c2 = text.head(0), text.head(1), text.head(2)
    space1, space2 = np.isin(c1, (32, 9)), np.isin(c2, (32, 9))
    v_index = np.flatnonzero((c0 == ord("v")) & space1)
    vt_index = np.flatnonzero((c0 == ord("v")) & (c1 == ord("t")) & space2)
    f_index = np.flatnonzero((c0 == ord("f")) & space1)
    if len(v_index) == 0:
        raise InputError(path, "the mesh is empty (no 'v' vertex lines): an empty file or not an OBJ mesh")

    flat, starts, ntok = _number_table(path, text, v_index, 1, "vertex", 3)
    vertices = np.stack([flat[starts], flat[starts + 1], flat[starts + 2]], axis=1)
    colors = None
    has_rgb = ntok >= 6  # "v x y z r g b"; 4 numbers are "x y z w"
    if has_rgb.any():
        colors = np.full((len(v_index), 3), GREY, np.float64)
        s = starts[has_rgb]
        colors[has_rgb] = _unit_colors(path, np.stack([flat[s + 3], flat[s + 4], flat[s + 5]], axis=1))
    if len(f_index) == 0:
        return vertices, np.zeros((0, 3), np.int64), None if colors is None else colors.astype(np.float32)

    corners, ncorner = _face_corners(path, text, f_index)
    if (corners[:, 0] == 0).any():
        raise InputError(path, "a face has vertex index 0 (OBJ indices start at 1)")
    line_of_corner = np.repeat(f_index, ncorner)
    # Negative indices count back from the last vertex defined before the face's line.
    corner_v = _resolve_obj_index(corners[:, 0], np.searchsorted(v_index, line_of_corner))
    if (ncorner < 3).any():
        log.warning("%s: skipped %d faces with fewer than 3 corners", path, int((ncorner < 3).sum()))
    faces = fan_triangulate(corner_v, ncorner)

    textured = _texture_colors(path, data, text, vt_index, corners, corner_v, line_of_corner, len(vertices))
    if textured is not None:
        tex_rgb, has_tex = textured
        if colors is None:
            colors = np.full((len(vertices), 3), GREY, np.float64)
        colors[has_tex] = tex_rgb[has_tex]
    return vertices, faces, None if colors is None else colors.astype(np.float32)


def _keyword_lines(data: bytes, text: _TextLines, keyword: bytes):
    """(line numbers, rest-of-line strings) of the lines starting with ``keyword``."""
    if keyword not in data:  # a C substring search; the regex below is slower
        return np.zeros(0, np.int64), []
    found = [
        (m.start(), m.group(1).decode(errors="replace").strip())
        for m in re.finditer(rb"^" + keyword + rb"[ \t]+([^\r\n]*)", data, re.M)
    ]
    lines = np.searchsorted(text.start, [f[0] for f in found], side="right") - 1
    return lines.astype(np.int64), [f[1] for f in found]


def _texture_colors(path, data, text, vt_index, corners, corner_v, line_of_corner, n_vertices):
    """Per-vertex colours sampled from the ``map_Kd`` textures, or None without any.

    Each textured corner samples its material's texture (bilinear) at its UV; a vertex
    gets the mean over the corners that use it.

    Returns
    -------
    (rgb (n, 3) float64, has_texture (n,) bool) or None
    """
    _, libraries = _keyword_lines(data, text, b"mtllib")
    use_lines, use_names = _keyword_lines(data, text, b"usemtl")
    if not libraries or not use_names or len(vt_index) == 0:
        return None
    textures = {}
    for rest in libraries:
        # A library name may hold spaces; otherwise the line may list several files.
        for name in [rest] if (path.parent / rest).is_file() else rest.split():
            mtl_path = path.parent / name
            if mtl_path.is_file():
                textures.update(_read_mtl(mtl_path))
            else:
                log.warning("%s: material library %s not found; texture colours skipped", path, mtl_path)
    # Material of each corner: the last usemtl before its face's line (-1: none).
    mat_of_corner = np.searchsorted(use_lines, line_of_corner) - 1
    flat, starts, ntok = _number_table(path, text, vt_index, 2, "texture coordinate", 1)
    uv = np.zeros((len(vt_index), 2))
    uv[:, 0] = flat[starts]
    two = ntok >= 2
    uv[two, 1] = flat[starts[two] + 1]
    corner_vt = _resolve_obj_index(corners[:, 1], np.searchsorted(vt_index, line_of_corner))
    has_vt = corners[:, 1] != 0
    if has_vt.any() and (corner_vt[has_vt].min() < 0 or corner_vt[has_vt].max() >= len(uv)):
        raise InputError(path, f"a face refers to a texture coordinate past the {len(uv)} 'vt' lines")
    sums, hits, images = np.zeros((n_vertices, 3)), np.zeros(n_vertices), {}
    ok_v = (corner_v >= 0) & (corner_v < n_vertices)  # bad indices: reported by the mesh check
    for m, name in enumerate(use_names):
        tex_path = textures.get(name)
        pick = (mat_of_corner == m) & has_vt & ok_v
        if tex_path is None or not pick.any():
            continue
        if tex_path not in images:
            images[tex_path] = _load_texture(tex_path) if tex_path.is_file() else None
            if images[tex_path] is None:
                log.warning("%s: texture %s not found; its faces keep vertex colours", path, tex_path)
        if images[tex_path] is None:
            continue
        rgb = sample_bilinear(images[tex_path], uv[corner_vt[pick]])
        v = corner_v[pick]
        for ch in range(3):
            sums[:, ch] += np.bincount(v, weights=rgb[:, ch], minlength=n_vertices)
        hits += np.bincount(v, minlength=n_vertices)
    if not hits.any():
        return None
    has = hits > 0
    sums[has] /= hits[has, None]
    return sums, has


# --------------------------------------------------------------------------- glTF

# glTF is +Y up; our scans are +Z up (Blender's importer applies the same rotation).
_GLTF_TO_ZUP = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def _read_gltf(path: Path):
    """(vertices, faces, colours or None) of every triangle primitive, in node order."""
    import trimesh

    try:
        scene = trimesh.load_scene(str(path), process=False)
    except Exception as exc:  # trimesh raises many types for a broken file
        raise InputError(path, f"cannot read this glTF file ({type(exc).__name__}: {exc})") from None
    verts, faces, cols, offset, any_color = [], [], [], 0, False
    for node in scene.graph.nodes_geometry:
        T, geom_name = scene.graph[node]
        mesh = scene.geometry[geom_name]
        if not isinstance(mesh, trimesh.Trimesh):
            continue
        v = np.asarray(mesh.vertices, np.float64) @ np.asarray(T)[:3, :3].T + np.asarray(T)[:3, 3]
        verts.append(v @ _GLTF_TO_ZUP.T)
        faces.append(np.asarray(mesh.faces, np.int64) + offset)
        offset += len(v)
        rgb = _gltf_vertex_colors(mesh)
        any_color |= rgb is not None
        cols.append(np.full((len(v), 3), GREY, np.float32) if rgb is None else rgb)
    if not verts:
        raise InputError(path, "the mesh is empty (no triangle geometry in this glTF file)")
    return (np.concatenate(verts), np.concatenate(faces), np.concatenate(cols) if any_color else None)


def _gltf_vertex_colors(mesh):
    """(n, 3) float32 colours of a trimesh mesh: COLOR_0, else its texture, else None."""
    vis = mesh.visual
    if vis.kind == "vertex":
        return np.asarray(vis.vertex_colors, np.float32)[:, :3] / 255.0
    if vis.kind == "texture":
        raw = vis.vertex_attributes.get("color") if hasattr(vis, "vertex_attributes") else None
        if raw is not None:  # COLOR_0 beside a texture: trimesh keeps it raw
            raw = np.asarray(raw)
            scale = float(np.iinfo(raw.dtype).max) if raw.dtype.kind in "iu" else 1.0
            return (raw[:, :3] / scale).astype(np.float32)
        if vis.uv is not None:
            return np.asarray(vis.to_color().vertex_colors, np.float32)[:, :3] / 255.0
    return None


# The readers' boundary (see io_guard): any input loads as a valid value or raises InputError.
from .io_guard import check_ply_properties, check_scan, guarded  # noqa: E402

read_mesh = guarded(check_scan)(read_mesh)
read_ply_properties = guarded(check_ply_properties)(read_ply_properties)
