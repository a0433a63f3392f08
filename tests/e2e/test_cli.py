"""The detect CLI: outputs on disk, exit codes, one-line errors, atomic writes."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from addon.core.io_mesh import read_ply_properties, write_ply
from scenes import changing_room

ROOT = Path(__file__).resolve().parents[2]
RUN = [sys.executable, str(ROOT / "headless" / "run.py")]


def run_cli(*args, cwd=None):
    return subprocess.run(RUN + list(args), capture_output=True, text=True, cwd=cwd, timeout=600)


@pytest.fixture(scope="module")
def generic_pair(tmp_path_factory):
    """The changing room written as two PLYs, a frames.json and a transform file."""
    d = tmp_path_factory.mktemp("pair")
    room = changing_room()
    ref, res = room["reference"], room["rescan"]
    # Store the rescan in its own frame, as scanners do, with the true transform beside it.
    a = np.radians(20)
    T = np.array(
        [[np.cos(a), -np.sin(a), 0, 0.3], [np.sin(a), np.cos(a), 0, -0.2], [0, 0, 1, 0.05], [0, 0, 0, 1]]
    )  # rescan -> reference
    Tinv = np.linalg.inv(T)
    own = res.transformed(Tinv)
    write_ply(d / "ref.ply", ref.vertices, ref.faces, ref.colors)
    write_ply(d / "rescan.ply", own.vertices, own.faces, own.colors)
    np.savetxt(d / "T.txt", T)
    intr = own.frames.intrinsics
    frames = {
        "intrinsics": dataclasses.asdict(intr),
        "frames": [{"pose": p.reshape(-1).tolist()} for p in own.frames.poses],
    }
    (d / "frames.json").write_text(json.dumps(frames))
    return d, room, own


def pair_flags(d, transform=True, frames=False):
    """The :func:`generic_pair` flags: both meshes, the rescan's transform, its frames."""
    flags = ["--reference", str(d / "ref.ply"), "--rescan-mesh", str(d / "rescan.ply")]
    if transform:
        flags += ["--transform", str(d / "T.txt")]
    if frames:
        flags += ["--frames", str(d / "frames.json")]
    return flags


def test_detect_writes_every_output(generic_pair, tmp_path):
    d, room, own = generic_pair
    out = tmp_path / "out"
    r = run_cli(
        "detect",
        *pair_flags(d, frames=True),
        "--renderer",
        "embree",
        "--out",
        str(out),
        "--debug",
        str(tmp_path / "why"),
    )
    assert r.returncode == 0, r.stderr
    changes = json.loads((out / "changes.json").read_text())
    why = json.loads((tmp_path / "why" / "debug.json").read_text())
    flagged = [x for x in why["regions"] if x["kind"] == "changed"]
    assert sorted(x["id"] for x in flagged) == sorted(o["id"] for o in changes["objects"])
    # Each flagged object says why: its component's seed share, or its own kept seeds.
    assert all(x["changed_supervoxels_by_share"] + x["changed_supervoxels_kept_seeds"] > 0 for x in flagged)
    assert changes["version"] == 1 and changes["objects"]
    types = {o["type"] for o in changes["objects"]}
    assert types <= {"added", "removed", "moved"}
    glbs = sorted(p.name for p in (out / "objects").iterdir())
    # One GLB per listed object; unlisted ones stay in changes.json only.
    assert glbs == sorted(f"{o['id']}_{o['type']}.glb" for o in changes["objects"] if o["listed"])
    assert (out / "report.png").stat().st_size > 10_000
    # The labelled rescan overlays the user's own rescan file: same vertices, same order.
    props = read_ply_properties(out / "rescan_labels.ply")
    xyz = np.stack([props["x"], props["y"], props["z"]], 1)
    assert np.abs(xyz - own.vertices).max() < 1e-4
    on_rescan = [o for o in changes["objects"] if o["scan"] == "rescan"]
    for o in on_rescan:
        assert np.all(props["change_id"][o["vertex_indices"]] == o["id"])
    assert not list(tmp_path.glob(".out.tmp-*"))  # no temp folder left behind


@pytest.mark.parametrize(
    "args, needle",
    [
        (["detect", "--out", "x"], "name a scan pair"),
        (["detect", "--reference", "missing.ply", "--rescan-mesh", "missing2.ply", "--out", "x"], "missing.ply"),
        (["detect", "--3rscan", "nowhere", "--rescan", "abc", "--out", "x"], "nowhere"),
        (["detect", "--method", "magic", "--out", "x"], "method"),
        (["detect", "--lam", "-1", "--reference", "a", "--rescan-mesh", "b", "--out", "x"], "lam"),
    ],
)
def test_bad_input_exit_2_one_line(args, needle, tmp_path):
    r = run_cli(*args, cwd=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr


def test_interrupted_write_keeps_previous_results(tmp_path):
    from addon.core.output_folder import atomic_dir

    out = tmp_path / "res"
    with atomic_dir(out) as t:
        (t / "changes.json").write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(out) as t:
            (t / "changes.json").write_text("new, half written")
            raise KeyboardInterrupt
    assert (out / "changes.json").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["res"]
