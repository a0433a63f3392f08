"""Output folders: written into, atomically, and never a file of the user's (issues 13, 29)."""

import grp
import json
import os
import shutil
import signal
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from addon.core.errors import InputError
from addon.core.output_folder import (
    MANIFEST,
    STAGING_PREFIX,
    atomic_dir,
    check_detect_output,
    check_output_dir,
    folder_state,
    manifest_complete,
    read_manifest,
)
from fuzz_outputs import snapshot

ROOT = Path(__file__).resolve().parents[2]


def write_result(out, names=("changes.json", "report.png", "objects/1_added.glb"), **kw):
    with atomic_dir(out, **kw) as t:
        for n in names:
            (t / n).parent.mkdir(parents=True, exist_ok=True)
            (t / n).write_text(n)


def mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def tree(folder):
    return sorted(p.relative_to(folder).as_posix() for p in Path(folder).rglob("*"))


def test_new_folder_then_previous_result_replaced(tmp_path):
    out = tmp_path / "out"
    assert folder_state(out) == "missing"
    write_result(out)
    assert folder_state(out) == "ours" and manifest_complete(out)
    write_result(out, names=("changes.json", "objects/2_removed.glb"))
    assert tree(out) == [MANIFEST, "changes.json", "objects", "objects/2_removed.glb"]
    files, pending = read_manifest(out)
    assert sorted(files) == ["changes.json", "objects/", "objects/2_removed.glb"] and not pending
    assert files["changes.json"]["size"] == len("changes.json")
    assert len(files["changes.json"]["sha256"]) == 64 and files["objects/"] == {"kind": "detect"}
    # A result with no changed objects: its empty objects/ folder is the tool's too.
    with atomic_dir(out) as t:
        (t / "changes.json").write_text("{}")
        (t / "objects").mkdir()
    assert folder_state(out) == "ours" and tree(out) == [MANIFEST, "changes.json", "objects"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # nothing beside it


def test_users_file_survives_or_run_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="did not write"):
        write_result(out)
    assert os.listdir(out) == ["notes.txt"]
    # --force writes next to it and deletes nothing of the user's, on every rerun.
    write_result(out, force=True)
    write_result(out, names=("changes.json", "objects/7_moved.glb"), force=True)
    assert (out / "notes.txt").read_text() == "mine"
    assert tree(out) == [MANIFEST, "changes.json", "notes.txt", "objects", "objects/7_moved.glb"]
    assert folder_state(out) == "users"  # still refused without --force
    with pytest.raises(InputError):
        check_output_dir(out, "detect")


def test_a_users_changes_json_and_report_without_manifest_are_the_users(tmp_path):
    """Issue 29 item 2: a folder of the detect outputs' names but no manifest is not ours."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "changes.json").write_text("my notes")
    (out / "report.png").write_text("my picture")
    for force in (False, True):
        with pytest.raises(InputError):
            write_result(out, force=force)
    assert snapshot(out) == {"changes.json": b"my notes", "report.png": b"my picture"}
    with pytest.raises(InputError, match="not written by this tool"):
        check_detect_output(out, force=True)  # refused before any work, even with --force


def test_a_file_the_user_edited_is_no_longer_the_tools(tmp_path):
    out = tmp_path / "out"
    write_result(out)
    (out / "report.png").write_text("I drew on it")
    assert folder_state(out) == "users"
    with pytest.raises(InputError, match="not written by this tool"):
        write_result(out, force=True)
    assert (out / "report.png").read_text() == "I drew on it"
    write_result(out, names=("changes.json",), force=True)  # its stale objects go, report stays
    assert tree(out) == [MANIFEST, "changes.json", "report.png"]


@pytest.mark.parametrize(
    "name", ["../victim.txt", "/abs/victim.txt", "a/../../victim.txt", "./x", "", "a//b", "a\\..\\b"]
)
def test_hostile_manifest_is_refused_and_deletes_nothing(tmp_path, name):
    """Issue 29 item 1: the manifest is never trusted for paths."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "out"
    out.mkdir()
    name = name.replace("/abs/victim.txt", str(victim))
    (out / MANIFEST).write_text(
        json.dumps(
            {"tool": "scan-changes", "version": 2, "files": {name: {"kind": "detect", "size": 8, "sha256": "x"}}}
        )
    )
    for force in (False, True):
        with pytest.raises(InputError, match="not a plain name"):
            write_result(out, force=force)
    assert victim.read_text() == "precious"
    assert os.listdir(out) == [MANIFEST]


def test_old_manifest_without_hashes_proves_nothing(tmp_path):
    victim = tmp_path / "out" / "mine.txt"
    victim.parent.mkdir()
    victim.write_text("mine")
    (victim.parent / MANIFEST).write_text(json.dumps({"tool": "scan-changes", "files": {"mine.txt": "detect"}}))
    assert folder_state(victim.parent) == "users"
    write_result(victim.parent, force=True)
    assert victim.read_text() == "mine"


def test_existing_file_refused_even_with_force(tmp_path):
    out = tmp_path / "out"
    out.write_text("a file")
    for force in (False, True):
        with pytest.raises(InputError, match="not a folder"):
            write_result(out, force=force)
    assert out.read_text() == "a file"
    with pytest.raises(InputError, match="is a file, not a folder"):
        check_output_dir(out / "sub")  # issue 29 item 12: --out file.txt/sub, before any work


def test_other_kinds_of_the_tool_coexist(tmp_path):
    out = tmp_path / "out"
    write_result(out, kind="detect")
    write_result(out, names=("debug.json",), kind="debug")
    assert tree(out) == [MANIFEST, "changes.json", "debug.json", "objects", "objects/1_added.glb", "report.png"]
    write_result(out, names=("changes.json",), kind="detect")  # its own stale files only
    assert tree(out) == [MANIFEST, "changes.json", "debug.json"]


def test_folder_kept_symlink_mode_and_group(tmp_path):
    """Issue 29 item 4: the folder the user gave is written into, not replaced."""
    real = tmp_path / "real"
    real.mkdir()
    link = tmp_path / "link"
    link.symlink_to(real)
    write_result(link)
    assert link.is_symlink() and (real / "changes.json").exists()
    assert sorted(os.listdir(tmp_path)) == ["link", "real"]
    shared = tmp_path / "shared"
    shared.mkdir()
    gid = next((g.gr_gid for g in grp.getgrall() if g.gr_gid != os.getgid()), os.getgid())
    os.chown(shared, -1, gid)
    os.chmod(shared, 0o2775)
    write_result(shared)
    write_result(shared)
    assert mode(shared) == 0o2775 and os.stat(shared).st_gid == gid
    assert os.stat(shared / "changes.json").st_gid == gid  # setgid: files take the group


def test_current_folder_can_be_the_output(tmp_path, monkeypatch):
    """Issue 29 item 12: ``--out .`` in an empty folder."""
    monkeypatch.chdir(tmp_path)
    write_result(Path("."))
    assert tree(tmp_path) == [MANIFEST, "changes.json", "objects", "objects/1_added.glb", "report.png"]


def test_a_failed_write_leaves_the_previous_result(tmp_path):
    out = tmp_path / "out"
    write_result(out)
    before = snapshot(out)
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as t:
            (t / "changes.json").write_text("half")
            raise RuntimeError("the run broke")
    assert snapshot(out) == before
    new = tmp_path / "a" / "b"
    with pytest.raises(KeyboardInterrupt):
        with atomic_dir(new) as t:
            (t / "changes.json").write_text("half")
            raise KeyboardInterrupt
    assert not (tmp_path / "a").exists()  # the folders it made are gone again


def test_manifest_during_the_commit_knows_old_and_new_files(tmp_path, monkeypatch):
    """A crash between two renames leaves a folder the next run still knows as the tool's."""
    from addon.core import output_folder

    out = tmp_path / "out"
    write_result(out)
    real_replace = os.replace
    calls = []

    def crash_on_second(src, dst):
        calls.append(dst)
        if len(calls) == 3:  # the pending manifest, one file, then the crash
            raise SystemExit("power cut")
        real_replace(src, dst)

    monkeypatch.setattr(output_folder.os, "replace", crash_on_second)
    with pytest.raises(SystemExit):
        write_result(out, names=("changes.json", "report.png", "objects/2_moved.glb"))
    monkeypatch.setattr(output_folder.os, "replace", real_replace)
    assert not manifest_complete(out)
    assert folder_state(out) == "ours"  # old and new files both recognised
    write_result(out, names=("changes.json",))
    assert tree(out) == [MANIFEST, "changes.json"] and manifest_complete(out)


def test_sigint_during_the_commit_waits_for_it(tmp_path):
    """Ctrl-C while files move: the commit finishes first, then the interrupt is raised."""
    script = f"""
import os, signal, sys
sys.path.insert(0, {str(ROOT)!r})
from addon.core import output_folder
real = output_folder._commit
def slow(*a):
    os.kill(os.getpid(), signal.SIGINT)
    real(*a)
output_folder._commit = slow
try:
    with output_folder.atomic_dir({str(tmp_path / "out")!r}) as t:
        (t / "changes.json").write_text("new")
except KeyboardInterrupt:
    print("interrupted after commit")
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert "interrupted after commit" in done.stdout, done.stderr
    assert manifest_complete(tmp_path / "out")
    assert (tmp_path / "out" / "changes.json").read_text() == "new"


def test_modes_follow_the_umask(tmp_path):
    for umask in (0o022, 0o002, 0o077):
        old = os.umask(umask)
        try:
            out = tmp_path / f"out{umask}"
            write_result(out)
            forced = tmp_path / f"forced{umask}"
            forced.mkdir()
            (forced / "x").write_text("")
            write_result(forced, force=True)
        finally:
            os.umask(old)
        assert mode(out) == mode(out / "objects") == 0o777 & ~umask
        for p in ("changes.json", "report.png", "objects/1_added.glb", MANIFEST):
            assert mode(out / p) == 0o666 & ~umask, p
            assert mode(forced / p) == 0o666 & ~umask, p
        assert mode(forced / "objects") == 0o777 & ~umask


def test_staging_left_by_a_killed_run_is_not_a_users_file(tmp_path):
    out = tmp_path / "out"
    write_result(out)
    (out / f"{STAGING_PREFIX}999-abc").mkdir()
    assert folder_state(out) == "ours"


needs_root_mount = pytest.mark.skipif(
    os.geteuid() != 0 or shutil.which("mount") is None, reason="mounting a tmpfs needs root"
)


def _mount_tmpfs(where: Path, size: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True, text=True
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")


@needs_root_mount
def test_mount_point_and_full_disk(tmp_path):
    """Issue 29 items 6, 7: a mount point is written into; a full disk is one line, and the
    previous result stays whole."""
    mnt = tmp_path / "mnt"
    _mount_tmpfs(mnt, "1m")
    try:
        write_result(mnt)  # EBUSY before: the folder was renamed
        assert (mnt / "changes.json").exists()
        before = snapshot(mnt)
        with pytest.raises(InputError, match="No space left") as e:
            with atomic_dir(mnt) as t:
                (t / "changes.json").write_bytes(b"x" * (2 << 20))
        assert "\n" not in str(e.value) and snapshot(mnt) == before
        with pytest.raises(InputError, match="MiB free"):
            check_output_dir(mnt, need_bytes=8 << 20)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


@needs_root_mount
def test_read_only_folder_refused_before_any_work(tmp_path):
    """Issue 29 item 12: as root, permission bits do not stop a write, a read-only mount does."""
    mnt = tmp_path / "ro"
    _mount_tmpfs(mnt, "1m")
    try:
        subprocess.run(["mount", "-o", "remount,ro", str(mnt)], check=True)
        with pytest.raises(InputError, match="refuses new files"):
            check_output_dir(mnt / "out")
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_signal_handlers_are_restored(tmp_path):
    before = signal.getsignal(signal.SIGINT)
    write_result(tmp_path / "out")
    assert signal.getsignal(signal.SIGINT) is before
