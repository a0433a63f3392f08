"""Output folders hold only what the tool writes; modes follow the umask (issue 13)."""
import json
import os
import stat

import pytest

from addon.core.errors import InputError
from addon.core.outputs import MANIFEST, atomic_dir, check_output_dir, folder_state


def write_result(out, names=("changes.json", "report.png", "objects/1_added.glb"), **kw):
    with atomic_dir(out, **kw) as t:
        for n in names:
            (t / n).parent.mkdir(parents=True, exist_ok=True)
            (t / n).write_text(n)


def mode(p):
    return stat.S_IMODE(os.stat(p).st_mode)


def test_new_folder_then_previous_result_replaced(tmp_path):
    out = tmp_path / "out"
    assert folder_state(out, "detect") == "missing"
    write_result(out)
    assert folder_state(out, "detect") == "previous"
    write_result(out, names=("changes.json", "objects/2_removed.glb"))
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == [
        MANIFEST, "changes.json", "objects", "objects/2_removed.glb"]
    assert json.loads((out / MANIFEST).read_text())["files"] == {
        "changes.json": "detect", "objects/": "detect", "objects/2_removed.glb": "detect"}
    # An empty folder the tool wrote (no changed objects) is its own too.
    write_result(out, names=("changes.json",))
    with atomic_dir(out) as t:
        (t / "objects").mkdir()
    assert folder_state(out, "detect") == "previous" and (out / "objects").is_dir()
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_users_file_survives_or_run_refused(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="did not write"):
        write_result(out)
    assert sorted(os.listdir(out)) == ["notes.txt"]
    # --force writes next to it and deletes nothing of the user's, on every rerun.
    write_result(out, force=True)
    write_result(out, names=("changes.json", "objects/7_moved.glb"), force=True)
    assert (out / "notes.txt").read_text() == "mine"
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == [
        MANIFEST, "changes.json", "notes.txt", "objects", "objects/7_moved.glb"]
    assert folder_state(out, "detect") == "foreign"   # still refused without --force
    with pytest.raises(InputError):
        check_output_dir(out, "detect")


def test_force_never_overwrites_a_users_file_of_an_output_name(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "changes.json").write_text("my own notes")
    (out / "todo.txt").write_text("x")
    with pytest.raises(InputError, match="not written by this tool"):
        write_result(out, force=True)
    assert (out / "changes.json").read_text() == "my own notes"
    assert sorted(os.listdir(out)) == ["changes.json", "todo.txt"]


def test_existing_file_refused_even_with_force(tmp_path):
    out = tmp_path / "out"
    out.write_text("a file")
    for force in (False, True):
        with pytest.raises(InputError, match="not a folder"):
            write_result(out, force=force)
    assert out.read_text() == "a file"


def test_empty_folder_and_legacy_result_accepted(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    write_result(empty)
    assert (empty / "changes.json").exists()
    legacy = tmp_path / "legacy"   # a detect folder written before manifests
    (legacy / "objects").mkdir(parents=True)
    for n in ("changes.json", "report.png", "reference_labels.ply", "objects/3_moved.glb"):
        (legacy / n).write_text("old")
    assert folder_state(legacy, "detect") == "previous"
    assert folder_state(legacy, "render") == "foreign"
    (legacy / "objects" / "notes.txt").write_text("mine")
    assert folder_state(legacy, "detect") == "foreign"


def test_other_kind_of_result_is_not_replaced(tmp_path):
    out = tmp_path / "out"
    write_result(out, kind="detect")
    with pytest.raises(InputError):
        write_result(out, names=("1_added.glb",), kind="export")
    write_result(out, names=("1_added.glb",), kind="export", force=True)
    assert (out / "changes.json").exists() and (out / "1_added.glb").exists()
    # The export's rerun replaces only its own files.
    write_result(out, names=("2_added.glb",), kind="export", force=True)
    assert sorted(os.listdir(out)) == [MANIFEST, "2_added.glb", "changes.json", "objects", "report.png"]


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_modes_follow_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        out = tmp_path / "out"
        write_result(out)
        forced = tmp_path / "forced"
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
