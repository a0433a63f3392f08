"""Issue 29, "Never lose a file, round two": the command line as a careful and a hostile
user drive it. Every refused run exits 2 with one line, before any work, and leaves every
file of the user's byte-identical."""

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from addon.core.io_mesh import write_ply
from addon.core.output_folder import MANIFEST
from fuzz_outputs import snapshot
from tests.core.fixtures_3rscan import make_tiny_3rscan

ROOT = Path(__file__).resolve().parents[2]
RUN = [sys.executable, str(ROOT / "headless" / "run.py")]
#: A small render; FAST adds the quickest method.
SMALL = ["--renderer", "embree", "--max-views", "4", "--width", "64"]
FAST = [*SMALL, "--method", "seeds"]


def run_cli(*args, cwd=None, timeout=600):
    return subprocess.run(RUN + [str(a) for a in args], capture_output=True, text=True, cwd=cwd, timeout=timeout)


def refused(r, needle):
    """rc 2, one line on stderr holding ``needle``, no traceback, no stage was run."""
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert len(lines) == 1 and needle in lines[0], r.stderr
    assert "Traceback" not in r.stderr and "render" not in r.stdout, r.stdout


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    info = make_tiny_3rscan(tmp_path_factory.mktemp("t") / "3rscan")
    return info["root"], info["rescan_id"]


def detect(tiny, *args, **kw):
    root, rid = tiny
    return run_cli("detect", "--3rscan", root, "--rescan", rid, *FAST, *args, **kw)


def test_users_changes_json_and_report_are_never_deleted(tiny, tmp_path):
    """Item 2: a folder holding only the user's changes.json and report.png."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "changes.json").write_text("my notes")
    (mine / "report.png").write_bytes(b"my picture")
    before = snapshot(mine)
    refused(detect(tiny, "--out", mine), "did not write")
    refused(detect(tiny, "--out", mine, "--force"), "not written by this tool")
    assert snapshot(mine) == before


def test_hostile_manifest_deletes_nothing_outside(tiny, tmp_path):
    """Item 1: ``../victim.txt`` and an absolute path in the manifest."""
    victim, abs_victim = tmp_path / "victim.txt", tmp_path / "abs" / "victim.txt"
    abs_victim.parent.mkdir()
    victim.write_text("one")
    abs_victim.write_text("two")
    out = tmp_path / "out"
    out.mkdir()
    (out / MANIFEST).write_text(
        json.dumps(
            {
                "tool": "scan-changes",
                "version": 2,
                "files": {"../victim.txt": {"kind": "detect"}, str(abs_victim): {"kind": "detect"}},
            }
        )
    )
    refused(detect(tiny, "--out", out, "--force"), "not a plain name")
    assert victim.read_text() == "one" and abs_victim.read_text() == "two"


def test_debug_and_save_blend_never_overwrite_a_users_file(tiny, tmp_path):
    """Items 3 and 8: --debug DIR and --save-blend FILE follow --out's rules."""
    why = tmp_path / "why"
    why.mkdir()
    (why / "debug.json").write_text("mine")
    blend = tmp_path / "scene.blend"
    blend.write_bytes(b"my blend")
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    before = snapshot(tmp_path)
    refused(detect(tiny, "--out", tmp_path / "o1", "--debug", why, "--force"), "debug.json")
    refused(detect(tiny, "--out", tmp_path / "o2", "--save-blend", blend, "--force"), "scene.blend")
    refused(detect(tiny, "--out", tmp_path / "o3", "--debug", a_file), "not a folder")
    assert snapshot(tmp_path) == before  # nothing written, no output folder made


def test_debug_and_blend_rerun_replace_their_own_files(tiny, tmp_path):
    out, why, blend = tmp_path / "out", tmp_path / "why", tmp_path / "b" / "r.blend"
    for _ in range(2):
        r = detect(tiny, "--out", out, "--debug", why, "--save-blend", blend)
        assert r.returncode == 0, r.stderr
    assert json.loads((why / "debug.json").read_text())["regions"] is not None
    assert blend.stat().st_size > 10_000
    assert sorted(os.listdir(blend.parent)) == [MANIFEST, "r.blend"]
    assert sorted(os.listdir(why)) == [MANIFEST, "debug.json"]


def test_out_is_written_into_not_replaced(tiny, tmp_path):
    """Items 4 and 12: a symlinked folder stays a link; ``--out .`` in an empty folder."""
    real = tmp_path / "real"
    real.mkdir()
    os.chmod(real, 0o2775)
    (tmp_path / "link").symlink_to(real)
    r = detect(tiny, "--out", tmp_path / "link")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "link").is_symlink() and (real / "changes.json").is_file()
    assert os.stat(real).st_mode & 0o7777 == 0o2775
    assert sorted(os.listdir(tmp_path)) == ["link", "real"]  # no .elink.old-PID beside it
    here = tmp_path / "here"
    here.mkdir()
    r = detect(tiny, "--out", ".", cwd=here)
    assert r.returncode == 0, r.stderr
    assert (here / "changes.json").is_file()


def test_output_paths_refused_before_any_work(tiny, tmp_path):
    """Item 12: ``--out file.txt/sub`` and a --force name collision are refused at once."""
    f = tmp_path / "file.txt"
    f.write_text("x")
    refused(detect(tiny, "--out", f / "sub"), "is a file, not a folder")
    out = tmp_path / "out"
    (out / "objects").mkdir(parents=True)
    (out / "objects" / "3_added.glb").write_bytes(b"my own glb")
    (out / "reference_labels.ply").write_text("my ply")
    before = snapshot(out)
    refused(detect(tiny, "--out", out, "--force"), "not written by this tool")
    assert snapshot(out) == before
    assert f.read_text() == "x"


def test_width_and_views_bounded_by_memory(tiny, tmp_path):
    """Item 9: --width 100000 was a 55.9 GiB allocation traceback at render."""
    refused(detect(tiny, "--out", tmp_path / "o", "--width", "100000"), "--width")
    r = run_cli(
        "detect",
        "--3rscan",
        tiny[0],
        "--rescan",
        tiny[1],
        "--renderer",
        "embree",
        "--width",
        "8000",
        "--max-views",
        "2000",
        "--out",
        tmp_path / "o",
    )
    refused(r, "GiB")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("value, needle", [(1.5, "neither 0-1 nor"), (-0.2, "negative"), (300.0, "neither 0-1 nor")])
def test_colours_out_of_range_are_refused_not_clipped(tmp_path, value, needle):
    """Item 10: float colours above 1 were clipped to white, rc 0."""
    from scenes import changing_room

    room = changing_room()
    ref, res = room["reference"], room["rescan"]
    colors = ref.colors.astype(np.float64).copy()
    colors[0] = value
    ply = tmp_path / "ref.ply"
    write_ply(
        ply,
        ref.vertices,
        ref.faces,
        None,
        vertex_properties={
            "red": colors[:, 0].astype(np.float32),
            "green": colors[:, 1].astype(np.float32),
            "blue": colors[:, 2].astype(np.float32),
        },
    )
    write_ply(tmp_path / "res.ply", res.vertices, res.faces, res.colors)
    r = run_cli("detect", "--reference", ply, "--rescan-mesh", tmp_path / "res.ply", "--out", tmp_path / "out", *FAST)
    refused(r, needle)
    assert "ref.ply" in r.stderr


def test_whole_number_float_colours_read_as_0_255(tmp_path):
    from addon.core.io_mesh import read_mesh

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    write_ply(
        tmp_path / "m.ply",
        v,
        np.array([[0, 1, 2]]),
        None,
        vertex_properties={
            "red": np.array([255, 0, 51], np.float32),
            "green": np.zeros(3, np.float32),
            "blue": np.zeros(3, np.float32),
        },
    )
    assert np.allclose(read_mesh(tmp_path / "m.ply").colors[:, 0], [1.0, 0.0, 0.2])


def _index_with(root: Path, tmp_path: Path, edit) -> Path:
    """A copy of the tiny 3RScan folder whose 3RScan.json ``edit`` changed."""
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    index = json.loads((copy / "3RScan.json").read_text())
    edit(index)
    (copy / "3RScan.json").write_text(json.dumps(index))
    return copy


def test_messages_name_the_real_problem(tiny, tmp_path):
    """Item 13."""
    root, rid = tiny
    # A NaN transform said "not rigid (error 2.22e-16)".
    (tmp_path / "T.txt").write_text("nan 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    write_ply(tmp_path / "a.ply", v, np.array([[0, 1, 2], [0, 1, 3]]))
    refused(
        run_cli(
            "detect",
            "--reference",
            tmp_path / "a.ply",
            "--rescan-mesh",
            tmp_path / "a.ply",
            "--transform",
            tmp_path / "T.txt",
            "--out",
            tmp_path / "o",
        ),
        "NaN",
    )
    # A 2-vertex mesh with --frames blamed frames.json.
    write_ply(tmp_path / "two.ply", v[:2], None)
    frames = {
        "intrinsics": {"fx": 40, "fy": 40, "cx": 32, "cy": 24, "width": 64, "height": 48},
        "frames": [{"pose": np.eye(4).reshape(-1).tolist()}],
    }
    (tmp_path / "frames.json").write_text(json.dumps(frames))
    r = run_cli(
        "detect",
        "--reference",
        tmp_path / "a.ply",
        "--rescan-mesh",
        tmp_path / "two.ply",
        "--frames",
        tmp_path / "frames.json",
        "--out",
        tmp_path / "o",
    )
    refused(r, "two.ply")
    assert "frames.json" not in r.stderr
    # A rescan listed twice was dropped silently.
    twice = _index_with(root, tmp_path / "a", lambda ix: ix[0]["scans"].append(dict(ix[0]["scans"][0])))
    refused(run_cli("detect", "--3rscan", twice, "--all", "--out", tmp_path / "o"), "listed twice")
    # A scan folder "../outside" was read from outside the root.
    outside = _index_with(root, tmp_path / "b", lambda ix: ix[0]["scans"][0].update(reference="../outside"))
    for args in (["--rescan", "../outside"], ["--all"]):
        r = run_cli("detect", "--3rscan", outside, *args, "--out", tmp_path / "o")
        refused(r, "not a plain folder name")
        assert "3RScan.json" in r.stderr
    # --workers 0 without --all was ignored.
    refused(detect(tiny, "--workers", "0", "--out", tmp_path / "o"), "--workers")
    # --max-vertices 100 advised "ratio 0.00" (on a mesh over 20,000 vertices).
    r = detect(tiny, "--max-vertices", "10", "--out", tmp_path / "o")
    refused(r, "raise --max-vertices")
    assert "ratio 0.00" not in r.stderr
    assert not (tmp_path / "o").exists()


def test_resume_redoes_pairs_made_otherwise(tiny, tmp_path):
    """Item 11: --resume skipped pairs computed with other parameters."""
    root, rid = tiny
    out = tmp_path / "batch"
    base = [
        "detect",
        "--3rscan",
        root,
        "--all",
        "--out",
        out,
        *SMALL,
    ]
    r = run_cli(*base, "--method", "seeds", "--resume")
    assert r.returncode == 0, r.stderr
    first = json.loads((out / rid / "changes.json").read_text())
    r = run_cli(*base, "--method", "seeds", "--resume")
    assert r.returncode == 0 and "1 complete already (skipped)" in r.stdout, r.stdout
    r = run_cli(*base, "--method", "c2c", "--no-pair-moves", "--resume")
    assert r.returncode == 0 and "run again: it was made with other parameters" in r.stdout, r.stdout
    again = json.loads((out / rid / "changes.json").read_text())
    assert first["params"]["method"] == "seeds" and again["params"]["method"] == "c2c"
    summary = json.loads((out / "batch_summary.json").read_text())
    assert summary["params"]["method"] == "c2c" and summary["pairs"][0]["status"] == "done"
    # Changed input files: the reference mesh gains a comment line.
    mesh = next(p for p in root.glob("*/mesh.refined.v2.obj") if p.parent.name != rid)
    saved = mesh.read_bytes()
    try:
        mesh.write_bytes(b"# touched\n" + saved)
        r = run_cli(*base, "--method", "c2c", "--no-pair-moves", "--resume")
        assert "run again: it was made from other input files" in r.stdout, r.stdout
    finally:
        mesh.write_bytes(saved)


def test_workers_bounded_and_sigint_stops_a_cluster_run(tiny, tmp_path):
    """Item 5: --workers 64 made 69 processes that paused at 95 % memory; SIGINT did not
    stop them in 40 s."""
    import signal

    root = _index_with(
        tiny[0],
        tmp_path,
        lambda ix: ix[0]["scans"].extend(dict(ix[0]["scans"][0], reference=f"{tiny[1]}-{i}") for i in range(4)),
    )
    for i in range(4):
        shutil.copytree(root / tiny[1], root / f"{tiny[1]}-{i}")
    log = tmp_path / "stderr.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            RUN
            + [
                "detect",
                "--3rscan",
                str(root),
                "--all",
                "--workers",
                "64",
                "--out",
                str(tmp_path / "out"),
                *SMALL,
            ],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            start_new_session=True,
        )
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if "to run in" in line:
                break
        assert any("--workers 64 lowered to" in line for line in lines), lines
        time.sleep(4)  # the cluster starting or its first pairs
        t0 = time.perf_counter()
        os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole process group
        rc = proc.wait(timeout=60)
        took = time.perf_counter() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    err = log.read_text()
    assert rc == 130 and took < 15, (rc, took, err[-3000:])
    assert err.count("Traceback") == 0, err[-3000:]
