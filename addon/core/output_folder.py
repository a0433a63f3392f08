"""Writing a run's results to disk (DESIGN.md §3): atomically, and never a file of the user's.

The tool writes *into* the folder the user names (the folder itself, its mode, owner,
group and any symlink to it stay as they are). Each output is first written completely
into a hidden staging folder inside it (same file system, so every later rename is
atomic), then committed: each file renamed into place, ``changes.json`` last but the
manifest, files of an earlier result that the new one does not write removed, and the
manifest (:data:`MANIFEST`) written last. SIGINT and SIGTERM wait until the commit is
done, so a cancelled or failed run leaves the previous result or the new one, never a
mixture, and a failure before the commit (disk full, an I/O error) leaves the folder as
it was.

The manifest records every file the tool wrote there: ``{"tool": TOOL, "version": 2,
"files": {name: {"kind", "size", "sha256"}}}`` (folders: ``{"kind"}``, names ending in
"/"). It is never trusted for paths: a name that is not plain (absolute, ``..``, ``.``,
empty parts, backslashes) makes the folder refused, and only a file whose size and hash
still equal the record counts as the tool's. So:

* a missing or empty folder is written;
* a folder holding nothing but the tool's own files is written: the earlier files of the
  same kind (``detect``, ``render``, ``debug``, ...) are replaced or removed, other kinds'
  are kept;
* a folder holding anything else (a folder without a manifest included) is the user's:
  refused, or with ``force`` written into: the new files go next to the user's, and still
  only the tool's own earlier files are ever removed;
* a new file whose name is taken by a file that is not the tool's is refused, even with
  ``force``; a file where the folder should be is refused.

:func:`check_output_dir` refuses all of this before any work (it also proves the folder
can be written, and with ``need_bytes`` that it has room). Files are created 0666 and
folders 0777 less the user's umask: colleagues and web servers read results.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import re
import shutil
import signal
import tempfile
import threading
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .detection_result import ChangeObject, DetectionResult
from .errors import InputError
from .scan import Scan

if TYPE_CHECKING:  # imported where used: writing GLBs is the only use
    from .gltf import GlbObject

# Colours by change type (RGB in [0, 1]); unchanged vertices keep a dimmed grey of their own.
TYPE_COLORS = {
    "added": (0.10, 0.75, 0.20),
    "removed": (0.90, 0.15, 0.15),
    "moved": (0.15, 0.45, 0.95),
}

#: The manifest of an output folder (see the module docstring).
MANIFEST = ".scan-changes.json"
TOOL = "scan-changes"
MANIFEST_VERSION = 2
#: Hidden staging folders inside an output folder: ``.scan-changes-staging-<pid>-<random>``.
STAGING_PREFIX = ".scan-changes-staging-"
#: The names ``detect`` writes whatever the result (``objects/<id>_<type>.glb`` besides).
DETECT_FILES = ("changes.json", "reference_labels.ply", "rescan_labels.ply", "report.png", "objects/")
_OBJECT_FILE = re.compile(r"\d+_(added|removed|moved)\.glb")
# errno values that mean "this folder cannot take our files", whatever the path.
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}


def _umask() -> int:
    """The process umask, read without changing it where the OS allows (threads)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _plain(rel: str) -> bool:
    """True for a relative posix path of plain names inside a folder ("a", "a/b", "a/")."""
    if not isinstance(rel, str) or not rel or "\\" in rel or "\0" in rel or rel.startswith("/"):
        return False
    parts = rel[:-1].split("/") if rel.endswith("/") else rel.split("/")
    return all(part not in ("", ".", "..") for part in parts)


def file_sha256(path) -> str:
    """The sha256 of a file's bytes (hex), read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _record(path: Path, kind: str) -> dict:
    """The manifest entry of one file (or folder) the tool wrote."""
    if path.is_dir():
        return {"kind": kind}
    return {"kind": kind, "size": path.stat().st_size, "sha256": file_sha256(path)}


def _entries(folder: Path) -> set:
    """Relative posix paths of everything under ``folder``, folders ending in "/", without
    the manifest and the tool's staging folders (symlinks are listed, never followed)."""
    out = set()
    for dirpath, dirnames, filenames in os.walk(folder):
        rel = Path(dirpath).relative_to(folder)
        if rel == Path("."):
            dirnames[:] = [d for d in dirnames if not d.startswith(STAGING_PREFIX)]
        out.update(
            (rel / name).as_posix() + "/" for name in dirnames if not os.path.islink(os.path.join(dirpath, name))
        )
        out.update((rel / name).as_posix() for name in dirnames if os.path.islink(os.path.join(dirpath, name)))
        out.update((rel / name).as_posix() for name in filenames)
    out.discard(MANIFEST)
    return out


def read_manifest(folder) -> tuple:
    """``(files, pending)`` of the manifest of ``folder``: ``{name: entry}`` of the files it
    records, and of the files a commit was moving in when it was last written ({} if none).

    Raises
    ------
    InputError : the manifest names a path that is not a plain name inside the folder.
    """
    path = Path(folder) / MANIFEST
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}, {}  # none, or not ours to read: the folder counts as the user's
    if not isinstance(data, dict) or data.get("tool") != TOOL:
        return {}, {}
    files, pending = data.get("files"), data.get("pending", {})
    if data.get("version") != MANIFEST_VERSION or not isinstance(files, dict) or not isinstance(pending, dict):
        return {}, {}  # an older tool's manifest recorded no hashes: nothing is proven ours
    for rel, entry in [*files.items(), *pending.items()]:
        if not _plain(rel) or not isinstance(entry, dict) or not isinstance(entry.get("kind"), str):
            raise InputError(
                path,
                f"lists {rel!r}, which is not a plain name inside the folder; "
                f"this tool does not trust it: remove {MANIFEST} or pick "
                f"another folder",
            )
    return files, pending


def manifest_complete(folder) -> bool:
    """True when ``folder``'s manifest says its last commit finished."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        data = json.loads((Path(folder) / MANIFEST).read_text())
        return data.get("tool") == TOOL and data.get("complete") is True
    return False


def _is_ours(folder: Path, rel: str, entry: dict) -> bool:
    """True when ``folder/rel`` is still exactly what the tool recorded."""
    path = folder / rel
    if path.is_symlink():
        return False
    if rel.endswith("/"):
        return path.is_dir() and "size" not in entry
    try:
        return path.is_file() and path.stat().st_size == entry.get("size") and file_sha256(path) == entry.get("sha256")
    except OSError:
        return False


def _ours(folder: Path) -> dict:
    """``{name: entry}`` of the recorded files that are still the tool's (size and hash)."""
    files, pending = read_manifest(folder)
    out = {}
    for rel in set(files) | set(pending):
        for entry in (files.get(rel), pending.get(rel)):
            if entry is not None and _is_ours(folder, rel, entry):
                out[rel] = entry
                break
    return out


def folder_state(out_dir) -> str:
    """What ``out_dir`` is: "missing", "empty", "ours" (nothing but the tool's own files),
    "users" (anything else in it) or "not-a-folder"."""
    out_dir = Path(out_dir)
    if not out_dir.exists() and not out_dir.is_symlink():
        return "missing"
    if not out_dir.is_dir():
        return "not-a-folder"
    ours = _ours(out_dir)  # reads (and so checks) the manifest, even beside no files
    entries = _entries(out_dir)
    if not entries:
        return "empty"
    return "ours" if entries <= set(ours) else "users"


def _existing_ancestor(path: Path) -> Path:
    p = Path(os.path.abspath(path))
    while not p.exists() and not p.is_symlink():
        p = p.parent
    return p


def _probe_writable(folder: Path, target: Path) -> None:
    """Prove a file can be created in ``folder`` (root passes permission bits; a probe does not lie)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=f"{STAGING_PREFIX}probe-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(target, f"cannot be written: {folder} refuses new files ({e.strerror or e})") from None


def check_output_dir(out_dir, kind: str = "detect", force: bool = False, new_files=(), need_bytes: int = 0) -> str:
    """Refuse ``out_dir`` early (before any work) when an output of ``kind`` may not go there.

    Parameters
    ----------
    out_dir : path
    kind : str, the kind of output (recorded in the folder's manifest)
    force : bool, accept a folder holding files that are not the tool's (they are kept)
    new_files : iterable of relative paths the output will write, where known; a name
        taken by a file that is not the tool's is refused (even with ``force``)
    need_bytes : int, the estimated size of the outputs; refused when the file system
        has less free space

    Returns
    -------
    The :func:`folder_state`.

    Raises
    ------
    InputError : one line naming the folder (or file) and what to do.
    """
    out_dir = Path(out_dir)
    ancestor = _existing_ancestor(out_dir)
    if not ancestor.is_dir():
        raise InputError(out_dir, f"cannot be made: {ancestor} is a file, not a folder")
    state = folder_state(out_dir)
    if state == "not-a-folder":
        raise InputError(out_dir, "exists and is not a folder; name a new or empty output folder")
    if state == "users" and not force:
        raise InputError(
            out_dir,
            "is a folder holding files this tool did not write; name "
            "a new or empty output folder (or add --force to write "
            "next to them; nothing of yours is deleted)",
        )
    if state in ("users", "ours"):
        _refuse_collisions(out_dir, new_files)
    _probe_writable(ancestor, out_dir)
    if need_bytes:
        free = shutil.disk_usage(ancestor).free
        if free < need_bytes:
            raise InputError(
                out_dir, f"has {free / 2**20:.1f} MiB free, and the outputs need about {need_bytes / 2**20:.1f} MiB"
            )
    return state


def _refuse_collisions(out_dir: Path, new_files) -> None:
    """Refuse when a name the output writes is taken by something that is not the tool's."""
    ours = _ours(out_dir)
    for rel in sorted(new_files):
        target = out_dir / rel
        if rel in ours or not (target.exists() or target.is_symlink()):
            continue
        if rel.endswith("/") and target.is_dir() and not target.is_symlink():
            continue  # a folder the new files go into (its own files are checked)
        raise InputError(
            target,
            "exists and was not written by this tool; it is not "
            "replaced even with --force: move it away or pick another folder",
        )


def detect_collisions(out_dir) -> list:
    """The names ``detect`` will write that can be checked before it runs: its fixed files
    and every ``objects/<id>_<type>.glb`` already in the folder (a later result may write
    any of them)."""
    out_dir = Path(out_dir)
    names = list(DETECT_FILES)
    objects = out_dir / "objects"
    if objects.is_dir() and not objects.is_symlink():
        names += [f"objects/{n}" for n in os.listdir(objects) if _OBJECT_FILE.fullmatch(n)]
    return names


@contextlib.contextmanager
def signals_deferred():
    """SIGINT and SIGTERM wait until the block is done (main thread only), then act."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught = []
    previous = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):
            previous[sig] = signal.signal(sig, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if caught:
            raise KeyboardInterrupt


def _fsync(path) -> None:
    """Flush one file's (or folder's) data to disk, where the OS allows it."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_error(out_dir: Path, e: OSError) -> InputError:
    return InputError(out_dir, f"cannot write the outputs ({e.strerror or e}); the folder was left as it was")


@contextlib.contextmanager
def atomic_dir(out_dir, kind: str = "detect", force: bool = False):
    """Yield a staging folder whose contents are committed into ``out_dir`` when the block
    succeeds (see the module docstring for the rules).

    On any exception (including KeyboardInterrupt) the staging folder is removed, a
    folder this call created is removed again, and ``out_dir`` is left as it was.

    Raises
    ------
    InputError : ``out_dir`` is refused (before the block runs), or cannot be written
        (full, read-only: one line; nothing of the previous result lost).
    """
    out_dir = Path(out_dir)
    check_output_dir(out_dir, kind, force)
    created = []
    try:
        missing = [p for p in [out_dir, *out_dir.parents] if not p.exists()]
        for p in reversed(missing):
            p.mkdir()
            created.append(p)
        tmp = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX + f"{os.getpid()}-", dir=out_dir))
    except OSError as e:
        _remove_created(created)
        raise InputError(out_dir, f"cannot write the output folder ({e.strerror or e})") from None
    committed = False
    try:
        try:
            yield tmp
            new = {rel: _record(tmp / rel, kind) for rel in _entries(tmp)}
            # Checked again: the folder may have changed while the run worked.
            check_output_dir(out_dir, kind, force, new_files=new)
            for rel in new:
                if not rel.endswith("/"):
                    _fsync(tmp / rel)
            with signals_deferred():
                _commit(tmp, out_dir, kind, new)
                committed = True
        except OSError as e:
            if committed:
                raise
            raise _write_error(out_dir, e) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if not committed:
            _remove_created(created)


def _remove_created(created) -> None:
    """Remove the folders a failed write created (deepest first), if still empty."""
    for p in reversed(created):
        with contextlib.suppress(OSError):
            p.rmdir()


def _commit(tmp: Path, out_dir: Path, kind: str, new: dict) -> None:
    """Move the staged files into ``out_dir``, drop the tool's stale files of ``kind``,
    write the manifest last. Renames and unlinks only (no space needed) but the manifest,
    which is staged first."""
    old = _ours(out_dir)
    files = {rel: e for rel, e in old.items() if e["kind"] != kind or rel in new}
    files.update(new)
    # While the files move, the manifest on disk records the old files and, as pending,
    # the new ones: a crash mid-way leaves a folder the next run still knows as the tool's.
    _write_manifest(out_dir, old, pending=new)
    mask = _umask()
    folders = sorted(r for r in new if r.endswith("/"))
    order = [r for r in sorted(new) if not r.endswith("/") and r != "changes.json"]
    order += [r for r in new if r == "changes.json"]
    for rel in folders:  # folders before their files
        target = out_dir / rel
        if not target.is_dir():
            target.mkdir(mode=0o777 & ~mask)
            os.chmod(target, 0o777 & ~mask)
    for rel in order:
        os.chmod(tmp / rel, 0o666 & ~mask)
        os.replace(tmp / rel, out_dir / rel)
    for rel in sorted(old, reverse=True):  # files before the folders holding them
        if old[rel]["kind"] == kind and rel not in new:
            path = out_dir / rel
            with contextlib.suppress(OSError):  # a folder still holding others' files stays
                if rel.endswith("/"):
                    path.rmdir()
                elif _is_ours(out_dir, rel, old[rel]):
                    path.unlink()
    _write_manifest(out_dir, {r: e for r, e in files.items() if (out_dir / r).exists()})
    _fsync(out_dir)


def _write_manifest(folder: Path, files: dict, pending=None) -> None:
    data = {
        "tool": TOOL,
        "version": MANIFEST_VERSION,
        "complete": pending is None,
        "files": dict(sorted(files.items())),
    }
    if pending is not None:
        # The new files' records, for a file that was renamed in before a crash.
        data["pending"] = dict(sorted(pending.items()))
    write_json_atomic(folder / MANIFEST, data)


def sweep_staging(out_dir) -> None:
    """Remove staging folders a killed run left in ``out_dir`` (named by this tool only)."""
    out_dir = Path(out_dir)
    with contextlib.suppress(OSError):
        for name in os.listdir(out_dir):
            path = out_dir / name
            if name.startswith(STAGING_PREFIX) and path.is_dir() and not path.is_symlink():
                shutil.rmtree(path, ignore_errors=True)


@contextlib.contextmanager
def atomic_file(path):
    """Yield a temporary path beside ``path``; when the block succeeds it becomes ``path``.

    The temporary file is in the same folder (so the rename is atomic), is flushed to disk
    (fsync) and gets mode 0666 & ~umask before ``os.replace``. On any exception (including
    KeyboardInterrupt) it is removed and ``path`` is left as it was.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        _fsync(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_json_atomic(path, data) -> None:
    """Write ``data`` as strict JSON (no NaN) to ``path`` through a temp file, fsync and
    ``os.replace`` (mode 0666 & ~umask)."""
    with atomic_file(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(data, f, indent=1, allow_nan=False)


def change_colors(base_colors: np.ndarray, labels: np.ndarray, types: dict) -> np.ndarray:
    """Per-vertex colours: the type colour on changed vertices, dimmed grey elsewhere.

    Parameters
    ----------
    base_colors : (n, 3) float in [0, 1]
    labels : (n,) int change id per vertex, -1 = unchanged
    types : dict change id -> type name

    Returns
    -------
    (n, 3) float32 in [0, 1]
    """
    grey = base_colors.mean(axis=1, keepdims=True) * 0.6 + 0.2
    out = np.repeat(grey, 3, axis=1).astype(np.float32)
    for cid, typ in types.items():
        out[labels == cid] = TYPE_COLORS[typ]
    return out


def output_bytes(*scans: Scan) -> int:
    """A generous estimate of what ``detect`` writes for these scans, in bytes: the labelled
    PLY (position, colour, id: 19 bytes a vertex, 13 a face) and, at most, every vertex in
    an object's GLB (position, normal-free colour, score, index: 36 and 12), plus the report."""
    return sum(55 * s.n_vertices + 25 * len(s.faces) for s in scans) + (4 << 20)


def check_detect_output(out_dir, force: bool = False, scans=()) -> str:
    """:func:`check_output_dir` for ``detect``: its fixed names, the object files already
    there, and (given the loaded ``scans``) the free space the outputs need."""
    return check_output_dir(
        out_dir, "detect", force, new_files=detect_collisions(out_dir), need_bytes=output_bytes(*scans) if scans else 0
    )


def write_outputs(
    out_dir,
    reference: Scan,
    rescan: Scan,
    result: DetectionResult,
    rescan_to_own=None,
    report_writer=None,
    force: bool = False,
) -> Path:
    """Write changes.json (every object), and for the listed objects the labelled PLYs,
    one GLB each and report.png.

    Parameters
    ----------
    out_dir : path
        Final folder: missing, empty or a previous result (replaced atomically); a folder
        holding other files only with ``force`` (see :func:`atomic_dir`).
    reference, rescan : Scan
        The scans the result indexes, both in the reference frame.
    result : DetectionResult
    rescan_to_own : (4, 4) or None
        Maps the (reference-frame) rescan back to its own frame for ``rescan_labels.ply``,
        so that file overlays the user's rescan mesh.
    report_writer : callable(path, reference, rescan, result) or None
        Draws ``report.png``; the default is the bpy-free top-view drawing.
    force : bool
        Write into a folder that holds files the tool did not write (they are kept).
    """
    from .io_mesh import write_ply
    from .report_opencv import draw_report

    shown = result.listed_only()  # unlisted objects live in changes.json alone
    types = {o.id: o.type for o in shown.objects}
    with atomic_dir(out_dir, "detect", force) as tmp:
        write_json_atomic(tmp / "changes.json", result.to_json())
        for name, scan in (("reference", reference), ("rescan", rescan)):
            verts = scan.vertices
            if name == "rescan" and rescan_to_own is not None:
                from .geometry import transform_points

                verts = transform_points(rescan_to_own, verts)
            labels = shown.labels[name].astype(np.int32)
            write_ply(
                tmp / f"{name}_labels.ply",
                verts,
                scan.faces,
                change_colors(scan.colors, labels, types),
                vertex_properties={"change_id": labels},
            )
        (tmp / "objects").mkdir()
        by_scan = {"reference": reference, "rescan": rescan}
        for obj in shown.objects:
            write_object_glb(
                tmp / "objects" / f"{obj.id}_{obj.type}.glb", by_scan[obj.scan], obj, shown.scores[obj.scan]
            )
        (report_writer or draw_report)(tmp / "report.png", reference, rescan, shown)
    return Path(out_dir)


def cut_submesh(scan: Scan, vertex_indices: np.ndarray):
    """The part of ``scan`` spanned by ``vertex_indices``.

    Returns
    -------
    vertices (k, 3), faces (f, 3) re-indexed into the k vertices (faces whose three corners
    are all selected), colors (k, 3). Vertex ``i`` of the result is
    ``scan.vertices[vertex_indices[i]]``.
    """
    idx = np.asarray(vertex_indices, dtype=np.int64)
    remap = np.full(scan.n_vertices, -1, dtype=np.int64)
    remap[idx] = np.arange(len(idx))
    f = remap[scan.faces]
    f = f[(f >= 0).all(axis=1)]
    return scan.vertices[idx], f, scan.colors[idx]


def object_glb(scan: Scan, change: ChangeObject, scores: np.ndarray) -> GlbObject:
    """The :class:`~.gltf.GlbObject` of ``change``, cut from ``scan`` (``scores``: the
    scan's (n,) per-vertex scores)."""
    from .colors import srgb_to_linear
    from .gltf import GlbObject, change_extras

    idx = np.asarray(change.vertex_indices, dtype=np.int64)
    v, f, c = cut_submesh(scan, idx)
    return GlbObject(
        name=f"{change.id:03d}_{change.type}",
        vertices=v,
        faces=f,
        colors=srgb_to_linear(c),
        change_id=change.id,
        scores=np.asarray(scores)[idx],
        scan_index=idx,
        extras=change_extras(change.to_json()),
    )


def write_object_glb(path, scan: Scan, change: ChangeObject, scores: np.ndarray) -> None:
    """One changed object as a GLB (the format of :mod:`.gltf`, as the add-on writes it)."""
    from .gltf import write_glb

    write_glb(path, [object_glb(scan, change, scores)])
