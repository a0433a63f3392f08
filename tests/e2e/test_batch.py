"""Batches of pairs: a Dask cluster equals the serial run, killed workers, resume, faults."""

import dataclasses
import errno
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

from addon.core.errors import InputError
from addon.core.pipeline import DetectParams
from headless.batch import SUMMARY_NAME, output_problem, run_batch
from tests.core.fixtures_3rscan import make_tiny_3rscan

REPO = Path(__file__).resolve().parents[2]
PARAMS = DetectParams(renderer="embree", max_views=6, width=96, method="seeds")


def make_batch_root(root: Path) -> list:
    """The tiny 3RScan folder grown to four rescans of one reference; returns their ids.

    The fixture's rescan, a copy of it under another id, the same room captured with 4
    frames instead of 6, and the reference re-listed as a rescan of itself (nothing changed).
    """
    info = make_tiny_3rscan(root)
    four = make_tiny_3rscan(root.parent / f"{root.name}-4frames", n_frames=4)
    ref, res = info["reference_id"], info["rescan_id"]
    index = json.loads((root / "3RScan.json").read_text())
    scans = index[0]["scans"]
    base = scans[0]
    copies = {res[:-5] + "copy2": root / res, res[:-5] + "four3": four["root"] / res}
    for rid, src in copies.items():
        shutil.copytree(src, root / rid)
        scans.append({**base, "reference": rid})
    same = res[:-5] + "same4"
    shutil.copytree(root / ref, root / same)
    scans.append(
        {"reference": same, "transform": np.eye(4).reshape(-1).tolist(), "rigid": [], "removed": [], "nonrigid": []}
    )
    (root / "3RScan.json").write_text(json.dumps(index))
    return [res, *copies, same]


@pytest.fixture(scope="module")
def batch_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch") / "3rscan"
    return root, make_batch_root(root)


@pytest.fixture(scope="module")
def cluster():
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2,
            processes=True,
            threads_per_worker=1,
            host="127.0.0.1",
            dashboard_address=None,
            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
        ) as c,
        Client(c) as client,
    ):
        yield c, client


@pytest.fixture(scope="module")
def serial_run(batch_root, tmp_path_factory):
    root, ids = batch_root
    out = tmp_path_factory.mktemp("serial") / "out"
    lines = []
    summary = run_batch(root, ids, PARAMS, out, progress=lines.append)
    return out, summary, lines


def objects_of(folder: Path) -> list:
    return json.loads((folder / "changes.json").read_text())["objects"]


def hidden_entries(out: Path) -> list:
    return sorted(p.name for p in out.iterdir() if p.name.startswith("."))


def test_serial_run_writes_every_pair_and_summary(batch_root, serial_run):
    root, ids = batch_root
    out, summary, lines = serial_run
    assert summary.exit_code == 0
    saved = json.loads((out / SUMMARY_NAME).read_text())
    assert [p["rescan"] for p in saved["pairs"]] == ids
    assert {p["status"] for p in saved["pairs"]} == {"done"}
    assert saved["totals"]["done"] == 4 and saved["totals"]["failed"] == 0
    # The totals count what a user is shown: the listed objects.
    assert saved["totals"]["objects"] == sum(sum(o["listed"] for o in objects_of(out / i)) for i in ids)
    assert all(output_problem(out / i, i) is None for i in ids)
    # The moved, removed and added boxes of the changed room show up as objects; the
    # rescan that is the reference itself yields none.
    assert len(objects_of(out / ids[0])) >= 1 and objects_of(out / ids[3]) == []
    assert objects_of(out / ids[1]) == objects_of(out / ids[0])
    # One progress line per pair, counting up, with the time left until the last.
    per_pair = [line for line in lines if line.startswith("[")]
    assert [re.match(r"\[(\d)/4\]", line).group(1) for line in per_pair] == ["1", "2", "3", "4"]
    assert all("left, about" in line for line in per_pair[:3]) and "all pairs finished" in per_pair[3]
    assert sorted(os.listdir(out)) == sorted(ids + [SUMMARY_NAME])


def test_dask_cluster_equals_serial(batch_root, serial_run, cluster, tmp_path):
    root, ids = batch_root
    serial_out = serial_run[0]
    c, client = cluster
    summary = run_batch(root, ids, PARAMS, tmp_path / "out", scheduler=c.scheduler_address, progress=lambda line: None)
    assert summary.exit_code == 0 and summary.totals["done"] == 4
    for rid in ids:
        assert objects_of(tmp_path / "out" / rid) == objects_of(serial_out / rid), rid
    # The pairs ran in the cluster's worker processes, on both of them.
    workers = {r["worker"] for r in summary.pairs}
    assert len(workers) == 2 and all(not w.endswith(f":{os.getpid()}") for w in workers)
    assert hidden_entries(tmp_path / "out") == []


def test_killed_worker_pair_runs_again_elsewhere(batch_root, cluster, tmp_path):
    root, ids = batch_root
    c, client = cluster
    killed = {}

    def kill_a_busy_worker(line):
        if killed or not line.startswith("["):
            return
        busy = {w: keys for w, keys in client.processing().items() if keys}
        if not busy:
            return
        addr, keys = next(iter(busy.items()))
        killed["pid"] = client.run(os.getpid, workers=[addr])[addr]
        killed["pairs"] = [rid for rid in ids if any(rid in str(k) for k in keys)]
        psutil.Process(killed["pid"]).kill()  # SIGKILL: no cleanup of any kind

    out = tmp_path / "out"
    summary = run_batch(root, ids, PARAMS, out, scheduler=c.scheduler_address, progress=kill_a_busy_worker)
    assert killed.get("pairs"), "no worker was busy when the first pair finished"
    assert summary.exit_code == 0 and [r["status"] for r in summary.pairs] == ["done"] * 4
    by_id = {r["rescan"]: r for r in summary.pairs}
    for rid in killed["pairs"]:  # rerun by a live worker, not reported by the dead one
        assert not by_id[rid]["worker"].endswith(f":{killed['pid']}")
    # Exactly one complete folder per pair, nothing half-written left behind.
    assert sorted(os.listdir(out)) == sorted(ids + [SUMMARY_NAME])
    assert all(output_problem(out / i, i) is None for i in ids)
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the killed worker


def test_local_workers_and_a_bad_pair(batch_root, tmp_path):
    # With bpy imported here, spawned workers inherit Blender's script folders on sys.path
    # (whose "bpy" package shadows the wheel's): the Cycles pair proves they still load bpy.
    import bpy  # noqa: F401

    root, ids = batch_root
    lines = []
    params = dataclasses.replace(PARAMS, renderer="cycles")
    summary = run_batch(root, [ids[0], "not-a-rescan"], params, tmp_path / "out", workers=2, progress=lines.append)
    assert summary.exit_code == 2
    rec = {r["rescan"]: r for r in summary.pairs}
    assert rec[ids[0]]["status"] == "done" and not rec[ids[0]]["worker"].endswith(f":{os.getpid()}")
    bad = rec["not-a-rescan"]
    assert bad["status"] == "failed" and bad["error"] == "input"
    assert "3RScan.json" in bad["reason"] and "not listed" in bad["reason"]
    assert any("not-a-rescan: FAILED (input)" in line for line in lines)
    assert json.loads((tmp_path / "out" / SUMMARY_NAME).read_text())["totals"]["failed_input"] == 1


def test_internal_error_fails_one_pair_exit_1(batch_root, tmp_path, monkeypatch):
    import headless.run as run_mod

    root, ids = batch_root
    real = run_mod.detect_one

    def flaky(pair, params, out_dir, save_blend="", force=False, **kw):
        if pair.rescan.id == ids[1]:
            raise RuntimeError("solver exploded")
        return real(pair, params, out_dir, save_blend, force, **kw)

    monkeypatch.setattr(run_mod, "detect_one", flaky)
    summary = run_batch(root, ids[:2], PARAMS, tmp_path / "out", progress=lambda line: None)
    rec = {r["rescan"]: r for r in summary.pairs}
    assert summary.exit_code == 1
    assert rec[ids[0]]["status"] == "done"
    assert rec[ids[1]]["error"] == "internal" and rec[ids[1]]["reason"] == "RuntimeError: solver exploded"
    assert "flaky" in rec[ids[1]]["traceback"]
    assert not (tmp_path / "out" / ids[1]).exists()


def test_resume_skips_complete_pairs_and_reruns_corrupted(batch_root, serial_run, tmp_path):
    from addon.core.output_folder import MANIFEST, STAGING_PREFIX

    root, ids = batch_root
    out = tmp_path / "out"
    shutil.copytree(serial_run[0], out)
    a, b, c, d = ids
    (out / a / "report.png").unlink()  # incomplete
    (out / b / "changes.json").write_text('{"version": 1, "resc')  # not the file the tool wrote
    # A writer killed while it moved files in: its manifest says the commit did not finish.
    manifest = json.loads((out / c / MANIFEST).read_text())
    (out / c / MANIFEST).write_text(json.dumps({**manifest, "complete": False}))
    # A writer killed before its commit left its staging folder.
    (out / d / f"{STAGING_PREFIX}4242-zz").mkdir()
    (out / d / f"{STAGING_PREFIX}4242-zz" / "changes.json").write_text("{")
    assert output_problem(out / a, a) == "report.png is missing or empty"
    assert "unreadable" in output_problem(out / b, b)
    assert "did not finish" in output_problem(out / c, c)
    mtimes = {i: (out / i / "changes.json").stat().st_mtime_ns for i in (a, c, d)}
    time.sleep(0.05)
    lines = []
    # b's folder now holds a file that is not the tool's: the batch needs --force.
    with pytest.raises(InputError, match=b):
        run_batch(root, ids, PARAMS, out, resume=True, progress=lines.append)
    summary = run_batch(root, ids, PARAMS, out, resume=True, progress=lines.append, force=True)
    rec = {r["rescan"]: r for r in summary.pairs}
    assert {i: r["status"] for i, r in rec.items()} == {a: "done", b: "failed", c: "done", d: "skipped"}
    # b's changes.json is no longer the tool's: it is never overwritten.
    assert rec[b]["error"] == "input" and "not written by this tool" in rec[b]["reason"]
    assert (out / b / "changes.json").read_text() == '{"version": 1, "resc'
    assert f"{a}: run again: report.png is missing or empty" in lines
    assert any(line.startswith(f"{c}: run again: its last write did not finish") for line in lines)
    assert any(line.startswith("4 pairs: 1 complete already") for line in lines)
    assert (out / d / "changes.json").stat().st_mtime_ns == mtimes[d]  # untouched
    for i in (a, c):
        assert (out / i / "changes.json").stat().st_mtime_ns > mtimes[i]
    assert all(output_problem(out / i, i) is None for i in (a, c, d))
    assert objects_of(out / c) == objects_of(serial_run[0] / c)
    assert not list(out.rglob(f"{STAGING_PREFIX}*")) and hidden_entries(out) == []


def test_arguments_and_bad_batch_settings(batch_root, tmp_path):
    import argparse

    import dask

    from headless.batch import add_batch_arguments

    parser = argparse.ArgumentParser()
    add_batch_arguments(parser)
    a = parser.parse_args(["--workers", "3", "--resume"])
    assert (a.workers, a.scheduler, a.resume) == (3, None, True)
    assert parser.parse_args(["--scheduler", "tcp://h:8786"]).scheduler == "tcp://h:8786"
    root, ids = batch_root
    quiet = dict(progress=lambda line: None)
    with pytest.raises(InputError, match="--workers must be"):
        run_batch(root, ids, PARAMS, tmp_path / "o", workers=0, **quiet)
    with pytest.raises(InputError, match="not both"):
        run_batch(root, ids, PARAMS, tmp_path / "o", workers=2, scheduler="tcp://127.0.0.1:1", **quiet)
    with pytest.raises(InputError, match="cannot name an output folder"):
        run_batch(root, ["../escape"], PARAMS, tmp_path / "o", **quiet)
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        t0 = time.perf_counter()
        with pytest.raises(InputError, match="cannot reach the Dask scheduler") as e:
            run_batch(root, ids, PARAMS, tmp_path / "o", scheduler="tcp://127.0.0.1:9", **quiet)
    assert "\n" not in str(e.value) and time.perf_counter() - t0 < 15
    saved = json.loads((tmp_path / "o" / SUMMARY_NAME).read_text())
    assert saved["interrupted"] and {p["status"] for p in saved["pairs"]} == {"pending"}


def test_output_folder_that_cannot_be_written(batch_root, tmp_path):
    root, ids = batch_root
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(InputError) as e:  # fails for root too: a file cannot hold a folder
        run_batch(root, ids, PARAMS, blocker / "out", progress=lambda line: None)
    msg = str(e.value)
    assert "\n" not in msg and "is a file, not a folder" in msg and str(blocker) in msg
    if os.geteuid() != 0:  # permissions do not stop root
        ro = tmp_path / "read-only"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(InputError, match="Permission denied"):
                run_batch(root, ids, PARAMS, ro, progress=lambda line: None)
        finally:
            ro.chmod(0o700)


def test_full_disk_stops_the_batch_with_one_line(batch_root, tmp_path, monkeypatch):
    import addon.core.io_mesh as io_mesh

    root, ids = batch_root

    def full(path, *args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(io_mesh, "write_ply", full)
    out = tmp_path / "out"
    with pytest.raises(InputError) as e:
        run_batch(root, ids, PARAMS, out, progress=lambda line: None)
    msg = str(e.value)
    assert "\n" not in msg and "No space left on device" in msg and "batch stopped" in msg
    saved = json.loads((out / SUMMARY_NAME).read_text())
    assert saved["interrupted"] is True
    assert [p["status"] for p in saved["pairs"]] == ["failed", "pending", "pending", "pending"]
    assert saved["pairs"][0]["error"] == "output"
    assert os.listdir(out) == [SUMMARY_NAME]  # no temporary folder of the failed pair


SIGTERM_SCRIPT = """
import json, sys
sys.path.insert(0, {repo!r})
from addon.core.pipeline import DetectParams
from headless.batch import run_batch
try:
    run_batch({root!r}, {ids!r}, DetectParams(**{params!r}), {out!r}, workers=2)
except KeyboardInterrupt:
    sys.exit(130)
"""


def test_sigterm_leaves_no_partial_output_and_no_workers(batch_root, tmp_path):
    root, ids = batch_root
    out = tmp_path / "out"
    script = SIGTERM_SCRIPT.format(
        repo=str(REPO), root=str(root), ids=ids, out=str(out), params=dataclasses.asdict(PARAMS)
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=tmp_path
    )
    try:
        for line in proc.stdout:  # wait until a pair finished, so that others are running
            if line.startswith("[1/4]"):
                break
        workers = psutil.Process(proc.pid).children(recursive=True)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=60) == 130
    finally:
        if proc.poll() is None:
            proc.kill()
    gone, alive = psutil.wait_procs(workers, timeout=15)
    assert len(workers) >= 2 and alive == []  # the local workers were shut down
    saved = json.loads((out / SUMMARY_NAME).read_text())
    assert saved["interrupted"] is True
    status = [p["status"] for p in saved["pairs"]]
    assert "pending" in status and set(status) <= {"done", "pending"}
    assert hidden_entries(out) == []
    for p in saved["pairs"]:
        folder = out / p["rescan"]
        # Done pairs are complete; a pending pair left nothing, or (when its worker finished
        # the atomic write before it was stopped) a complete folder that --resume will skip.
        assert folder.exists() or p["status"] == "pending"
        assert not folder.exists() or output_problem(folder, p["rescan"]) is None
