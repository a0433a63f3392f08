"""Fuzzing the input readers: any bytes give a valid value or an InputError.

The property, for every reader (PLY, OBJ, ``_info.txt`` and pose files through
``load_frames``, ``3RScan.json``, ``frames.json``, transform files): whatever the input
bytes, the reader either returns a valid value (finite (n, 3) float64 vertices, faces in
range, colours in [0, 1], rigid poses, sane intrinsics ...) or raises
:class:`addon.core.errors.InputError` with a one-line message naming a file. Anything else
is a failure: another exception, an invalid value, more than ``HANG_SECONDS`` of work, or
more than ``MEMORY_LIMIT`` bytes allocated (a header claiming billions of vertices must
fail fast, not allocate).

Inputs come from structured strategies (near-valid files built from a random spec, then
mutated: flipped bytes, truncation, junk lines, number tokens replaced by huge counts,
NaN/inf, negative or overflowing indices, unicode), from mutations of the corpus files,
and from plain random bytes. The fast property tests (``tests/core/test_fuzz_readers.py``)
and this long run share everything here.

Usage::

    python tests/fuzz.py --reader ply --minutes 10      # or --examples 100000
    python tests/fuzz.py --replay                      # replay the whole corpus
    python tests/fuzz.py --write-seeds                 # rewrite the seed corpus
    python tests/fuzz.py --filesystem --examples 2000  # the output folders (tests/fuzz_outputs.py)

Each new failure (a signature not seen before: kind, exception type and the reader
function it came from) is shrunk by Hypothesis and saved as a regression case under
``tests/core/fuzz_corpus/<reader>/found-<signature>-<hash>`` (a file, or a folder for
multi-file cases); ``tests/core/test_fuzz_regressions.py`` replays them. Corpus naming:
``valid-*`` must load, ``broken-*`` must raise InputError, ``found-*`` may do either.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import logging
import math
import os
import re
import resource
import signal
import struct
import sys
import tempfile
import threading
import time
import traceback
import tracemalloc
import warnings
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")  # broken images are the point: no log spam

import numpy as np
from hypothesis import (
    HealthCheck,
    Phase,
    Verbosity,
    given,
    seed as hypothesis_seed,
    settings,
    strategies as st,
)

REPO = Path(__file__).resolve().parents[1]
if __package__ in (None, ""):  # run as a script: make the repo root importable
    sys.path.insert(0, str(REPO))

from addon.core.errors import InputError  # noqa: E402
from addon.core.geometry import is_rigid  # noqa: E402
from addon.core.io_3rscan import (  # noqa: E402
    ScanPair,
    find_rescan,
    load_3rscan_pair,
    load_frames,
    read_3rscan_index,
    read_frames_json,
    read_transform_file,
)
from addon.core.io_mesh import read_mesh, read_ply_properties  # noqa: E402
from addon.core.scan import Frames, Intrinsics, Scan  # noqa: E402

CORPUS = REPO / "tests" / "core" / "fuzz_corpus"
HANG_SECONDS = 5.0  # a reader working longer than this on a tiny input hangs
MEMORY_LIMIT = 256 << 20  # bytes traced during one read; inputs are < 100 kB
MAX_IMAGE_SIDE = 1 << 16  # intrinsics wider or taller than this are nonsense (renders would not fit)
MAX_MESSAGE = 1000  # characters: an InputError is one readable line

Tree = dict  # relative posix path -> bytes (a file) or None (an empty folder)


# =========================================================================== failures


class InvalidValue(Exception):
    """A reader returned a value that breaks its contract (``key`` names the check)."""

    def __init__(self, key: str, detail: str):
        self.key, self.detail = key, detail
        super().__init__(f"{key}: {detail}")


class Failure(Exception):
    """One input broke the property.

    Attributes
    ----------
    kind : 'crash' | 'invalid' | 'hang' | 'memory'
    signature : str
        What identifies the bug across inputs (deduplication), e.g.
        ``crash:ValueError@_ply_ascii_element:489``.
    slug : str
        A file-name-safe short form of the signature, for corpus case names.
    """

    def __init__(self, kind: str, signature: str, slug: str, detail: str):
        self.kind, self.signature, self.slug, self.detail = kind, signature, slug, detail
        super().__init__(f"{signature}: {detail}")


class _Hang(BaseException):
    """Raised by the alarm inside a reader (BaseException: no reader may swallow it)."""


def expect(condition, key: str, detail: str) -> None:
    """Raise :class:`InvalidValue` ``key`` unless ``condition``."""
    if not condition:
        raise InvalidValue(key, detail)


# =========================================================================== value checks


def check_scan(scan) -> None:
    """A mesh reader's value: finite (n>=1, 3) float64 vertices, (m, 3) int64 faces in
    0..n-1, (n, 3) float32 colours in [0, 1]."""
    expect(isinstance(scan, Scan), "scan.type", f"not a Scan: {type(scan).__name__}")
    v, f, c = scan.vertices, scan.faces, scan.colors
    expect(
        isinstance(v, np.ndarray) and v.dtype == np.float64 and v.ndim == 2 and v.shape[1] == 3,
        "scan.vertices-shape",
        f"vertices {getattr(v, 'shape', None)} {getattr(v, 'dtype', None)}",
    )
    n = len(v)
    expect(n >= 1, "scan.empty", "a mesh without vertices was accepted")
    expect(bool(np.isfinite(v).all()), "scan.vertices-finite", "non-finite vertex coordinates")
    expect(f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3, "scan.faces-shape", f"faces {f.shape} {f.dtype}")
    if len(f):
        expect(
            int(f.min()) >= 0 and int(f.max()) < n,
            "scan.faces-range",
            f"face indices {int(f.min())}..{int(f.max())} for {n} vertices",
        )
    expect(c.dtype == np.float32 and c.shape == (n, 3), "scan.colors-shape", f"colours {c.shape} {c.dtype}")
    expect(bool(np.isfinite(c).all()), "scan.colors-finite", "NaN or infinite vertex colours")
    expect(bool((c >= 0).all() and (c <= 1).all()), "scan.colors-range", "colours outside [0, 1]")


def check_ply_properties(props, scan: Optional[Scan]) -> None:
    """``read_ply_properties``: name -> (n,) arrays of one length; x, y, z equal to the
    vertices ``read_mesh`` gave for the same file (when it gave any)."""
    expect(isinstance(props, dict), "ply-props.type", f"not a dict: {type(props).__name__}")
    lengths = set()
    for name, values in props.items():
        expect(
            isinstance(name, str) and isinstance(values, np.ndarray) and values.ndim == 1,
            "ply-props.arrays",
            f"property {name!r} is not a 1-D array",
        )
        lengths.add(len(values))
    expect(len(lengths) <= 1, "ply-props.lengths", f"properties of different lengths {sorted(lengths)}")
    if scan is not None:
        for axis, name in enumerate("xyz"):
            expect(
                name in props and np.array_equal(props[name].astype(np.float64), scan.vertices[:, axis]),
                "ply-props.consistent",
                f"property {name} differs from read_mesh's vertices",
            )


def check_intrinsics(intr, key: str) -> None:
    """Positive finite focal lengths, finite principal point, 1..MAX_IMAGE_SIDE pixels."""
    expect(isinstance(intr, Intrinsics), f"{key}.type", f"not Intrinsics: {type(intr).__name__}")
    numbers = (intr.fx, intr.fy, intr.cx, intr.cy)
    expect(
        all(isinstance(x, (int, float, np.floating)) and math.isfinite(x) for x in numbers),
        f"{key}.finite",
        f"non-finite intrinsics {numbers}",
    )
    expect(intr.fx > 0 and intr.fy > 0, f"{key}.focal", f"focal lengths {intr.fx}, {intr.fy}")
    for side in (intr.width, intr.height):
        expect(
            isinstance(side, (int, np.integer)) and 1 <= side <= MAX_IMAGE_SIDE,
            f"{key}.size",
            f"image size {intr.width} x {intr.height}",
        )


def check_frames(frames) -> None:
    """Frames: n >= 1 rigid (4, 4) float64 poses, one name each, image lists of n
    existing files (or None), sane intrinsics, a positive finite depth shift."""
    expect(isinstance(frames, Frames), "frames.type", f"not Frames: {type(frames).__name__}")
    check_intrinsics(frames.intrinsics, "frames.intrinsics")
    if frames.depth_intrinsics is not None:
        check_intrinsics(frames.depth_intrinsics, "frames.depth-intrinsics")
    poses = frames.poses
    expect(
        poses.dtype == np.float64 and poses.ndim == 3 and poses.shape[1:] == (4, 4) and len(poses) >= 1,
        "frames.poses-shape",
        f"poses {poses.shape}",
    )
    expect(all(is_rigid(p) for p in poses), "frames.poses-rigid", "a pose is not rigid or not finite")
    expect(
        len(frames.names) == len(poses) and all(isinstance(n, str) for n in frames.names),
        "frames.names",
        f"{len(frames.names)} names for {len(poses)} poses",
    )
    for kind, paths in (("color", frames.color_paths), ("depth", frames.depth_paths)):
        if paths is not None:
            expect(
                isinstance(paths, list) and len(paths) == len(poses),
                f"frames.{kind}-paths",
                f"{kind} paths do not match the poses",
            )
            expect(
                all(isinstance(p, str) and os.path.isfile(p) for p in paths),
                f"frames.{kind}-files",
                f"a {kind} path is not an existing file",
            )
    expect(
        isinstance(frames.depth_shift, float) and math.isfinite(frames.depth_shift) and frames.depth_shift > 0,
        "frames.depth-shift",
        f"depth shift {frames.depth_shift!r}",
    )


def check_transform(T) -> None:
    """A (4, 4) float64 rigid, finite transform."""
    expect(
        isinstance(T, np.ndarray) and T.dtype == np.float64 and T.shape == (4, 4),
        "transform.shape",
        f"transform {getattr(T, 'shape', None)}",
    )
    expect(is_rigid(T), "transform.rigid", "the transform is not rigid or not finite")


def _is_real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def check_index(entries) -> None:
    """``read_3rscan_index``: a list of entries with string ids; transforms 16 finite numbers."""
    expect(isinstance(entries, list), "index.type", f"not a list: {type(entries).__name__}")
    for e in entries:
        expect(
            isinstance(e, dict) and isinstance(e.get("reference"), str),
            "index.reference-id",
            f"an entry's 'reference' is not a string id: {str(e)[:80]}",
        )
        scans = e.get("scans", [])
        expect(isinstance(scans, list), "index.scans", "'scans' is not a list")
        for s in scans:
            expect(
                isinstance(s, dict) and isinstance(s.get("reference"), str),
                "index.rescan-id",
                f"a rescan's 'reference' is not a string id: {str(s)[:80]}",
            )
            if "transform" in s:
                t = s["transform"]
                expect(
                    isinstance(t, list) and len(t) == 16 and all(_is_real(x) for x in t),
                    "index.transform",
                    "a transform that is not 16 finite numbers was accepted",
                )


def check_found(found, query: str) -> None:
    """``find_rescan``: (reference id, the entry of ``query``)."""
    expect(isinstance(found, tuple) and len(found) == 2, "find.type", f"not a pair: {found!r}"[:120])
    ref_id, entry = found
    expect(isinstance(ref_id, str), "find.reference-id", f"reference id {ref_id!r}"[:120])
    expect(
        isinstance(entry, dict) and entry.get("reference") == query,
        "find.entry",
        "the returned entry is not the one asked for",
    )


def check_pair(pair) -> None:
    """``load_3rscan_pair``: two valid scans, a rigid transform, valid rescan frames."""
    expect(isinstance(pair, ScanPair), "pair.type", f"not a ScanPair: {type(pair).__name__}")
    check_scan(pair.reference)
    check_scan(pair.rescan)
    check_transform(pair.transform)
    if pair.rescan.frames is not None:
        check_frames(pair.rescan.frames)


def check_message(error: InputError) -> None:
    """An InputError names a file and is one readable line: its problem part stays short
    (the file's name is whatever the user gave, however long)."""
    text = str(error)
    expect(bool(error.path), "inputerror.path", f"no file named: {text[:120]!r}")
    expect("\n" not in text and "\r" not in text, "inputerror.one-line", f"multi-line message {text[:200]!r}")
    expect(
        len(error.problem) <= MAX_MESSAGE,
        "inputerror.length",
        f"a {len(error.problem)}-character problem: {error.problem[:120]!r}",
    )


# =========================================================================== trees and cases


def tree_hash(tree: Tree) -> str:
    """8 hex digits identifying a tree's content."""
    h = hashlib.sha1()
    for name in sorted(tree):
        h.update(name.encode() + b"\0" + (b"<dir>" if tree[name] is None else tree[name]) + b"\0")
    return h.hexdigest()[:8]


def write_tree(root: Path, tree: Tree) -> None:
    """Write ``tree`` under ``root``: ``name -> bytes`` files, ``name/ -> None`` folders."""
    for name, data in tree.items():
        parts = Path(name).parts
        if not parts or Path(name).is_absolute() or ".." in parts:
            raise ValueError(f"tree names must be relative and stay inside: {name!r}")
        target = root / name
        if data is None:
            target.mkdir(parents=True, exist_ok=True)
        else:
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(data)


def read_tree(folder: Path) -> Tree:
    """The tree stored in ``folder`` (inverse of :func:`write_tree`)."""
    tree = {}
    for path in sorted(folder.rglob("*")):
        rel = path.relative_to(folder).as_posix()
        if path.is_file():
            tree[rel] = path.read_bytes()
        elif path.is_dir() and not any(path.iterdir()):
            tree[rel + "/"] = None
    return tree


@contextlib.contextmanager
def address_space_cap(extra_bytes: int = 4 << 30):
    """Cap this process's virtual memory at its current size plus ``extra_bytes``.

    A safety net for the shared machine: a reader that really touches gigabytes gets a
    MemoryError (a failure) instead of pushing the machine into swap or the OOM killer.
    """
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    with open("/proc/self/statm") as fh:
        current = int(fh.read().split()[0]) * resource.getpagesize()
    cap = current + extra_bytes
    if hard != resource.RLIM_INFINITY:
        cap = min(cap, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _scratch_dir() -> Optional[str]:
    """/dev/shm when usable (examples write and read small files by the thousand)."""
    return "/dev/shm" if os.access("/dev/shm", os.W_OK) else None


@dataclass
class Outcome:
    """What a target's readers did with one input.

    Attributes
    ----------
    status : 'ok' | 'input_error'
        The main reader's result (``read_mesh``, ``load_frames``, ``load_3rscan_pair`` ...).
    calls : dict str -> str
        Every reader called: ``ok`` or ``InputError: <message>``.
    """

    status: str
    calls: dict = field(default_factory=dict)


def _attempt(calls: dict, name: str, fn, *args, **kwargs):
    """Call a reader; an InputError is a valid answer (checked for a good message)."""
    try:
        value = fn(*args, **kwargs)
    except InputError as exc:
        check_message(exc)
        calls[name] = f"InputError: {exc}"
        return None, False
    calls[name] = "ok"
    return value, True


def _crash_signature(exc: BaseException):
    """(signature, slug) of an unexpected exception: its type and the innermost frame in
    the project's ``addon/`` code (the reader line that failed)."""
    frames = traceback.extract_tb(exc.__traceback__)
    inside = [f for f in frames if f"{os.sep}addon{os.sep}" in f.filename] or frames
    where = inside[-1] if inside else None
    func = where.name if where else "?"
    line = where.lineno if where else 0
    name = type(exc).__name__
    return f"crash:{name}@{func}:{line}", re.sub(r"[^A-Za-z0-9_]+", "-", f"{name}-{func}").strip("-")


def run_case(
    target: "Target", tree: Tree, time_limit: float = HANG_SECONDS, memory_limit: int = MEMORY_LIMIT
) -> Outcome:
    """Write ``tree`` to a fresh folder, run ``target``'s readers on it and check them.

    Returns the :class:`Outcome` when the property holds; raises :class:`Failure`
    otherwise (another exception, an invalid value or message, more than ``time_limit``
    seconds, more than ``memory_limit`` bytes allocated and traced).
    """
    failure = None
    with tempfile.TemporaryDirectory(prefix=f"fuzz-{target.name}-", dir=_scratch_dir()) as tmp:
        root = Path(tmp)
        write_tree(root, tree)
        tracing = tracemalloc.is_tracing()
        if not tracing:
            tracemalloc.start()
        tracemalloc.reset_peak()
        base = tracemalloc.get_traced_memory()[0]
        alarm = _arm_alarm(time_limit)
        start = time.perf_counter()
        try:
            outcome = target.run(root)
        except _Hang:
            failure = Failure("hang", f"hang:{target.name}", "hang", f"still working after {time_limit:g} s")
        except InvalidValue as exc:
            failure = Failure("invalid", f"invalid:{exc.key}", "invalid-" + exc.key.replace(".", "-"), exc.detail)
        except Exception as exc:  # noqa: BLE001 -- any other exception is the failure we look for
            signature, slug = _crash_signature(exc)
            # Raised here so its __context__ is the reader's exception: Hypothesis then
            # tells bugs apart by the reader line, not by this line.
            raise Failure("crash", signature, slug, f"{type(exc).__name__}: {str(exc)[:300]}") from exc
        finally:
            elapsed = time.perf_counter() - start
            _disarm_alarm(alarm)
            peak = tracemalloc.get_traced_memory()[1] - base
            if not tracing:
                tracemalloc.stop()
    if failure is None and elapsed > time_limit:  # a stall inside C code the alarm could not break
        failure = Failure("hang", f"hang:{target.name}", "hang", f"took {elapsed:.1f} s")
    if failure is None and peak > memory_limit:
        failure = Failure(
            "memory",
            f"memory:{target.name}",
            "memory",
            f"allocated {peak / 2**20:.0f} MiB reading a {_tree_size(tree)}-byte input",
        )
    if failure is not None:
        raise failure
    return outcome


def _tree_size(tree: Tree) -> int:
    return sum(len(v) for v in tree.values() if v is not None)


def _on_alarm(signum, frame):
    raise _Hang()


def _arm_alarm(seconds: float):
    """Start a SIGALRM timer (main thread only); returns what to restore, or None."""
    if threading.current_thread() is not threading.main_thread():
        return None
    previous = signal.signal(signal.SIGALRM, _on_alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    return previous


def _disarm_alarm(previous) -> None:
    if previous is not None:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


# =========================================================================== byte mutations

# Number tokens that break parsers: type limits, overflow, NaN/inf spellings, forms that
# Python's int()/float() accept but C parsers do not (and the reverse).
NUMBERS = [
    b"0",
    b"-0",
    b"1",
    b"-1",
    b"2",
    b"3",
    b"-5",
    b"255",
    b"256",
    b"-129",
    b"65535",
    b"65536",
    b"2147483647",
    b"2147483648",
    b"-2147483649",
    b"4294967295",
    b"4294967296",
    b"9223372036854775807",
    b"9223372036854775808",
    b"99999999999999999999",
    b"9" * 400,
    b"9" * 5000,
    b"1e308",
    b"1e309",
    b"-1e309",
    b"4e-320",
    b"nan",
    b"NaN",
    b"-nan",
    b"inf",
    b"-inf",
    b"Infinity",
    b"-Infinity",
    b"0x1A",
    b"1_000",
    "\u0661".encode(),
    b"1.5",
    b".5",
    b"5.",
    b"+3",
    b"3.0",
    b"1e5",
    b"1e-5",
]
# Bytes and short strings: separators, control bytes, invalid or odd UTF-8, syntax characters.
JUNK = [
    b" ",
    b"\t",
    b"\n",
    b"\r\n",
    b"\r",
    b"\x00",
    b"\x0b",
    b"\x0c",
    b"\x1f",
    b"\x7f",
    b"\xff",
    b"\xfe\xff",
    b"\xef\xbb\xbf",
    "\u00e9".encode(),
    "\u2028".encode(),
    b"\xc3",
    b"#",
    b"/",
    b"//",
    b"-",
    b"=",
    b",",
    b"[",
    b"]",
    b"{",
    b"}",
    b'"',
    b"\\",
    b":",
    b"a" * 300,
]
_NUMBER = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
_INTERESTING_BYTES = [0, 9, 10, 13, 32, 0x2D, 0x30, 0x39, 0x7F, 0x80, 0xFF]


def _line_starts(buf: bytearray) -> list:
    return [0] + [i + 1 for i, b in enumerate(buf) if b == 10]


@st.composite
def mutated(draw, data: bytes, lines=(), max_ops: int = 4) -> bytes:
    """``data`` after 0..``max_ops`` random edits: bit flips, interesting bytes, inserted
    tokens or format lines (``lines``), deleted/duplicated spans, truncation, a number
    token replaced by an interesting one, line deletion/duplication/swap."""
    buf = bytearray(data)
    tokens = NUMBERS + JUNK
    # Few edits most of the time: an input broken in one place reaches deeper code.
    for _ in range(draw(st.sampled_from([0, 0, 1, 1, 2, 3, max_ops]))):
        op = draw(
            st.sampled_from(
                ["flip", "set", "insert", "delete", "truncate", "duplicate", "number", "number", "line", "line"]
            )
        )
        pos = draw(st.integers(0, len(buf)))
        if op == "flip" and buf:
            buf[min(pos, len(buf) - 1)] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and buf:
            buf[min(pos, len(buf) - 1)] = draw(st.sampled_from(_INTERESTING_BYTES))
        elif op == "insert":
            token = draw(st.sampled_from(tokens) | st.binary(min_size=1, max_size=8))
            buf[pos:pos] = token
        elif op == "delete":
            del buf[pos : pos + draw(st.integers(1, 16))]
        elif op == "truncate":
            del buf[pos:]
        elif op == "duplicate":
            chunk = buf[pos : pos + draw(st.integers(1, 32))]
            at = draw(st.integers(0, len(buf)))
            buf[at:at] = chunk
        elif op == "number":
            found = list(_NUMBER.finditer(bytes(buf)))
            if found:
                m = found[draw(st.integers(0, len(found) - 1))]
                buf[m.start() : m.end()] = draw(st.sampled_from(NUMBERS))
        elif op == "line":
            starts = _line_starts(buf)
            i = draw(st.integers(0, len(starts) - 1))
            end = starts[i + 1] if i + 1 < len(starts) else len(buf)
            action = draw(st.sampled_from(["insert", "insert", "delete", "duplicate", "swap"]))
            if action == "insert":
                line = draw(st.sampled_from(list(lines) + [b"", b"# junk", b"\xff\xfe junk"]))
                buf[starts[i] : starts[i]] = line + b"\n"
            elif action == "delete":
                del buf[starts[i] : end]
            elif action == "duplicate":
                buf[starts[i] : starts[i]] = buf[starts[i] : end]
            else:
                j = draw(st.integers(0, len(starts) - 1))
                end_j = starts[j + 1] if j + 1 < len(starts) else len(buf)
                if j > i and end <= starts[j]:
                    a, b = bytes(buf[starts[i] : end]), bytes(buf[starts[j] : end_j])
                    buf[starts[j] : end_j] = a
                    buf[starts[i] : end] = b
    return bytes(buf)


@st.composite
def mutated_tree(draw, tree: Tree, focus, lines=(), max_ops: int = 4) -> Tree:
    """``tree`` with 0..2 of its ``focus`` files mutated by :func:`mutated`."""
    tree = dict(tree)
    names = [n for n in focus if tree.get(n) is not None]
    if names:
        for _ in range(draw(st.integers(0, 2))):
            name = draw(st.sampled_from(names))
            tree[name] = draw(mutated(tree[name], lines, max_ops))
    return tree


corpus_root = CORPUS  # the corpus strategies draw their mutation bases from (``--corpus``)


def corpus_trees(target: "Target") -> list:
    """Every case of ``target`` in the corpus, as trees (the bases for mutation)."""
    folder = corpus_root / target.name
    if not folder.is_dir():
        return []
    return [target.load_case(p) for p in sorted(folder.iterdir()) if not p.name.startswith(".")]


# =========================================================================== shared pieces


def _fmt(x, type_name: Optional[str] = None) -> str:
    """A number as a file would write it: ints plainly, floats by repr (nan, inf, 1e+300);
    a finite value of an integer PLY ``type_name`` as the integer it is stored as."""
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if type_name is not None and _PLY_SCALARS[type_name] not in "fd" and math.isfinite(x):
        return str(int(x))
    return repr(float(x))


special_floats = st.sampled_from(
    [float("nan"), float("inf"), float("-inf"), 1e300, -1e300, 1e-310, -0.0, 3.4e38, 3.5e38]
)


coordinates = st.floats(-100, 100, allow_nan=False, width=32)  # metres, exact in float32


def spiced(draw, clean: bool, good, bad):
    """The value strategy of one file: ``good`` in clean files and in three unclean files
    of four (so most files get past the value checks), else ``good`` or ``bad`` per value."""
    if clean or draw(st.integers(0, 3)):
        return good
    return st.one_of(good, bad)


@st.composite
def rotations(draw) -> np.ndarray:
    """(3, 3) float64 rotation from a drawn quaternion (identity for a near-zero one)."""
    q = np.array([draw(st.floats(-1, 1, allow_nan=False)) for _ in range(4)])
    norm = float(np.linalg.norm(q))
    if norm < 1e-3:
        return np.eye(3)
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


@st.composite
def rigid_transforms(draw) -> np.ndarray:
    """(4, 4) float64 rigid transform: a drawn rotation and a translation within 5 m."""
    T = np.eye(4)
    T[:3, :3] = draw(rotations())
    T[:3, 3] = [draw(st.floats(-5, 5, allow_nan=False)) for _ in range(3)]
    return T


@st.composite
def broken_matrices(draw, T: np.ndarray) -> list:
    """16 values (usually the rigid ``T`` row-major) with a drawn defect, or none."""
    values = T.reshape(-1).tolist()
    defect = draw(
        st.sampled_from(
            ["none", "none", "none", "scale", "reflect", "nan", "inf", "huge", "short", "long", "bottom", "zeros"]
        )
    )
    if defect == "scale":
        values = (T @ np.diag([1.01, 1, 1, 1])).reshape(-1).tolist()
    elif defect == "reflect":
        values = (T @ np.diag([-1.0, 1, 1, 1])).reshape(-1).tolist()
    elif defect in ("nan", "inf", "huge"):
        values[draw(st.integers(0, 15))] = {"nan": float("nan"), "inf": float("inf"), "huge": 1e300}[defect]
    elif defect == "short":
        values = values[: draw(st.integers(0, 15))]
    elif defect == "long":
        values = values + [0.0] * draw(st.integers(1, 4))
    elif defect == "bottom":
        values[12] = 0.5
    elif defect == "zeros":
        values = [0.0] * 16
    return values


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=6,
)


def _json_bytes(obj, indent=None) -> bytes:
    """JSON as a careless writer makes it: NaN/Infinity literals allowed, unicode kept."""
    return json.dumps(obj, allow_nan=True, indent=indent, ensure_ascii=False).encode("utf-8", "surrogatepass")


def _json_oddities():
    """Whole documents that trip JSON parsers: deep nesting, too many digits, BOM, ..."""
    return st.sampled_from(
        [
            b"[" * 3000,
            b'{"a":' * 3000,
            b"[" + b"1" * 5000 + b"]",
            b"\xef\xbb\xbf[]",
            b"[1e999]",
            b"[NaN]",
            b'"\\ud800"',
            b'["\\u0000"]',
            b"",
            b"null",
            b"{}",
            b"[]",
            b"[[]]",
            b"[{}]",
            b'{"a": 1, "a": 2}',
        ]
    )


def _png(w: int, h: int, idat: bytes) -> bytes:
    """A PNG claiming ``w`` x ``h`` RGB pixels with the given IDAT payload (valid CRCs)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
        + chunk(b"IDAT", idat)
        + chunk(b"IEND", b"")
    )


def _encode_image(ext: str, w: int, h: int, depth: bool = False) -> bytes:
    """A deterministic ``w`` x ``h`` image file (colour gradient, or uint16 depth in mm)."""
    import cv2

    yy, xx = np.mgrid[0:h, 0:w]
    if depth:
        img = (1000 + 10 * xx + 7 * yy).astype(np.uint16)
    else:
        img = np.stack([xx * 40 % 256, yy * 60 % 256, (xx + yy) * 25 % 256], -1).astype(np.uint8)
    ok, buf = cv2.imencode(ext, img)
    assert ok, ext
    return buf.tobytes()


@st.composite
def image_files(draw, ext: str, w: int, h: int, depth: bool = False) -> Optional[bytes]:
    """An image of the right size (mostly), the wrong size, broken bytes, a PNG claiming
    a huge size, or None (no file)."""
    kind = draw(st.sampled_from(["right", "right", "right", "right", "wrong", "broken", "huge", "none"]))
    if kind == "right":
        return _encode_image(ext, w, h, depth)
    if kind == "wrong":
        return _encode_image(ext, w + 1, max(1, h - 1), depth)
    if kind == "broken":
        return _encode_image(ext, w, h, depth)[: draw(st.integers(0, 40))]
    if kind == "huge":
        return _png(30000, 30000, zlib.compress(b"\0" * 64))
    return None


# =========================================================================== PLY

_PLY_SCALARS = {
    "char": "b",
    "int8": "b",
    "uchar": "B",
    "uint8": "B",
    "short": "h",
    "int16": "h",
    "ushort": "H",
    "uint16": "H",
    "int": "i",
    "int32": "i",
    "uint": "I",
    "uint32": "I",
    "float": "f",
    "float32": "f",
    "double": "d",
    "float64": "d",
}
PLY_LINES = [
    b"element vertex 1000000000",
    b"element face 99999999999999999999",
    b"element vertex 0",
    b"element empty 5",
    b"element vertex 3",
    b"property float x",
    b"property uchar red",
    b"property list uchar int vertex_indices",
    b"property list int float vertex_indices",
    b"property list uint double junk",
    b"property list char int vertex_index",
    b"end_header",
    b"format ascii 1.0",
    b"format binary_little_endian 1.0",
    b"format binary_big_endian 1.0",
    b"comment \xc3\xa9",
    b"obj_info x",
    b"ply",
    b"0 0 0",
    b"nan nan nan",
    b"3 0 1 2",
    b"4294967295 0 1 2",
    b"-5",
    b"nan 0 1 2",
]


def _pack(value, type_name: str, endian: str) -> bytes:
    """One PLY scalar in binary: floats rounded to the type (overflow -> inf), integers
    wrapped to the type's width (as a careless writer would)."""
    code = _PLY_SCALARS[type_name]
    if code in "fd":
        with np.errstate(over="ignore", invalid="ignore"):
            return np.array(float(value), np.float64).astype(endian + code).tobytes()
    v = int(value) if math.isfinite(float(value)) else 0
    bits = struct.calcsize(code) * 8
    v &= (1 << bits) - 1
    if code.islower() and v >= 1 << (bits - 1):
        v -= 1 << bits
    return struct.pack(endian + code, v)


def _ply_cast(value, type_name: str) -> float:
    """What a reader should see for ``value`` stored as ``type_name`` (clean values only)."""
    return float(np.frombuffer(_pack(value, type_name, "<"), "<" + _PLY_SCALARS[type_name])[0])


def encode_ply(fmt: str, elements, comments=(), newline: bytes = b"\n") -> bytes:
    """A PLY file.

    Parameters
    ----------
    fmt : 'ascii' | 'binary_little_endian' | 'binary_big_endian'
    elements : list of (name, header_count, props, rows)
        ``props``: (type, name) scalars or ('list', count_type, item_type, name); ``rows``:
        one list of values per record, a Python list for each list property.
    """
    header = [b"ply", f"format {fmt} 1.0".encode()] + [bytes(c) for c in comments]
    for name, count, props, _ in elements:
        header.append(f"element {name} {count}".encode())
        for p in props:
            header.append(("property list %s %s %s" % p[1:] if p[0] == "list" else "property %s %s" % p).encode())
    header.append(b"end_header")
    out = [newline.join(header) + newline]
    endian = ">" if fmt == "binary_big_endian" else "<"
    for _, _, props, rows in elements:
        for row in rows:
            if fmt == "ascii":
                words = []
                for p, value in zip(props, row):
                    words += (
                        [str(len(value))] + [_fmt(x, p[2]) for x in value] if p[0] == "list" else [_fmt(value, p[0])]
                    )
                out.append(" ".join(words).encode() + newline)
            else:
                for p, value in zip(props, row):
                    if p[0] == "list":
                        out.append(_pack(len(value), p[1], endian) + b"".join(_pack(x, p[2], endian) for x in value))
                    else:
                        out.append(_pack(value, p[0], endian))
    return b"".join(out)


@st.composite
def ply_documents(draw, clean: bool = False):
    """A near-valid PLY: (bytes, expected) where ``expected`` is (vertices (n, 3)
    float64 as stored, triangles (t, 3) int64) for a ``clean`` file, else None.

    Not clean: any header count may lie (0, off by one, 10^9, 2^32, 10^20), values may be
    NaN/inf/huge, indices negative or past the vertices, list counts of any type (signed,
    float), elements without properties, unicode comments, CRLF line ends.
    """
    fmt = draw(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]))
    n = draw(st.integers(1 if clean else 0, 8))
    coord_t = draw(st.sampled_from(["float", "float", "double", "float32", "int", "short"]))
    coord = spiced(draw, clean, coordinates, special_floats)
    vertices = [[draw(coord) for _ in range(3)] for _ in range(n)]
    vprops = [(coord_t, "x"), (coord_t, "y"), (coord_t, "z")]
    if not clean and draw(st.integers(0, 9)) == 0:
        vprops = draw(st.permutations(vprops))[: draw(st.integers(1, 3))]
    rows = [list(v[: len(vprops)]) for v in vertices]
    names = draw(
        st.sampled_from(
            [None, ("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue")]
        )
    )
    if names:
        color_t = draw(st.sampled_from(["uchar", "uchar", "ushort", "float", "double"] + ([] if clean else ["char"])))
        if color_t in ("float", "double"):
            value = spiced(draw, clean, st.floats(0, 1), st.floats(-0.5, 1.5, allow_nan=False) | special_floats)
        else:
            value = st.integers(0, 255 if color_t in ("uchar", "char") else 65535)
        vprops += [(color_t, c) for c in names]
        for r in rows:
            r += [draw(value) for _ in range(3)]
    extra = draw(st.sampled_from(["none", "objectId", "alpha", "list"] if not clean else ["none", "objectId"]))
    if extra == "objectId":
        vprops.append(("ushort", "objectId"))
        for r in rows:
            r.append(draw(st.integers(0, 65535)))
    elif extra == "alpha":
        vprops.append(("uchar", "alpha"))
        for r in rows:
            r.append(255)
    elif extra == "list":
        vprops.append(("list", "uchar", "float", "tags"))
        for r in rows:
            r.append([0.5] * draw(st.integers(0, 2)))
    elements = [("vertex", n, vprops, rows)]

    m = draw(st.integers(0, 6))
    count_t = draw(st.sampled_from(["uchar", "uchar", "int", "uint", "ushort"] + ([] if clean else ["char", "float"])))
    index_t = draw(st.sampled_from(["int", "int", "uint", "short"] + ([] if clean else ["uchar", "char", "float"])))
    list_name = draw(st.sampled_from(["vertex_indices", "vertex_index"] + ([] if clean else ["indices"])))
    in_range = st.integers(0, max(n - 1, 0))
    index = spiced(
        draw, clean, in_range, st.integers(-3, n + 3) | st.sampled_from([2**31 - 1, 2**32 - 1, -(2**31), 65535])
    )
    corners = st.integers(3, 5) if clean else st.one_of(st.just(3), st.integers(0, 6))
    polys = [[draw(index) for _ in range(draw(corners))] for _ in range(m)]
    if m or draw(st.booleans()):
        elements.append(("face", m, [("list", count_t, index_t, list_name)], [[p] for p in polys]))
    if not clean:
        where = draw(st.integers(0, len(elements)))
        kind = draw(st.sampled_from(["none", "none", "edge", "empty"]))
        k = draw(st.integers(0, 3))
        if kind == "edge":
            elements.insert(where, ("edge", k, [("int", "vertex1"), ("int", "vertex2")], [[0, 1]] * k))
        elif kind == "empty":
            elements.insert(where, ("empty", k, [], [[]] * k))
        lie = draw(st.sampled_from([None] * 6 + [0, 1, 10**9, 2**31, 2**32 + 3, 10**20, "+1", "-1"]))
        if lie is not None:
            i = draw(st.integers(0, len(elements) - 1))
            name, count, props, rws = elements[i]
            count = count + int(lie) if isinstance(lie, str) else lie
            elements[i] = (name, max(count, 0), props, rws)
    comments = (
        []
        if clean
        else draw(
            st.lists(
                st.sampled_from(
                    [b"comment made by fuzz", b"obj_info generated", b"comment \xc3\xa9t\xc3\xa9", b"comment"]
                ),
                max_size=2,
            )
        )
    )
    newline = draw(st.sampled_from([b"\n", b"\r\n"]))
    data = encode_ply(fmt, elements, comments, newline)
    expected = None
    if clean:
        verts = np.array([[_ply_cast(x, coord_t) for x in v] for v in vertices], np.float64).reshape(-1, 3)
        tris = [[p[0], p[j], p[j + 1]] for p in polys for j in range(1, len(p) - 1)]
        expected = (verts, np.array(tris, np.int64).reshape(-1, 3))
    return data, expected


def _run_ply(root: Path) -> Outcome:
    path, calls = root / "mesh.ply", {}
    scan, ok = _attempt(calls, "read_mesh", read_mesh, path)
    props, props_ok = _attempt(calls, "read_ply_properties", read_ply_properties, path)
    if ok:
        check_scan(scan)
        expect(props_ok, "ply-props.rejects-loadable", "read_mesh loads the file, read_ply_properties does not")
    if props_ok:
        check_ply_properties(props, scan if ok else None)
    return Outcome("ok" if ok else "input_error", calls)


def _ply_strategy(target: "Target"):
    structured = ply_documents().flatmap(lambda d: mutated(d[0], PLY_LINES))
    seeds = [t["mesh.ply"] for t in corpus_trees(target) if t.get("mesh.ply") is not None]
    parts = [
        structured,
        structured,
        structured,
        st.binary(max_size=300).map(lambda b: b"ply\n" + b),
        st.binary(max_size=200),
    ]
    if seeds:
        parts.append(st.sampled_from(seeds).flatmap(lambda b: mutated(b, PLY_LINES)))
    return st.one_of(parts).map(lambda b: {"mesh.ply": b})


# =========================================================================== OBJ

OBJ_LINES = [
    b"v 0 0 0",
    b"v 1 2",
    b"v nan 0 0",
    b"v 1 1 1 2 2 2",
    b"v 1 1 1 nan nan nan",
    b"vt 0.5 0.5",
    b"vt nan inf",
    b"vt",
    b"vn 0 0 1",
    b"f 1 2 3",
    b"f 1/1 2/2 3/3",
    b"f 1//1 2//1 3//1",
    b"f -1 -2 -3",
    b"f 0 1 2",
    b"f 1 2 99999999999999999999",
    b"f 1/1/1/1 2 3",
    b"f 1 2",
    b"f 1/a 2 3",
    b"f 1 2/1 3//1",
    b"mtllib mesh.mtl",
    b"mtllib missing.mtl",
    b"mtllib " + b"x" * 300 + b".mtl",
    b"mtllib .",
    b"usemtl m",
    b"usemtl none",
    b"usemtl",
    b"o thing",
    b"g group",
    b"s off",
    b"l 1 2",
    b"# \xc3\xa9",
    b"\tv 0 0 0",
    b"  f 1 2 3",
]
MTL_LINES = [
    b"newmtl m",
    b"newmtl",
    b"map_Kd tex.png",
    b"map_Kd missing.png",
    b"map_Kd -s 1 1 1 tex.png",
    b"map_Kd " + b"t" * 300 + b".png",
    b"map_Kd .",
    b"map_Kd sub\\tex.png",
    b"Kd 1 1 1",
]
_MTL_NAMES = [
    "mesh.mtl",
    "mesh.mtl",
    "mesh.mtl",
    "missing.mtl",
    "a b.mtl",
    "mesh.mtl extra.mtl",
    "x" * 300 + ".mtl",
    "sub/mesh.mtl",
    "\u00e9.mtl",
    ".",
]
_TEX_NAMES = ["tex.png", "tex.png", "tex.png", "missing.png", "t e x.png", "t" * 300 + ".png", "sub\\tex.png", "."]


@st.composite
def obj_trees(draw, clean: bool = False):
    """A near-valid OBJ with optional material library and texture: (tree, expected)
    where ``expected`` is the (n, 3) float64 vertices for a ``clean`` file, else None.

    Not clean: vertex colours 0..1 or 0..255 or NaN, ``v x y z w``, ``vt`` with NaN/inf,
    faces in every slash form (mixed too) with relative, zero, past-the-end or
    20-digit indices, library and texture names missing, too long or with spaces,
    broken or huge-claiming textures, indented lines, CRLF or CR line ends.
    """
    n = draw(st.integers(1 if clean else 0, 8))
    coord = spiced(draw, clean, coordinates, special_floats)
    vertices = [[draw(coord) for _ in range(3)] for _ in range(n)]
    colour_kind = draw(st.sampled_from(["none", "unit", "byte"] + ([] if clean else ["w", "nan", "mixed"])))
    lines = []
    for i, v in enumerate(vertices):
        words = [_fmt(x) for x in v]
        kind = colour_kind if colour_kind != "mixed" else ("unit" if i % 2 else "none")
        if kind == "unit":
            words += [_fmt(draw(st.floats(0, 1))) for _ in range(3)]
        elif kind == "byte":
            words += [str(draw(st.integers(0, 255))) for _ in range(3)]
        elif kind == "w":
            words.append("1.0")
        elif kind == "nan":
            words += ["nan", "0", "1"]
        lines.append("v " + " ".join(words))
    n_vt = draw(st.integers(0, 4))
    uv_value = spiced(draw, clean, st.floats(0, 1), st.floats(-2, 3, allow_nan=False) | special_floats)
    for _ in range(n_vt):
        lines.append("vt " + " ".join(_fmt(draw(uv_value)) for _ in range(draw(st.integers(1, 3)) if not clean else 2)))
    if draw(st.booleans()):
        lines.append("vn 0 0 1")
    tree = {}
    if draw(st.booleans()):
        lib = draw(st.sampled_from(_MTL_NAMES[:1] if clean else _MTL_NAMES))
        lines.insert(draw(st.integers(0, len(lines))), "mtllib " + lib)
        tex = draw(st.sampled_from(_TEX_NAMES[:1] if clean else _TEX_NAMES))
        opt = draw(st.sampled_from(["", "-s 1 1 1 ", "-bm 0.5 "]))
        mtl = f"newmtl m\nKa 1 1 1\nKd 1 1 1\nmap_Kd {opt}{tex}\nnewmtl plain\nKd 0.5 0.5 0.5\n"
        if lib in ("mesh.mtl", "a b.mtl", "sub/mesh.mtl"):
            tree[lib] = mtl.encode()
        image = draw(image_files(".png", 2, 2)) if not clean else _encode_image(".png", 2, 2)
        if image is not None:
            tree["tex.png"] = image
        lines.append("usemtl " + draw(st.sampled_from(["m", "m", "plain"] + ([] if clean else ["none", "m extra"]))))
    m = draw(st.integers(0, 6))
    good_v = st.integers(1, max(n, 1))
    v_index = spiced(
        draw, clean, good_v, st.integers(-n - 2, -1) | st.just(0) | st.integers(n + 1, n + 3) | st.just(10**20)
    )
    t_index = st.integers(1, max(n_vt, 1)) if n_vt else st.just(1)
    forms = ["v", "v/t", "v/t/n", "v//n"] + ([] if clean else ["mixed", "mixed"])
    for _ in range(m):
        form = draw(st.sampled_from(forms if n_vt or not clean else ["v", "v//n"]))
        corners = []
        for _ in range(draw(st.integers(3, 5)) if clean else draw(st.integers(1, 6))):
            f = draw(st.sampled_from(forms[:4])) if form == "mixed" else form
            a, t = draw(v_index), draw(t_index)
            corners.append({"v": f"{a}", "v/t": f"{a}/{t}", "v/t/n": f"{a}/{t}/1", "v//n": f"{a}//1"}[f])
        lines.append("f " + " ".join(corners))
    if not clean:
        for extra in draw(
            st.lists(
                st.sampled_from(["o thing", "g group", "s off", "# comment \u00e9", "l 1 2", "p 1", "", "   "]),
                max_size=3,
            )
        ):
            lines.insert(draw(st.integers(0, len(lines))), extra)
        if draw(st.integers(0, 5)) == 0:
            lines = ["  " + ln if i % 2 else ln for i, ln in enumerate(lines)]
    newline = draw(st.sampled_from(["\n", "\n", "\r\n", "\r"]))
    tree["mesh.obj"] = (newline.join(lines) + newline).encode()
    expected = np.array(vertices, np.float64).reshape(-1, 3) if clean else None
    return tree, expected


def _run_obj(root: Path) -> Outcome:
    calls = {}
    scan, ok = _attempt(calls, "read_mesh", read_mesh, root / "mesh.obj")
    if ok:
        check_scan(scan)
    return Outcome("ok" if ok else "input_error", calls)


def _obj_strategy(target: "Target"):
    structured = obj_trees().flatmap(
        lambda d: st.one_of(
            mutated_tree(d[0], ["mesh.obj"], OBJ_LINES), mutated_tree(d[0], ["mesh.obj", "mesh.mtl"], MTL_LINES)
        )
    )
    seeds = [t for t in corpus_trees(target) if t.get("mesh.obj") is not None]
    parts = [structured, structured, structured, st.binary(max_size=200).map(lambda b: {"mesh.obj": b"v 0 0 0\n" + b})]
    if seeds:
        parts.append(
            st.sampled_from(seeds).flatmap(lambda t: mutated_tree(t, ["mesh.obj", "mesh.mtl"], OBJ_LINES + MTL_LINES))
        )
    return st.one_of(parts)


# =========================================================================== sequences (_info.txt, poses)

INFO_LINES = [
    b"m_colorWidth = 0",
    b"m_colorWidth = inf",
    b"m_colorHeight = nan",
    b"m_depthShift = 0",
    b"m_depthShift = nan",
    b"m_frames.size = nan",
    b"m_frames.size = inf",
    b"m_frames.size = -1",
    b"m_calibrationColorIntrinsic = 1 0 0 0",
    b"m_calibrationColorIntrinsic = nan 0 nan 0 0 nan nan 0 0 0 1 0 0 0 0 1",
    b"m_calibrationDepthIntrinsic = 10 0 1 0 0 10 1 0 0 0 1",
    b"m_depthWidth = 1e300",
    b"m_colorWidth = 0.5",
    b"m_sensorName = \xc3\xa9",
    b"= 5",
    b"m_colorWidth =",
    b"=",
    b"m_colorWidth",
]
POSE_LINES = [
    b"1 0 0 0",
    b"0 0 0 1",
    b"nan nan nan nan",
    b"inf 0 0 0",
    b"1,0,0,0",
    b"\xff\xfe",
    b"\xef\xbb\xbf1 0 0 0",
    b"1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1",
    "\u0661 0 0 0".encode(),
    b"1e309 0 0 0",
    b"0x1 0 0 0",
]


def _info_text(values: dict) -> bytes:
    return "".join(f"{k} = {v}\n" for k, v in values.items()).encode()


def _intrinsic_numbers(fx, fy, cx, cy) -> list:
    return [fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0, 0, 0, 0, 1]


@st.composite
def sequence_trees(draw, focus: str = "info", clean: bool = False) -> Tree:
    """A 3RScan scan folder's ``sequence/`` (or ``sequence.zip``): ``_info.txt``, 1..3
    ``frame-NNNNNN.pose.txt`` and optional colour/depth images.

    ``focus`` 'info' spoils ``_info.txt`` values (NaN, inf, 0, 0.5, 1e300, words, wrong
    counts, missing or doubled keys); 'pose' spoils the poses (non-rigid, reflected,
    NaN, 12 or 17 numbers, commas, invalid UTF-8, odd frame names, folders named like
    files). Images may be missing for some frames, of the wrong size or broken.
    """
    w, h = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    dw, dh = draw(st.sampled_from([(w, h), (max(1, w // 2), max(1, h // 2))]))
    fx = draw(st.floats(1, 100, allow_nan=False))
    info = {
        "m_versionNumber": 4,
        "m_sensorName": "StructureIO",
        "m_colorWidth": w,
        "m_colorHeight": h,
        "m_depthWidth": dw,
        "m_depthHeight": dh,
        "m_depthShift": 1000,
        "m_calibrationColorIntrinsic": _intrinsic_numbers(fx, fx, (w - 1) / 2, (h - 1) / 2),
        "m_calibrationColorExtrinsic": np.eye(4).reshape(-1).tolist(),
        "m_calibrationDepthIntrinsic": _intrinsic_numbers(fx * dw / w, fx * dh / h, (dw - 1) / 2, (dh - 1) / 2),
        "m_calibrationDepthExtrinsic": np.eye(4).reshape(-1).tolist(),
    }
    n = draw(st.integers(1, 3))
    info["m_frames.size"] = n
    spoil_info, spoil_pose = (0, 0) if clean else ((3, 1) if focus == "info" else (1, 3))
    for _ in range(draw(st.integers(0, spoil_info))):
        key = draw(st.sampled_from(sorted(info) + ["m_extra"]))
        info[key] = draw(
            st.sampled_from(
                ["nan", "inf", "-inf", "0", "-1", "0.5", "1e300", "abc", "", "4 4", "1 2 3 4 5 6 7 8 9", "\u0661"]
            )
        )
        if draw(st.integers(0, 3)) == 0:
            info.pop(key, None)
    info_bytes = _info_text(
        {
            k: " ".join(_fmt(x) for x in v) if isinstance(v, list) else (v if isinstance(v, str) else _fmt(v))
            for k, v in info.items()
        }
    )
    files = {"_info.txt": info_bytes}
    numbers = list(range(n)) if clean else sorted(draw(st.sets(st.integers(0, 12), min_size=n, max_size=n)))
    stems = []
    for i in numbers:
        style = draw(st.sampled_from(["six"] * 6 + ([] if clean else ["plain", "seven", "arabic"])))
        stem = {
            "six": f"frame-{i:06d}",
            "plain": f"frame-{i}",
            "seven": f"frame-{i:07d}",
            "arabic": "frame-" + "".join(chr(0x660 + int(c)) for c in str(i)),
        }[style]
        stems.append(stem)
        pose = draw(rigid_transforms())
        values = pose.reshape(-1).tolist()
        if draw(st.integers(0, 3)) < spoil_pose:
            values = draw(broken_matrices(pose))
        layout = draw(st.sampled_from(["rows", "rows", "line"] + ([] if clean else ["commas", "tabs"])))
        words = [_fmt(x) if layout != "rows" or clean else f"{x:.6f}" for x in values]
        if layout == "rows":
            text = "".join(" ".join(words[r : r + 4]) + "\n" for r in range(0, len(words), 4))
        else:
            text = {"line": " ", "commas": ",", "tabs": "\t"}[layout].join(words) + "\n"
        files[f"{stem}.pose.txt"] = text.encode()
    images = draw(st.sampled_from(["none", "color", "depth", "both"]))
    for stem in stems:
        if images in ("color", "both"):
            data = _encode_image(".jpg", w, h) if clean else draw(image_files(".jpg", w, h))
            if data is not None:
                files[f"{stem}.color.jpg"] = data
        if images in ("depth", "both"):
            data = _encode_image(".pgm", dw, dh, depth=True) if clean else draw(image_files(".pgm", dw, dh, True))
            if data is not None:
                files[f"{stem}.depth.pgm"] = data
    if not clean:
        spoil = {"info": INFO_LINES, "pose": POSE_LINES}[focus]
        names = ["_info.txt"] if focus == "info" else [f"{s}.pose.txt" for s in stems]
        files = draw(mutated_tree(files, names, spoil))
        if draw(st.integers(0, 15)) == 0:  # a folder where a file should be
            name = draw(st.sampled_from(sorted(files)))
            del files[name]
            files[name + "/"] = None
    if not clean and draw(st.integers(0, 5)) == 0:
        return {"sequence.zip": _zip(files)}
    return {f"sequence/{k}": v for k, v in files.items()}


def _zip(files: Tree) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in sorted(files.items()):
            if data is not None:  # the extractor skips folder entries: nothing to write for them
                # A fixed timestamp: the same files give the same zip bytes (a stable corpus).
                zf.writestr(
                    zipfile.ZipInfo(name, date_time=(2020, 1, 1, 0, 0, 0)), data, compress_type=zipfile.ZIP_DEFLATED
                )
    return out.getvalue()


def _run_sequence(root: Path) -> Outcome:
    calls = {}
    frames, ok = _attempt(calls, "load_frames", load_frames, root, cache_dir=root / ".cache")
    if ok and frames is not None:
        check_frames(frames)
    return Outcome("ok" if ok else "input_error", calls)


def _sequence_strategy(target: "Target", focus: str):
    spoil = INFO_LINES if focus == "info" else POSE_LINES
    seeds = corpus_trees(target)
    parts = [sequence_trees(focus)] * 4
    if seeds:
        parts.append(
            st.sampled_from(seeds).flatmap(
                lambda t: mutated_tree(t, [k for k in t if k.endswith((".txt", ".zip"))], spoil)
            )
        )
    return st.one_of(parts)


# =========================================================================== 3RScan.json

_fixture = None  # (TemporaryDirectory, make_tiny_3rscan's info dict), made once per process


def fixture_3rscan():
    """The tiny 3RScan folder (``tests/core/fixtures_3rscan.py``) the index cases point at."""
    global _fixture
    if _fixture is None:
        from tests.core.fixtures_3rscan import make_tiny_3rscan

        tmp = tempfile.TemporaryDirectory(prefix="fuzz-3rscan-fixture-")
        _fixture = (tmp, make_tiny_3rscan(Path(tmp.name) / "root", n_frames=2))
    return _fixture[1]


ID_CHOICES = ["rescan"] * 6 + ["reference", "other", "", "int", "null", "list", "dict", "dots", "unicode"]


def _scan_id(choice: str, info: dict):
    return {
        "rescan": info["rescan_id"],
        "reference": info["reference_id"],
        "other": "no-such-scan",
        "": "",
        "int": 5,
        "null": None,
        "list": [info["rescan_id"]],
        "dict": {"id": 1},
        "dots": "../" + info["reference_id"],
        "unicode": "\u00e9\u0661",
    }[choice]


@st.composite
def index_documents(draw) -> bytes:
    """A near-valid ``3RScan.json`` for the fixture. Two documents in three are right
    (so the meshes and frames get loaded); the others spoil fields: transforms
    row-major, short, long, NaN, infinite, 400-digit, strings, nested; ids of every JSON
    type; missing keys; odd top-level shapes; arbitrary JSON values in any field."""
    info = fixture_3rscan()
    T = info["transform"]
    spoil = draw(st.integers(0, 2)) == 0

    def choose(good, *bad):
        return good if not spoil else draw(st.sampled_from([good] * 3 + list(bad)))

    def transform():
        kind = choose(
            "ok", "rowmajor", "short", "long", "nan", "inf", "bigint", "strings", "nested", "bool", "any", "scaled"
        )
        values = T.T.reshape(-1).tolist()
        if kind == "rowmajor":
            values = T.reshape(-1).tolist()
        elif kind == "short":
            values = values[:15]
        elif kind == "long":
            values = values + [0.0]
        elif kind in ("nan", "inf", "bigint", "bool"):
            values[draw(st.integers(0, 15))] = {
                "nan": float("nan"),
                "inf": float("inf"),
                "bigint": 10**400,
                "bool": True,
            }[kind]
        elif kind == "strings":
            values = [str(x) for x in values]
        elif kind == "nested":
            values = T.T.tolist()
        elif kind == "any":
            values = draw(json_values)
        elif kind == "scaled":
            values = (2 * T).T.reshape(-1).tolist()
        return values

    def scan():
        s = {
            "reference": _scan_id(choose(*ID_CHOICES), info),
            "transform": transform(),
            "rigid": [{"instance_reference": 7, "instance_rescan": 7, "transform": np.eye(4).reshape(-1).tolist()}],
            "removed": [8],
            "nonrigid": [],
        }
        if choose(False, True):
            s.pop(draw(st.sampled_from(sorted(s))))
        if choose(False, True):
            s[draw(st.sampled_from(sorted(s)))] = draw(json_values)
        return s

    entries = []
    for i in range(draw(st.integers(1, 3))):
        e = {
            "reference": _scan_id(choose(*["reference"] + ID_CHOICES[6:]), info),
            "type": "validation",
            "scans": [scan() for _ in range(draw(st.integers(1 if i == 0 else 0, 2)))],
        }
        if choose(False, True):
            e["scans"] = draw(json_values)
        if choose(False, True):
            e.pop("reference")
        entries.append(e if not choose(False, True) else draw(json_values))
    doc = {"scans": entries} if choose(False, True) else entries
    return _json_bytes(doc, draw(st.sampled_from([None, 1])))


def _run_3rscan(root: Path) -> Outcome:
    info = fixture_3rscan()
    for scan_id in (info["reference_id"], info["rescan_id"]):
        if not (root / scan_id).exists():
            (root / scan_id).symlink_to(Path(info["root"]) / scan_id, target_is_directory=True)
    calls = {}
    entries, ok = _attempt(calls, "read_3rscan_index", read_3rscan_index, root)
    if ok:
        check_index(entries)
        ids = [s["reference"] for e in entries for s in e.get("scans", [])]
        queries = [info["rescan_id"], info["reference_id"], "no-such-scan"]
        queries += [i for i in ids if isinstance(i, str) and i not in queries][:3]
        for q in queries:
            found, found_ok = _attempt(calls, f"find_rescan({q[:40]!r})", find_rescan, root, q)
            if found_ok:
                check_found(found, q)
    pair, pair_ok = _attempt(
        calls,
        "load_3rscan_pair",
        load_3rscan_pair,
        root,
        info["rescan_id"],
        with_frames=True,
        cache_dir=root / ".cache",
    )
    if pair_ok:
        check_pair(pair)
    return Outcome("ok" if pair_ok else "input_error", calls)


JSON_LINES = [
    b"[",
    b"]",
    b"{",
    b"}",
    b"NaN",
    b"Infinity",
    b"-Infinity",
    b"null",
    b"true",
    b'"\\ud800"',
    b'"reference": 5,',
    b'"transform": [1e999],',
    b'"scans": {},',
    b"1" * 5000,
    b"[" * 2000,
]


def _json_strategy(target: "Target", documents, entry: str):
    seeds = [t[entry] for t in corpus_trees(target) if t.get(entry) is not None]
    parts = [documents.flatmap(lambda b: mutated(b, JSON_LINES))] * 4 + [_json_oddities(), json_values.map(_json_bytes)]
    if seeds:
        parts.append(st.sampled_from(seeds).flatmap(lambda b: mutated(b, JSON_LINES)))
    return st.one_of(parts)


def _index_strategy(target: "Target"):
    return _json_strategy(target, index_documents(), "3RScan.json").map(lambda b: {"3RScan.json": b})


# =========================================================================== frames.json


@st.composite
def frames_trees(draw) -> Tree:
    """A near-valid ``frames.json`` with its images. Two documents in three are right;
    the others spoil fields: intrinsics of every JSON type (NaN, Infinity, 0, negative,
    1e300, 400 digits, strings, bools), poses nested, ragged or non-rigid, image paths
    missing, absolute, empty, with NUL, or not strings at all, images of the wrong size
    or broken, odd depth shifts."""
    spoil = draw(st.integers(0, 2)) == 0

    def choose(good, *bad):
        return good if not spoil else draw(st.sampled_from([good] * 3 + list(bad)))

    w, h = draw(st.integers(1, 8)), draw(st.integers(1, 8))
    intr = {"fx": 40.0, "fy": 40.0, "cx": (w - 1) / 2, "cy": (h - 1) / 2, "width": w, "height": h}
    for _ in range(draw(st.integers(0, 2)) if spoil else 0):
        key = draw(st.sampled_from(sorted(intr)))
        if draw(st.integers(0, 4)) == 0:
            del intr[key]
        else:
            intr[key] = draw(
                st.sampled_from([float("nan"), float("inf"), -1, 0, 1e300, 10**400, "40", True, None, [40], 0.5, 2.5])
            )
    tree, frames = {}, []
    kinds = {k: draw(st.sampled_from(["none", "img", "img"])) for k in ("color", "depth")}
    for i in range(draw(st.integers(1, 3)) if not spoil else draw(st.integers(0, 3))):
        T = draw(rigid_transforms())
        pose = draw(broken_matrices(T)) if choose(False, True) else T.reshape(-1).tolist()
        shape = choose("flat", "nested", "ragged", "bigint", "strings", "any")
        if shape == "flat" and draw(st.booleans()):
            shape = "nested"  # both layouts are valid
        if shape == "nested" and len(pose) == 16:
            pose = np.reshape(pose, (4, 4)).tolist()
        elif shape == "ragged":
            pose = [pose[:5], pose[5:]]
        elif shape == "bigint" and pose:
            pose[0] = 10**400
        elif shape == "strings":
            pose = [str(x) for x in pose]
        elif shape == "any":
            pose = draw(json_values)
        frame = {"pose": pose}
        for kind, mode in kinds.items():
            if mode == "none":
                continue
            choice = choose(
                "img", "missing.png", "/nonexistent/x.png", "", "a\u0000b.png", "sub/../img", 5, None, ["a"], {"a": 1}
            )
            if choice == "img":
                name = f"{kind[0]}{i}.png"
                data = (
                    draw(image_files(".png", w, h, depth=kind == "depth"))
                    if spoil
                    else _encode_image(".png", w, h, depth=kind == "depth")
                )
                if data is not None:
                    tree[name] = data
                choice = name
            elif choice == "sub/../img":
                choice = f"sub/../{kind[0]}{i}.png"
            if choice is not None or draw(st.booleans()):
                frame[kind] = choice
        if choose(False, True):
            frame.pop("pose")
        frames.append(frame)
    doc = {"intrinsics": intr, "frames": frames}
    shift = choose("absent", 1000, 0, -1, "1000", float("nan"), 10**400, True, 5000.5)
    if shift == "absent" and draw(st.booleans()):
        shift = draw(st.sampled_from([1000, 5000.5]))  # both valid
    if shift != "absent":
        doc["depth_shift"] = shift
    if choose(False, True):
        doc[draw(st.sampled_from(["intrinsics", "frames"]))] = draw(json_values)
    if choose(False, False, True):
        doc = draw(json_values)
    tree["frames.json"] = _json_bytes(doc, draw(st.sampled_from([None, 1])))
    return tree


def _run_frames(root: Path) -> Outcome:
    calls = {}
    frames, ok = _attempt(calls, "read_frames_json", read_frames_json, root / "frames.json")
    if ok:
        check_frames(frames)
    return Outcome("ok" if ok else "input_error", calls)


def _frames_strategy(target: "Target"):
    structured = frames_trees().flatmap(lambda t: mutated_tree(t, ["frames.json"], JSON_LINES))
    seeds = [t for t in corpus_trees(target) if t.get("frames.json") is not None]
    parts = [structured] * 4 + [_json_oddities().map(lambda b: {"frames.json": b})]
    if seeds:
        parts.append(st.sampled_from(seeds).flatmap(lambda t: mutated_tree(t, ["frames.json"], JSON_LINES)))
    return st.one_of(parts)


# =========================================================================== transform files

TRANSFORM_SUFFIXES = [".txt", ".txt", ".json", ".json", "", ".TXT", ".JSON", ".mat"]


@st.composite
def transform_trees(draw) -> Tree:
    """A transform file (text or JSON, any suffix): 16 numbers of a rigid transform in
    rows, one line, commas or tabs; JSON objects, flat or nested lists; spoiled values."""
    T = draw(rigid_transforms())
    values = draw(broken_matrices(T))
    style = draw(
        st.sampled_from(
            ["rows", "line", "commas", "tabs", "obj-flat", "obj-nested", "flat", "nested", "other-key", "any"]
        )
    )
    words = [_fmt(x) for x in values]
    if style == "rows":
        data = "".join(" ".join(words[r : r + 4]) + "\n" for r in range(0, len(words), 4)).encode()
    elif style in ("line", "commas", "tabs"):
        data = ({"line": " ", "commas": ", ", "tabs": "\t"}[style].join(words) + "\n").encode()
    else:
        nested = np.reshape(values, (4, 4)).tolist() if len(values) == 16 else [values]
        obj = {
            "obj-flat": {"transform": values},
            "obj-nested": {"transform": nested},
            "flat": values,
            "nested": nested,
            "other-key": {"matrix": values},
            "any": draw(json_values),
        }[style]
        data = _json_bytes(obj)
    suffix = draw(st.sampled_from(TRANSFORM_SUFFIXES))
    return {"transform" + suffix: data}


def _run_transform(root: Path) -> Outcome:
    calls = {}
    path = sorted(root.glob("transform*"))[0]
    T, ok = _attempt(calls, "read_transform_file", read_transform_file, path)
    if ok:
        check_transform(T)
    return Outcome("ok" if ok else "input_error", calls)


def _transform_strategy(target: "Target"):
    lines = JSON_LINES + [b"1 0 0 0", b"0 0 0 1", b"nan 0 0 0", b"1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1"]
    structured = transform_trees().flatmap(lambda t: mutated_tree(t, list(t), lines))
    seeds = [t for t in corpus_trees(target) if len(t) == 1]
    parts = [structured] * 4 + [
        st.tuples(st.sampled_from(TRANSFORM_SUFFIXES), st.one_of(st.binary(max_size=200), _json_oddities())).map(
            lambda p: {"transform" + p[0]: p[1]}
        )
    ]
    if seeds:
        parts.append(st.sampled_from(seeds).flatmap(lambda t: mutated_tree(t, list(t), lines)))
    return st.one_of(parts)


# =========================================================================== targets


@dataclass(frozen=True)
class Target:
    """One reader (or family of readers) under test.

    Attributes
    ----------
    name : str, the corpus folder and ``--reader`` value
    entry : str or None
        File name a single-file corpus case is written as (None: cases are folders);
        ``transform`` keeps the case file's suffix (``transform.json``, ``transform.txt``).
    run : callable(root Path) -> Outcome, calls the readers on a written tree and checks them
    make_strategy : callable(Target) -> SearchStrategy of trees
    """

    name: str
    entry: Optional[str]
    run: Callable
    make_strategy: Callable

    def strategy(self):
        """Hypothesis strategy of input trees (built lazily: it reads the corpus)."""
        return st.deferred(lambda: self.make_strategy(self))

    def entry_for(self, suffix: str) -> Optional[str]:
        if self.entry is None:
            return None
        return "transform" + suffix if self.name == "transform" else self.entry

    def load_case(self, path: Path) -> Tree:
        """A corpus case (a file, or a folder holding a tree) as a tree."""
        if path.is_dir():
            return read_tree(path)
        if self.entry is None:
            raise ValueError(f"{path}: {self.name} cases are folders")
        return {self.entry_for(path.suffix): path.read_bytes()}

    def save_case(self, tree: Tree, name: str, folder: Optional[Path] = None) -> Path:
        """Store ``tree`` as corpus case ``name`` (a file when it is one entry file)."""
        folder = Path(folder or CORPUS / self.name)
        folder.mkdir(parents=True, exist_ok=True)
        if len(tree) == 1:
            ((key, data),) = tree.items()
            suffix = Path(key).suffix
            if data is not None and key == self.entry_for(suffix):
                path = folder / (name + suffix)
                path.write_bytes(data)
                return path
        path = folder / name
        path.mkdir()
        write_tree(path, tree)
        return path


TARGETS = {
    t.name: t
    for t in [
        Target("ply", "mesh.ply", _run_ply, _ply_strategy),
        Target("obj", "mesh.obj", _run_obj, _obj_strategy),
        Target("info", None, _run_sequence, lambda t: _sequence_strategy(t, "info")),
        Target("pose", None, _run_sequence, lambda t: _sequence_strategy(t, "pose")),
        Target("3rscan", "3RScan.json", _run_3rscan, _index_strategy),
        Target("frames", "frames.json", _run_frames, _frames_strategy),
        Target("transform", "transform.txt", _run_transform, _transform_strategy),
    ]
}


# =========================================================================== seed corpus


def seed_cases() -> dict:
    """reader -> {case name: tree}: small valid and broken inputs, deterministic."""
    tri = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.5]]
    rgb = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [128, 128, 128]]
    xyz = [("float", "x"), ("float", "y"), ("float", "z")]
    col = [("uchar", "red"), ("uchar", "green"), ("uchar", "blue")]
    face = [("list", "uchar", "int", "vertex_indices")]
    vrows = [v + c for v, c in zip(tri, rgb)]
    mesh = [("vertex", 4, xyz + col, vrows), ("face", 2, face, [[[0, 1, 2]], [[1, 3, 2]]])]
    quads = [("vertex", 4, xyz, [list(v) for v in tri]), ("face", 2, face, [[[0, 1, 3, 2]], [[0, 1, 2]]])]
    labelled = [("vertex", 4, xyz + [("ushort", "objectId")], [v + [7] for v in tri]), ("face", 1, face, [[[0, 1, 2]]])]
    binary = encode_ply("binary_little_endian", mesh)
    ply = {
        "valid-ascii-colours": encode_ply("ascii", mesh),
        "valid-binary-le-colours": binary,
        "valid-binary-be-mixed-polygons": encode_ply("binary_big_endian", quads),
        "valid-ascii-crlf-objectid": encode_ply("ascii", labelled, newline=b"\r\n"),
        "valid-points-only": encode_ply("binary_little_endian", mesh[:1]),
        "broken-empty": b"",
        "broken-not-ply": b"solid cube\nendsolid\n",
        "broken-no-end-header": encode_ply("ascii", mesh).replace(b"end_header", b"end_heder"),
        "broken-truncated-binary": binary[:-7],
        "broken-face-past-vertices": encode_ply("ascii", [mesh[0], ("face", 1, face, [[[0, 1, 9]]])]),
        "broken-nan-vertex": encode_ply("ascii", [("vertex", 1, xyz, [[float("nan"), 0, 0]])]),
        "broken-ascii-claims-1e12-vertices": encode_ply("ascii", [("vertex", 10**12, xyz, [[0, 0, 0]])]),
        "broken-unicode-header": encode_ply("ascii", mesh, comments=[b"comment \xc3\xa9"]),
    }
    tex = _encode_image(".png", 2, 2)
    obj_v = "v 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nv 1 1 0.5 0.5 0.5 0.5\n"
    textured = "mtllib mesh.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.25 0.25\nvt 0.75 0.75\nusemtl m\nf 1/1 2/2 3/1\n"
    obj = {
        "valid-vertex-colours": {"mesh.obj": (obj_v + "f 1 2 3\nf 2 4 3\n").encode()},
        "valid-textured": {
            "mesh.obj": textured.encode(),
            "tex.png": tex,
            "mesh.mtl": b"newmtl m\nKd 1 1 1\nmap_Kd tex.png\n",
        },
        "valid-missing-library": {"mesh.obj": textured.replace("mesh.mtl", "gone.mtl").encode()},
        "valid-relative-indices-crlf": {"mesh.obj": b"v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf -3 -2 -1\r\n"},
        "valid-quads-normals": {"mesh.obj": (obj_v + "vn 0 0 1\nf 1//1 2//1 4//1 3//1\n").encode()},
        "broken-empty": {"mesh.obj": b""},
        "broken-index-zero": {"mesh.obj": (obj_v + "f 0 1 2\n").encode()},
        "broken-past-end": {"mesh.obj": (obj_v + "f 1 2 5\n").encode()},
        "broken-malformed-vertex": {"mesh.obj": b"v 0 0 zero\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"},
        "broken-binary": {"mesh.obj": b"v 0 0 0\n\x00\x01\x02\xff"},
        "broken-texture-unreadable": {
            "mesh.obj": textured.encode(),
            "tex.png": tex[:20],
            "mesh.mtl": b"newmtl m\nmap_Kd tex.png\n",
        },
    }
    rot = np.eye(4)
    rot[:3, 3] = [0.5, 1.0, 1.5]
    pose_text = "".join(" ".join(_fmt(x) for x in row) + "\n" for row in rot.tolist()).encode()
    w, h = 4, 3
    info = {
        "m_colorWidth": w,
        "m_colorHeight": h,
        "m_depthWidth": w,
        "m_depthHeight": h,
        "m_depthShift": 1000,
        "m_calibrationColorIntrinsic": " ".join(_fmt(x) for x in _intrinsic_numbers(3.0, 3.0, 1.5, 1.0)),
        "m_calibrationDepthIntrinsic": " ".join(_fmt(x) for x in _intrinsic_numbers(3.0, 3.0, 1.5, 1.0)),
        "m_frames.size": 2,
    }
    seq = {
        "_info.txt": _info_text(info),
        "frame-000000.pose.txt": pose_text,
        "frame-000001.pose.txt": pose_text,
        "frame-000000.color.jpg": _encode_image(".jpg", w, h),
        "frame-000001.color.jpg": _encode_image(".jpg", w, h),
        "frame-000000.depth.pgm": _encode_image(".pgm", w, h, True),
        "frame-000001.depth.pgm": _encode_image(".pgm", w, h, True),
    }
    poses_only = {k: v for k, v in seq.items() if not k.endswith((".jpg", ".pgm"))}

    def in_seq(files):
        return {f"sequence/{k}": v for k, v in files.items()}

    no_intrinsic = dict(poses_only, **{"_info.txt": _info_text({"m_colorWidth": w, "m_colorHeight": h})})
    info_cases = {
        "valid-sequence": in_seq(seq),
        "valid-poses-only": in_seq(poses_only),
        "valid-zip": {"sequence.zip": _zip(seq)},
        "broken-no-color-intrinsic": in_seq(no_intrinsic),
        "broken-zero-width": in_seq(dict(poses_only, **{"_info.txt": _info_text(dict(info, m_colorWidth=0))})),
        "broken-no-info": in_seq({k: v for k, v in poses_only.items() if k != "_info.txt"}),
        "broken-image-size": in_seq(dict(seq, **{"frame-000000.color.jpg": _encode_image(".jpg", 5, 3)})),
        "broken-bad-zip": {"sequence.zip": _zip(seq)[:100]},
    }
    scaled = (np.diag([1.1, 1, 1, 1]) @ rot).tolist()
    pose_cases = {
        "valid-two-frames": in_seq(poses_only),
        "valid-one-line-pose": in_seq(dict(poses_only, **{"frame-000001.pose.txt": b" ".join(pose_text.split())})),
        "broken-non-rigid": in_seq(
            dict(
                poses_only,
                **{"frame-000001.pose.txt": "\n".join(" ".join(_fmt(x) for x in r) for r in scaled).encode()},
            )
        ),
        "broken-15-numbers": in_seq(dict(poses_only, **{"frame-000000.pose.txt": b" ".join(pose_text.split()[:15])})),
        "broken-words": in_seq(dict(poses_only, **{"frame-000000.pose.txt": b"identity\n"})),
        "broken-nan": in_seq(dict(poses_only, **{"frame-000000.pose.txt": pose_text.replace(b"0.5", b"nan")})),
        "broken-no-poses": in_seq({"_info.txt": seq["_info.txt"]}),
    }
    fx = fixture_3rscan()
    T = fx["transform"]
    good_index = [
        {
            "reference": fx["reference_id"],
            "type": "validation",
            "scans": [
                {"reference": fx["rescan_id"], "transform": T.T.reshape(-1).tolist(), "removed": [8], "nonrigid": []}
            ],
        }
    ]

    def with_transform(values):
        doc = json.loads(json.dumps(good_index))
        doc[0]["scans"][0]["transform"] = values
        return _json_bytes(doc, 1)

    index_cases = {
        "valid-fixture": _json_bytes(good_index, 1),
        "valid-two-entries": _json_bytes(
            [{"reference": "another-scan", "scans": [], "comment": "\u00e9"}] + good_index
        ),
        "broken-not-a-list": _json_bytes({"scans": good_index}),
        "broken-malformed": _json_bytes(good_index)[:-3],
        "broken-transform-15-numbers": with_transform(T.T.reshape(-1).tolist()[:15]),
        "broken-transform-row-major": with_transform(T.reshape(-1).tolist()),
        "broken-rescan-not-listed": _json_bytes([{"reference": fx["reference_id"], "scans": []}]),
        "broken-missing-mesh": _json_bytes([{"reference": "no-such-scan", "scans": good_index[0]["scans"]}]),
    }
    pose = rot.reshape(-1).tolist()
    intr = {"fx": 3.0, "fy": 3.0, "cx": 1.5, "cy": 1.0, "width": w, "height": h}
    frames = {
        "valid-poses": {"frames.json": _json_bytes({"intrinsics": intr, "frames": [{"pose": pose}, {"pose": pose}]})},
        "valid-images": {
            "frames.json": _json_bytes(
                {
                    "intrinsics": intr,
                    "depth_shift": 4000,
                    "frames": [{"pose": rot.tolist(), "color": "c0.png", "depth": "d0.png"}],
                }
            ),
            "c0.png": _encode_image(".png", w, h),
            "d0.png": _encode_image(".png", w, h, True),
        },
        "broken-missing-image": {
            "frames.json": _json_bytes({"intrinsics": intr, "frames": [{"pose": pose, "color": "gone.png"}]})
        },
        "broken-non-rigid": {
            "frames.json": _json_bytes({"intrinsics": intr, "frames": [{"pose": (2 * rot).reshape(-1).tolist()}]})
        },
        "broken-empty-frames": {"frames.json": _json_bytes({"intrinsics": intr, "frames": []})},
        "broken-image-size": {
            "frames.json": _json_bytes({"intrinsics": intr, "frames": [{"pose": pose, "color": "c0.png"}]}),
            "c0.png": _encode_image(".png", w + 1, h),
        },
        "broken-nan-intrinsics": {
            "frames.json": _json_bytes({"intrinsics": dict(intr, fx=float("nan")), "frames": [{"pose": pose}]})
        },
    }
    rows = "".join(" ".join(_fmt(x) for x in r) + "\n" for r in rot.tolist()).encode()
    transform = {
        "valid-rows": {"transform.txt": rows},
        "valid-commas": {"transform.txt": b", ".join(rows.split())},
        "valid-object": {"transform.json": _json_bytes({"transform": pose})},
        "valid-nested-no-suffix": {"transform": _json_bytes(rot.tolist())},
        "broken-15-numbers": {"transform.txt": b" ".join(rows.split()[:15])},
        "broken-non-rigid": {"transform.txt": rows.replace(b"1.0", b"2.0", 1)},
        "broken-empty": {"transform.txt": b""},
        "broken-words": {"transform.txt": b"identity"},
        "broken-no-key": {"transform.json": _json_bytes({"matrix": pose})},
    }
    return {
        "ply": {k: {"mesh.ply": v} for k, v in ply.items()},
        "obj": obj,
        "info": info_cases,
        "pose": pose_cases,
        "3rscan": {k: {"3RScan.json": v} for k, v in index_cases.items()},
        "frames": frames,
        "transform": transform,
    }


def write_seeds(corpus: Path = CORPUS) -> list:
    """(Re)write the ``valid-*`` and ``broken-*`` cases; ``found-*`` cases are kept."""
    import shutil

    written = []
    for reader, cases in seed_cases().items():
        target = TARGETS[reader]
        folder = corpus / reader
        for old in folder.glob("valid-*") if folder.is_dir() else []:
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        for old in folder.glob("broken-*") if folder.is_dir() else []:
            shutil.rmtree(old) if old.is_dir() else old.unlink()
        for name, tree in cases.items():
            written.append(target.save_case(tree, name, folder))
    return written


def expected_status(case: Path) -> Optional[str]:
    """'ok' for ``valid-*`` cases, 'input_error' for ``broken-*``, None for ``found-*``."""
    for prefix, status in (("valid-", "ok"), ("broken-", "input_error")):
        if case.name.startswith(prefix):
            return status
    return None


def replay(target: Target, corpus: Path = CORPUS):
    """Run every corpus case of ``target``: yields (path, Outcome or Failure)."""
    folder = corpus / target.name
    for path in sorted(folder.iterdir()) if folder.is_dir() else []:
        if path.name.startswith("."):
            continue
        try:
            yield path, run_case(target, target.load_case(path))
        except Failure as failure:
            yield path, failure


# =========================================================================== the long run


class _Watchdog(threading.Thread):
    """Saves the input being read and ends the process when one example stalls inside C
    code for longer than the alarm can catch (``4 * HANG_SECONDS``)."""

    def __init__(self, target: Target, corpus: Path):
        super().__init__(daemon=True)
        self.target, self.corpus = target, corpus
        self.tree, self.started = None, None
        self.done = threading.Event()

    def run(self):
        while not self.done.wait(1.0):
            tree, started = self.tree, self.started
            if tree is not None and time.perf_counter() - started > 4 * HANG_SECONDS:
                path = self.target.save_case(
                    tree, f"found-hang-stuck-{tree_hash(tree)}", self.corpus / self.target.name
                )
                print(f"fuzz: {self.target.name}: an example stalled; saved {path}", file=sys.stderr, flush=True)
                os._exit(3)


def fuzz(
    target: Target,
    examples: Optional[int],
    seconds: Optional[float],
    seed: Optional[int] = None,
    corpus: Path = CORPUS,
    chunk: int = 500,
    progress_every: float = 60.0,
) -> dict:
    """Run ``target`` on generated inputs until ``examples`` calls or ``seconds`` passed.

    Hypothesis generates in chunks of ``chunk`` examples; a failure whose signature is
    new (not in the corpus already) is shrunk, saved to the corpus and then ignored, so
    the run goes on looking for other bugs.

    Returns
    -------
    dict with ``examples`` (reader calls, shrinking included), ``seconds``, ``per_second``,
    ``ok``, ``input_error``, ``failures`` (calls that broke the property), ``known``
    (signatures already in the corpus) and ``new`` (signature -> saved case path).
    """
    known = {outcome.signature for _, outcome in replay(target, corpus) if isinstance(outcome, Failure)}
    stats = {"examples": 0, "ok": 0, "input_error": 0, "failures": 0}
    new, last_failing = {}, {}
    watchdog = _Watchdog(target, corpus)
    watchdog.start()
    start = last_report = time.perf_counter()

    def body(tree):
        watchdog.tree, watchdog.started = tree, time.perf_counter()
        stats["examples"] += 1
        try:
            outcome = run_case(target, tree)
            stats[outcome.status] += 1
        except Failure as failure:
            stats["failures"] += 1
            if failure.signature in known:
                return
            last_failing[failure.signature] = (failure, tree)  # Hypothesis replays the shrunk case last
            raise
        finally:
            watchdog.tree = None

    round_no = 0
    while True:
        elapsed = time.perf_counter() - start
        if (examples is not None and stats["examples"] >= examples) or (seconds is not None and elapsed >= seconds):
            break
        size = chunk if examples is None else max(1, min(chunk, examples - stats["examples"]))
        test = settings(
            max_examples=size,
            deadline=None,
            database=None,
            derandomize=False,
            verbosity=Verbosity.quiet,
            phases=[Phase.generate, Phase.shrink],
            suppress_health_check=list(HealthCheck),
        )(given(target.strategy())(body))
        if seed is not None:
            test = hypothesis_seed(seed * 100003 + round_no)(test)
        round_no += 1
        try:
            test()
        except Exception:
            if not last_failing:  # not a reader failure: a bug in this harness, say so
                raise
        for signature, (failure, tree) in sorted(last_failing.items()):
            if signature not in known:
                name = f"found-{failure.slug}-{tree_hash(tree)}"
                path = target.save_case(tree, name, corpus / target.name)
                new[signature] = str(path)
                known.add(signature)
                print(f"fuzz: {target.name}: NEW {signature} ({failure.detail[:160]}) -> {path}", flush=True)
        last_failing.clear()
        now = time.perf_counter()
        if now - last_report >= progress_every:
            last_report = now
            print(
                f"fuzz: {target.name}: {stats['examples']} examples in {now - start:.0f} s "
                f"({stats['examples'] / (now - start):.1f}/s), ok {stats['ok']}, "
                f"InputError {stats['input_error']}, failures {stats['failures']}",
                flush=True,
            )
    watchdog.done.set()
    total = time.perf_counter() - start
    return dict(
        stats,
        seconds=round(total, 1),
        per_second=round(stats["examples"] / max(total, 1e-9), 1),
        known=sorted(known),
        new=new,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--reader",
        choices=sorted(TARGETS),
        action="append",
        help="reader to fuzz or replay (repeatable; default: all for --replay)",
    )
    parser.add_argument("--minutes", type=float, help="run this long")
    parser.add_argument("--examples", type=int, help="run this many examples")
    parser.add_argument("--seed", type=int, help="make the run reproducible")
    parser.add_argument("--corpus", type=Path, default=CORPUS, help="corpus folder (default: %(default)s)")
    parser.add_argument("--stats", type=Path, help="also write the run's statistics here (JSON)")
    parser.add_argument("--replay", action="store_true", help="replay the corpus and report each case")
    parser.add_argument("--write-seeds", action="store_true", help="rewrite the valid-/broken- seed cases")
    parser.add_argument(
        "--filesystem",
        action="store_true",
        help="fuzz the output folders instead (tests/fuzz_outputs.py), --examples of them",
    )
    args = parser.parse_args(argv)
    if args.filesystem:
        from tests import fuzz_outputs

        print(json.dumps(fuzz_outputs.run(args.examples or 1000, args.seed)))
        return 0
    # Readers log and numpy warns about every odd input (casts of NaN ...): keep the output readable.
    logging.basicConfig(level=logging.ERROR)
    warnings.simplefilter("ignore")
    if args.write_seeds:
        for path in write_seeds(args.corpus):
            print(path)
        return 0
    if args.replay:
        bad = 0
        for name in args.reader or sorted(TARGETS):
            for path, outcome in replay(TARGETS[name], args.corpus):
                want = expected_status(path)
                if isinstance(outcome, Failure):
                    bad += 1
                    print(f"FAIL {path.relative_to(args.corpus)}: {outcome}")
                elif want is not None and outcome.status != want:
                    bad += 1
                    print(
                        f"FAIL {path.relative_to(args.corpus)}: expected {want}, got {outcome.status} {outcome.calls}"
                    )
                else:
                    print(f"ok   {path.relative_to(args.corpus)}: {outcome.status}")
        return 1 if bad else 0
    if not args.reader or len(args.reader) != 1:
        parser.error("give one --reader to fuzz")
    if args.minutes is None and args.examples is None:
        parser.error("give --minutes or --examples")
    global corpus_root
    corpus_root = args.corpus
    target = TARGETS[args.reader[0]]
    with address_space_cap():
        result = fuzz(
            target, args.examples, None if args.minutes is None else args.minutes * 60.0, args.seed, args.corpus
        )
    print(json.dumps(dict(result, reader=target.name), indent=1))
    if args.stats:
        args.stats.write_text(json.dumps(dict(result, reader=target.name), indent=1))
    return 1 if result["known"] or result["new"] else 0


if __name__ == "__main__":
    sys.exit(main())
