"""The add-on's glTF export writes into the chosen folder like Blender's glTF exporter
(issue 26): each file atomically, no manifest, a taken name refused unless "Replace
existing files", nothing else in the folder touched."""

import os
import stat

import pytest

# First: it points Blender at a throw-away user folder before bpy is imported.
from tests.blender.test_scene_results import pair  # noqa: F401  (the fixture)

# isort: split
from addon.blender import export, scene_results
from addon.core import gltf
from addon.core.errors import InputError
from addon.core.gltf import read_glb

NAMES = ["1_removed.glb", "2_moved.glb", "3_moved.glb", "4_added.glb"]


def _users_folder(tmp_path):
    folder = tmp_path / "exports"
    (folder / "textures").mkdir(parents=True)
    (folder / "notes.txt").write_text("mine")
    (folder / "9_added.glb").write_bytes(b"an older export of mine")
    (folder / "textures" / "wood.png").write_bytes(b"png")
    return folder


def _tree(folder):
    return {str(p.relative_to(folder)): (p.read_bytes() if p.is_file() else None) for p in sorted(folder.rglob("*"))}


def test_export_writes_next_to_the_users_files(pair, tmp_path):  # noqa: F811
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    folder = _users_folder(tmp_path)
    before = _tree(folder)
    paths = export.export_changes(scene_results.change_objects(), folder)
    assert [p.name for p in paths] == NAMES
    after = _tree(folder)
    # The four GLBs were added; everything else is byte for byte as it was; no manifest
    # and no temporary file.
    assert sorted(set(after) - set(before)) == NAMES
    assert {k: after[k] for k in before} == before
    for path in paths:
        (node,) = read_glb(path)
        assert path.name.startswith(f"{node['extras']['change_id']}_")
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~_umask()

    (combined,) = export.export_changes(scene_results.change_objects(), folder, combined=True)
    assert combined.name == "changes.glb" and len(read_glb(combined)) == 4
    assert sorted(set(_tree(folder)) - set(after)) == ["changes.glb"]  # the others stay


def test_a_taken_name_is_refused_unless_replace(pair, tmp_path):  # noqa: F811
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    objs = scene_results.change_objects()
    folder = _users_folder(tmp_path)
    (folder / "2_moved.glb").write_bytes(b"someone's file")
    before = _tree(folder)
    with pytest.raises(InputError) as err:
        export.export_changes(objs, folder)
    msg = str(err.value)
    assert str(folder / "2_moved.glb") in msg and "Replace existing files" in msg
    assert "--" not in msg  # a Blender user is not told about command-line flags
    assert _tree(folder) == before  # refused before anything was written

    paths = export.export_changes(objs, folder, replace=True)
    after = _tree(folder)
    assert sorted(set(after) - set(before)) == ["1_removed.glb", "3_moved.glb", "4_added.glb"]
    (node,) = read_glb(folder / "2_moved.glb")  # replaced by the export
    assert node["extras"]["change_id"] == 2
    assert {k: after[k] for k in before if k != "2_moved.glb"} == {
        k: v for k, v in before.items() if k != "2_moved.glb"
    }
    assert [p.name for p in paths] == NAMES

    # A folder where a file should go is never replaced.
    (folder / "changes.glb").mkdir()
    with pytest.raises(InputError, match="changes.glb: is a folder"):
        export.export_changes(objs, folder, combined=True, replace=True)


def test_each_file_is_written_atomically(pair, tmp_path, monkeypatch):  # noqa: F811
    """A failure while writing the third file: the two before it are complete, the third
    keeps its old content, and no temporary file is left."""
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    objs = scene_results.change_objects()
    folder = tmp_path / "out"
    folder.mkdir()
    (folder / "3_moved.glb").write_bytes(b"old")
    real, calls = gltf.glb_bytes, []

    def failing(objects):
        calls.append(objects[0].name)
        if len(calls) == 3:
            raise OSError(28, "No space left on device")
        return real(objects)

    monkeypatch.setattr(gltf, "glb_bytes", failing)
    with pytest.raises(
        InputError,
        match="3_moved.glb: cannot be written .No space left on device.; 2 of 4 files were written before it",
    ):
        export.export_changes(objs, folder, replace=True)
    assert sorted(os.listdir(folder)) == ["1_removed.glb", "2_moved.glb", "3_moved.glb"]
    assert (folder / "3_moved.glb").read_bytes() == b"old"
    assert read_glb(folder / "2_moved.glb")[0]["extras"]["change_id"] == 2


def test_missing_folder_is_made_and_a_file_is_refused(pair, tmp_path):  # noqa: F811
    scene_results.apply_result(pair["result"], pair["ref"], pair["res"])
    objs = scene_results.change_objects()
    paths = export.export_changes(objs, tmp_path / "new" / "deeper")
    assert sorted(os.listdir(tmp_path / "new" / "deeper")) == NAMES and len(paths) == 4
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        export.export_changes(objs, a_file, replace=True)
    assert a_file.read_text() == "x"


def _umask():
    m = os.umask(0o022)
    os.umask(m)
    return m
