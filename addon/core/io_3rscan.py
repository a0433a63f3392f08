"""Scan pairs: the 3RScan layout and generic mesh pairs.

3RScan (``ROOT/3RScan.json`` and ``ROOT/<scan_id>/``, see DESIGN.md §2):
each reference entry of ``3RScan.json`` lists its rescans with the rescan->reference
``transform`` as 16 floats in **column-major** order. A scan folder holds
``mesh.refined.v2.obj`` (+ mtl and texture) and ``sequence/`` or ``sequence.zip`` with
``_info.txt``, ``frame-NNNNNN.color.jpg``, ``frame-NNNNNN.depth.pgm`` (uint16 mm) and
``frame-NNNNNN.pose.txt`` (4x4 camera->world, OpenCV axes, in the scan's own frame).

A :class:`ScanPair` always holds the rescan **already mapped into the reference
frame** (vertices and frame poses; vertex order untouched) plus the transform applied.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import zipfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .errors import InputError
from .geometry import is_rigid, rigidity_error
from .io_mesh import read_mesh
from .scan import Frames, Intrinsics, Scan

log = logging.getLogger(__name__)

INDEX_NAME = "3RScan.json"
MESH_NAME = "mesh.refined.v2.obj"
_FRAME = re.compile(r"frame-(\d+)\.pose\.txt$")


@dataclass
class ScanPair:
    """A reference scan and a rescan, both in the reference frame.

    Attributes
    ----------
    reference : Scan
    rescan : Scan
        Vertices and frame poses already mapped by ``transform``; file vertex order.
    transform : (4, 4) float64
        The rescan->reference rigid transform that was applied to ``rescan``.
    """

    reference: Scan
    rescan: Scan
    transform: np.ndarray


# --------------------------------------------------------------------------- 3RScan.json


def read_3rscan_index(root) -> list:
    """Parse and check ``ROOT/3RScan.json``.

    Parameters
    ----------
    root : str or os.PathLike, the 3RScan folder

    Returns
    -------
    list of dict
        The reference entries as stored: each has ``reference`` (scan id) and ``scans``
        (list of dicts with ``reference`` = rescan id, ``transform`` = 16 floats
        column-major rescan->reference, and ``rigid``/``removed``/``nonrigid`` when the
        dataset gives them).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "3RScan folder not found" if not root.exists() else "not a folder")
    index_path = root / INDEX_NAME
    if not index_path.is_file():
        raise InputError(index_path, f"missing: a 3RScan folder needs {INDEX_NAME} at its top")
    entries = _load_json(index_path)
    if not isinstance(entries, list):
        raise InputError(index_path, "expected a JSON list of reference scans at the top level")
    seen = {}
    for i, entry in enumerate(entries):
        where = f"entry {i}"
        if not isinstance(entry, dict) or "reference" not in entry:
            raise InputError(index_path, f"{where} has no 'reference' key")
        _check_scan_id(index_path, entry["reference"], where)
        where = f"entry {i} (reference {entry['reference']})"
        scans = entry.get("scans", [])
        if not isinstance(scans, list):
            raise InputError(index_path, f"{where}: 'scans' is not a list")
        for j, scan in enumerate(scans):
            if not isinstance(scan, dict) or "reference" not in scan:
                raise InputError(index_path, f"{where}: scan {j} has no 'reference' key (the rescan id)")
            rid = scan["reference"]
            _check_scan_id(index_path, rid, f"{where}: scan {j}")
            if rid in seen:
                raise InputError(
                    index_path,
                    f"rescan {rid} is listed twice (under reference {seen[rid]} and {entry['reference']}); keep one",
                )
            seen[rid] = entry["reference"]
            if "transform" in scan:
                t = scan["transform"]
                if not (isinstance(t, list) and len(t) == 16 and all(_is_number(x) for x in t)):
                    raise InputError(
                        index_path, f"{where}: rescan {rid} has a 'transform' that is not 16 finite numbers"
                    )
    return entries


def _check_scan_id(index_path: Path, scan_id, where: str) -> None:
    """A scan id names a folder directly inside the 3RScan root: a plain folder name."""
    if not (
        isinstance(scan_id, str)
        and scan_id
        and scan_id not in (".", "..")
        and "/" not in scan_id
        and "\\" not in scan_id
        and "\0" not in scan_id
    ):
        raise InputError(
            index_path, f"{where}: scan id {scan_id!r} is not a plain folder name inside the 3RScan folder"
        )


def list_rescans(root) -> list:
    """Every rescan id listed in ``ROOT/3RScan.json``, in file order."""
    return [s["reference"] for e in read_3rscan_index(root) for s in e.get("scans", [])]


def find_rescan(root, rescan_id: str):
    """The reference id and the ``3RScan.json`` entry of one rescan.

    Returns
    -------
    ref_id : str
    entry : dict, the rescan's item of its reference's ``scans`` list
    """
    entries = read_3rscan_index(root)
    for e in entries:
        for s in e.get("scans", []):
            if s["reference"] == rescan_id:
                return e["reference"], s
    index_path = Path(root) / INDEX_NAME
    if any(e["reference"] == rescan_id for e in entries):
        raise InputError(index_path, f"'{rescan_id}' is a reference scan, not a rescan; name one of its rescans")
    ids = [s["reference"] for e in entries for s in e.get("scans", [])]
    some = ", ".join(ids[:3]) + (", ..." if len(ids) > 3 else "")
    raise InputError(
        index_path,
        f"rescan id '{rescan_id}' is not listed; the file lists "
        f"{len(ids)} rescan ids" + (f" (e.g. {some})" if ids else ""),
    )


def column_major_transform(values) -> np.ndarray:
    """(4, 4) float64 from 16 numbers stored column by column (3RScan's convention)."""
    return np.asarray(values, dtype=np.float64).reshape(4, 4).T


# --------------------------------------------------------------------------- frames


def load_frames(scan_dir, cache_dir=None) -> "Frames | None":
    """The posed RGB-D sequence of a 3RScan scan folder, or None when it has none.

    Parameters
    ----------
    scan_dir : str or os.PathLike
        Holds ``sequence/`` or ``sequence.zip``.
    cache_dir : str or os.PathLike or None
        Where frames of a ``sequence.zip`` are extracted (once; the zip is never
        changed). Default: ``$SCAN_CHANGES_CACHE``, else ``$XDG_CACHE_HOME/scan_changes``,
        else ``~/.cache/scan_changes``.

    Returns
    -------
    Frames or None
        Frames in numeric order of their number; poses (n, 4, 4) camera->world in the
        scan's own frame; ``intrinsics`` of the colour images, ``depth_intrinsics`` of
        the depth images when ``_info.txt`` gives them; ``depth_shift`` from
        ``m_depthShift`` (default 1000).
    """
    scan_dir = Path(scan_dir)
    folder, archive = scan_dir / "sequence", scan_dir / "sequence.zip"
    if folder.is_dir():
        seq = folder
    elif archive.is_file():
        seq = _extract_sequence(archive, cache_dir)
    else:
        return None
    info_path = seq / "_info.txt"
    if not info_path.is_file():
        raise InputError(_user_path(info_path, folder, archive), "missing: the sequence has no _info.txt")
    info = _read_info(info_path)
    shown_info = _user_path(info_path, folder, archive)
    color, depth = _intrinsics(shown_info, info, "Color"), None
    if color is None:
        raise InputError(
            shown_info, "no m_calibrationColorIntrinsic (with m_colorWidth, m_colorHeight): cannot place the frames"
        )
    numbered = sorted((int(m.group(1)), p.name) for p in seq.iterdir() if (m := _FRAME.match(p.name)))
    if not numbered:
        raise InputError(_user_path(seq, folder, archive), "the sequence has no frame-NNNNNN.pose.txt files")
    declared = info.get("m_frames.size")
    if declared and declared[0] != len(numbered):
        log.warning("%s: m_frames.size = %d but %d pose files were found", shown_info, int(declared[0]), len(numbered))
    poses, names, colors, depths = [], [], [], []
    for _, pose_name in numbered:
        stem = pose_name[: -len(".pose.txt")]
        poses.append(_read_pose(seq / pose_name, _user_path(seq / pose_name, folder, archive)))
        names.append(stem)
        colors.append(seq / f"{stem}.color.jpg")
        depths.append(seq / f"{stem}.depth.pgm")
    color_paths = _image_list(colors, folder, archive)
    depth_paths = _image_list(depths, folder, archive)
    if depth_paths is not None:
        depth = _intrinsics(shown_info, info, "Depth")
        if depth is None:
            raise InputError(
                shown_info,
                "depth images exist but there is no m_calibrationDepthIntrinsic with m_depthWidth/m_depthHeight",
            )
        _check_image_size(depth_paths[0], depth, _user_path(Path(depth_paths[0]), folder, archive))
    if color_paths is not None:
        _check_image_size(color_paths[0], color, _user_path(Path(color_paths[0]), folder, archive))
    shift = float(info["m_depthShift"][0]) if info.get("m_depthShift") else 1000.0
    return Frames(
        intrinsics=color,
        poses=np.stack(poses),
        color_paths=color_paths,
        depth_paths=depth_paths,
        depth_intrinsics=depth,
        depth_shift=shift,
        names=names,
    )


def _default_cache() -> Path:
    if os.environ.get("SCAN_CHANGES_CACHE"):
        return Path(os.environ["SCAN_CHANGES_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "scan_changes"


def _extract_sequence(archive: Path, cache_dir) -> Path:
    """Extract the frame files of ``sequence.zip`` into a cache folder keyed by the zip.

    Members are matched by base name (any folder prefix inside the zip), written only
    when missing or of the wrong size, so a second load reads nothing from the zip.
    """
    st = archive.stat()
    key = hashlib.sha1(f"{archive.resolve()}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()[:16]
    out = Path(cache_dir or _default_cache()) / "sequences" / f"{archive.parent.name}-{key}"
    try:
        zf = zipfile.ZipFile(archive)
    except (zipfile.BadZipFile, OSError) as exc:
        raise InputError(archive, f"cannot open this zip file ({exc})") from None
    with zf:
        out.mkdir(parents=True, exist_ok=True)
        for member in zf.infolist():
            name = member.filename.rsplit("/", 1)[-1]
            # Base names only: a crafted member path cannot escape the cache folder.
            if member.is_dir() or not (name == "_info.txt" or name.startswith("frame-")):
                continue
            target = out / name
            if target.is_file() and target.stat().st_size == member.file_size:
                continue
            tmp = target.with_name(target.name + ".part")
            try:
                with zf.open(member) as src, open(tmp, "wb") as dst:
                    while chunk := src.read(1 << 20):
                        dst.write(chunk)
            except (zipfile.BadZipFile, OSError, EOFError) as exc:
                raise InputError(archive, f"cannot extract {member.filename} ({exc})") from None
            os.replace(tmp, target)  # never leave a half-written frame behind
    return out


def _user_path(path: Path, folder: Path, archive: Path) -> str:
    """The name a user knows a sequence file by: inside sequence.zip, or the file itself."""
    if folder.is_dir():
        return str(path)
    return f"{archive}:{path.name}"


def _read_info(path: Path) -> dict:
    """``_info.txt`` as key -> list of floats (non-numeric values are skipped)."""
    info = {}
    for line in path.read_text(errors="replace").splitlines():
        if "=" not in line:
            continue
        key, _, value = line.partition("=")
        try:
            info[key.strip()] = [float(x) for x in value.split()]
        except ValueError:
            continue  # e.g. m_sensorName = StructureIO
    return info


def _intrinsics(shown, info: dict, which: str) -> "Intrinsics | None":
    """Intrinsics from ``m_calibration<which>Intrinsic`` and ``m_<which>Width/Height``."""
    k = info.get(f"m_calibration{which}Intrinsic")
    w, h = info.get(f"m_{which.lower()}Width"), info.get(f"m_{which.lower()}Height")
    if not k or not w or not h:
        return None
    if len(k) not in (9, 16):
        raise InputError(shown, f"m_calibration{which}Intrinsic has {len(k)} numbers, expected 16")
    # A 4x4 (or 3x3) matrix row by row: fx 0 cx 0 / 0 fy cy 0 / ...
    n = 4 if len(k) == 16 else 3
    fx, cx, fy, cy = k[0], k[2], k[n + 1], k[n + 2]
    if not (fx > 0 and fy > 0 and w[0] > 0 and h[0] > 0):
        raise InputError(shown, f"m_calibration{which}Intrinsic or the image size is not positive")
    return Intrinsics(fx=fx, fy=fy, cx=cx, cy=cy, width=int(w[0]), height=int(h[0]))


def _read_pose(path: Path, shown) -> np.ndarray:
    """A (4, 4) rigid camera->world pose from a text file of 16 numbers."""
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except ValueError:
        raise InputError(shown, "the pose is not 16 numbers") from None
    if values.size != 16:
        raise InputError(shown, f"the pose has {values.size} numbers, expected 16 (a 4x4 matrix)")
    pose = values.reshape(4, 4)
    if not is_rigid(pose):
        raise InputError(
            shown,
            f"the pose is not a rigid transform (rotation error {rigidity_error(pose):.3g}, or non-finite values)",
        )
    return pose


def _image_list(paths, folder: Path, archive: Path):
    """The image paths as strings if every frame has one, None if none has; else error."""
    exists = [p.is_file() for p in paths]
    if not any(exists):
        return None
    if not all(exists):
        missing = paths[exists.index(False)]
        raise InputError(
            _user_path(missing, folder, archive),
            f"missing: {sum(exists)} of {len(paths)} frames have this kind of image",
        )
    return [str(p) for p in paths]


def _check_image_size(path: str, intr: Intrinsics, shown, source: str = "_info.txt") -> None:
    """InputError when the image is unreadable or not ``intr.width`` x ``intr.height``."""
    import cv2

    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(shown, "cannot read this image")
    h, w = img.shape[:2]
    if (w, h) != (intr.width, intr.height):
        raise InputError(shown, f"the image is {w}x{h} but {source} says {intr.width}x{intr.height}")


# --------------------------------------------------------------------------- pairs


def load_3rscan_pair(root, rescan_id: str, with_frames: bool = True, cache_dir=None) -> ScanPair:
    """Load a rescan and its reference from a 3RScan folder.

    Parameters
    ----------
    root : str or os.PathLike, the folder holding ``3RScan.json``
    rescan_id : str
    with_frames : bool
        Also load both scans' captured frames (``sequence/`` or ``sequence.zip``): the
        rescan's are the render poses; the reference's tell where it looked (a place it
        never looked at is not evidence of change, :mod:`addon.core.visibility`).
    cache_dir : see :func:`load_frames`

    Returns
    -------
    ScanPair
        ``rescan`` mapped into the reference frame by the ``3RScan.json`` transform.
    """
    root = Path(root)
    ref_id, entry = find_rescan(root, rescan_id)
    if "transform" not in entry:
        raise InputError(root / INDEX_NAME, f"rescan {rescan_id} has no 'transform' key")
    T = column_major_transform(entry["transform"])
    if not is_rigid(T):
        raise InputError(
            root / INDEX_NAME,
            f"the transform of rescan {rescan_id} is not rigid (error {rigidity_error(T):.3g}; expected column-major)",
        )
    reference = _read_scan_mesh(root, ref_id)
    rescan = _read_scan_mesh(root, rescan_id)
    if with_frames:
        _check_mesh_for_frames(reference)
        _check_mesh_for_frames(rescan)
        frames = load_frames(root / rescan_id, cache_dir)
        if frames is not None:
            rescan.frames = _check_pose_units(frames, rescan, root / rescan_id / "sequence")
        frames = load_frames(root / ref_id, cache_dir)
        if frames is not None:
            reference.frames = _check_pose_units(frames, reference, root / ref_id / "sequence")
    return ScanPair(reference=reference, rescan=rescan.transformed(T), transform=T)


def pair_fingerprint(root, rescan_id: str) -> dict:
    """What a 3RScan pair's result depends on, for ``--resume`` to tell a result of other inputs.

    Returns
    -------
    dict, JSON-ready: the reference id, the rescan's ``3RScan.json`` transform, the sha256
    of both meshes and, per scan, a sha256 over its sequence's file names and sizes (frames
    are many and large: a changed, added or removed frame changes its size or the list).
    """
    from .output_folder import file_sha256

    root = Path(root)
    ref_id, entry = find_rescan(root, rescan_id)
    out = {"reference": ref_id, "transform": entry.get("transform")}
    for role, scan_id in (("reference", ref_id), ("rescan", rescan_id)):
        try:
            out[f"{role}_mesh_sha256"] = file_sha256(root / scan_id / MESH_NAME)
        except OSError:
            out[f"{role}_mesh_sha256"] = "missing"
        seq = hashlib.sha256()
        for name in ("sequence", "sequence.zip"):
            path = root / scan_id / name
            files = sorted(path.rglob("*")) if path.is_dir() else [path] if path.is_file() else []
            for f in files:
                if f.is_file():
                    seq.update(f"{f.relative_to(root / scan_id).as_posix()}\0{f.stat().st_size}\n".encode())
        out[f"{role}_sequence_sha256"] = seq.hexdigest()
    return out


def _read_scan_mesh(root: Path, scan_id: str) -> Scan:
    path = root / scan_id / MESH_NAME
    if not path.is_file():
        raise InputError(path, f"missing: scan {scan_id} has no {MESH_NAME}")
    scan = read_mesh(path)
    scan.id = scan_id
    return scan


def _check_mesh_for_frames(scan: Scan) -> None:
    """Frames are checked against the mesh's extent: a mesh without one is the problem."""
    if scan.n_vertices < 3 or len(scan.faces) == 0:
        raise InputError(
            scan.path,
            f"the mesh has {scan.n_vertices} vertices and {len(scan.faces)} faces: it is not a scan of a room",
        )


def _check_pose_units(frames: Frames, scan: Scan, where) -> Frames:
    """Check numerically that the camera centres lie in (a margin around) the mesh.

    Real 3RScan sequences may store translations in millimetres: when the centres fit
    only after dividing by 1000, rescale them with a warning; if neither fits, the poses
    do not belong to this mesh and the run cannot be trusted. Dividing by 1000 pulls any
    wrong values towards the origin, which may well lie inside the room, so millimetres
    are accepted only if the rescaled cameras still spread over at least 5 % of the room
    (a capture walks around; collapsed centres mean some other scale).
    """
    lo, hi = scan.vertices.min(axis=0), scan.vertices.max(axis=0)
    extent = float((hi - lo).max())
    margin = 0.5 + 0.25 * extent  # metres: a camera may stand in a doorway

    def inside(centres):
        return float(np.mean(np.all((centres >= lo - margin) & (centres <= hi + margin), axis=1)))

    centres = frames.poses[:, :3, 3]
    if inside(centres) >= 0.9:
        return frames
    scaled = centres / 1000.0
    spread = float((scaled.max(axis=0) - scaled.min(axis=0)).max())
    if inside(scaled) >= 0.9 and (len(scaled) == 1 or spread >= 0.05 * extent):
        log.warning("%s: camera positions are in millimetres; rescaled to metres", where)
        poses = frames.poses.copy()
        poses[:, :3, 3] /= 1000.0
        return replace(frames, poses=poses)
    med = np.median(centres, axis=0)
    raise InputError(
        where,
        f"the camera positions (median {np.round(med, 2).tolist()}) lie outside "
        f"the mesh's bounding box {np.round(lo, 2).tolist()}..{np.round(hi, 2).tolist()} "
        f"(margin {margin:.2f} m), also if read as millimetres: the poses do not "
        "belong to this mesh or use other units",
    )


def read_transform_file(path) -> np.ndarray:
    """A rigid 4x4 transform from a text or JSON file.

    Text: 16 numbers, row-major (one line, or 4 lines of 4). JSON: ``{"transform":
    [16 numbers row-major]}``, ``{"transform": [[4x4]]}``, or the bare list / nested list.

    Returns
    -------
    (4, 4) float64
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "transform file not found")
    text = path.read_text(errors="replace").strip()
    if path.suffix.lower() == ".json" or text[:1] in "[{":
        obj = _load_json(path)
        if isinstance(obj, dict):
            if "transform" not in obj:
                raise InputError(path, "the JSON object has no 'transform' key")
            obj = obj["transform"]
        values = _flat_numbers(obj)
        if values is None:
            raise InputError(path, "'transform' must be 16 numbers or a 4x4 nested list")
    else:
        try:
            values = np.array(text.replace(",", " ").split(), dtype=np.float64)
        except ValueError:
            raise InputError(path, "the transform file holds something other than numbers") from None
    if values.size != 16:
        raise InputError(path, f"the transform has {values.size} numbers, expected 16 (4x4 row-major)")
    T = values.reshape(4, 4)
    if not np.isfinite(T).all():
        raise InputError(path, "the transform holds NaN or infinite numbers")
    if not is_rigid(T):
        raise InputError(
            path,
            f"the transform is not rigid (error {rigidity_error(T):.3g}): "
            "expected a rotation plus translation, row-major",
        )
    return T


def read_frames_json(path) -> Frames:
    """Posed frames from a ``frames.json``.

    Format: ``{"intrinsics": {"fx", "fy", "cx", "cy", "width", "height"}, "frames":
    [{"pose": 16 floats row-major camera->world OpenCV, "color": path?, "depth": path?}]}``
    with optional top-level ``"depth_shift"`` (default 1000). Relative image paths
    resolve against the JSON file's folder.

    Returns
    -------
    Frames, poses (n, 4, 4) in the frame of the mesh they belong to
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "frames file not found")
    obj = _load_json(path)
    if not isinstance(obj, dict):
        raise InputError(path, "expected a JSON object with 'intrinsics' and 'frames'")
    for key in ("intrinsics", "frames"):
        if key not in obj:
            raise InputError(path, f"missing key '{key}'")
    intr = obj["intrinsics"]
    if not isinstance(intr, dict):
        raise InputError(path, "'intrinsics' must be an object")
    for key in ("fx", "fy", "cx", "cy", "width", "height"):
        if key not in intr:
            raise InputError(path, f"missing key 'intrinsics.{key}'")
        if not _is_number(intr[key]):
            raise InputError(path, f"'intrinsics.{key}' is not a number")
    intrinsics = Intrinsics(
        fx=float(intr["fx"]),
        fy=float(intr["fy"]),
        cx=float(intr["cx"]),
        cy=float(intr["cy"]),
        width=int(intr["width"]),
        height=int(intr["height"]),
    )
    if min(intrinsics.fx, intrinsics.fy, intrinsics.width, intrinsics.height) <= 0:
        raise InputError(path, "intrinsics fx, fy, width and height must be positive")
    frames = obj["frames"]
    if not isinstance(frames, list) or not frames:
        raise InputError(path, "'frames' must be a non-empty list")
    poses, images = [], {"color": [], "depth": []}
    for i, f in enumerate(frames):
        if not isinstance(f, dict) or "pose" not in f:
            raise InputError(path, f"missing key 'frames[{i}].pose'")
        values = _flat_numbers(f["pose"])
        if values is None or values.size != 16:
            raise InputError(path, f"'frames[{i}].pose' must be 16 numbers (row-major 4x4)")
        pose = values.reshape(4, 4)
        if not is_rigid(pose):
            raise InputError(path, f"'frames[{i}].pose' is not a rigid transform (error {rigidity_error(pose):.3g})")
        poses.append(pose)
        for kind in images:
            images[kind].append(f.get(kind))
    paths = {}
    for kind, given in images.items():
        if all(g is None for g in given):
            paths[kind] = None
            continue
        if any(g is None for g in given):
            raise InputError(path, f"frames[{given.index(None)}] has no '{kind}' while other frames do")
        resolved = [str(path.parent / g) if not os.path.isabs(g) else g for g in given]
        for r in resolved:
            if not os.path.isfile(r):
                raise InputError(r, f"missing: {kind} image listed in {path}")
        paths[kind] = resolved
    # The format has one set of intrinsics: colour and depth images must both match it.
    for kind in ("color", "depth"):
        if paths[kind] is not None:
            _check_image_size(paths[kind][0], intrinsics, paths[kind][0], source=path.name)
    shift = obj.get("depth_shift", 1000.0)
    if not _is_number(shift) or shift <= 0:
        raise InputError(path, "'depth_shift' must be a positive number")
    return Frames(
        intrinsics=intrinsics,
        poses=np.stack(poses),
        color_paths=paths["color"],
        depth_paths=paths["depth"],
        depth_shift=float(shift),
    )


def load_generic_pair(reference_path, rescan_path, transform_path=None, frames_path=None) -> ScanPair:
    """Two mesh files, an optional rescan->reference transform and optional rescan frames.

    Parameters
    ----------
    reference_path, rescan_path : str or os.PathLike, mesh files (PLY, OBJ, glTF)
    transform_path : optional, see :func:`read_transform_file` (identity when None)
    frames_path : optional ``frames.json`` of the rescan, poses in the rescan's own frame

    Returns
    -------
    ScanPair with the rescan (and its frames) mapped into the reference frame
    """
    reference = read_mesh(reference_path)
    rescan = read_mesh(rescan_path)
    T = np.eye(4) if transform_path is None else read_transform_file(transform_path)
    if frames_path is not None:
        _check_mesh_for_frames(rescan)
        rescan.frames = _check_pose_units(read_frames_json(frames_path), rescan, frames_path)
    return ScanPair(reference=reference, rescan=rescan.transformed(T), transform=T)


# --------------------------------------------------------------------------- helpers


def _load_json(path: Path):
    try:
        return json.loads(Path(path).read_text(errors="replace"))
    except json.JSONDecodeError as exc:
        raise InputError(path, f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}") from None


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x)


def _flat_numbers(obj) -> "np.ndarray | None":
    """A flat float64 array from a list of numbers or a nested list of numbers, or None."""
    if isinstance(obj, list) and obj and all(isinstance(r, list) for r in obj):
        if len({len(r) for r in obj}) != 1:
            return None
        obj = [x for r in obj for x in r]
    if not isinstance(obj, list) or not all(_is_number(x) for x in obj):
        return None
    return np.asarray(obj, dtype=np.float64)


# The readers' boundary (see io_guard): any input loads as a valid value or raises InputError.
from .io_guard import check_frames, check_index, check_pair, check_transform, guarded  # noqa: E402

read_3rscan_index = guarded(lambda v, root: check_index(v, Path(root) / "3RScan.json"))(read_3rscan_index)
list_rescans = guarded()(list_rescans)
find_rescan = guarded()(find_rescan)
load_frames = guarded(check_frames)(load_frames)
load_3rscan_pair = guarded(check_pair)(load_3rscan_pair)
read_transform_file = guarded(check_transform)(read_transform_file)
read_frames_json = guarded(check_frames)(read_frames_json)
load_generic_pair = guarded(check_pair)(load_generic_pair)
