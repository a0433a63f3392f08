"""The add-on's glTF export follows the output-folder rules of the CLI (issue 13)."""
import os
import stat

import pytest

# First: it points Blender at a throw-away user folder before bpy is imported.
from tests.blender.test_results import pair  # noqa: F401  (the fixture)
from addon.blender import export, results  # noqa: E402
from addon.core.errors import InputError  # noqa: E402


def test_export_keeps_the_users_files(pair, tmp_path):  # noqa: F811
    results.apply_result(pair["result"], pair["ref"], pair["res"])
    objs = results.change_objects()
    folder = tmp_path / "exports"
    folder.mkdir()
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(InputError, match="did not write"):
        export.export_changes(objs, folder)
    assert os.listdir(folder) == ["notes.txt"]
    paths = export.export_changes(objs, folder, force=True)
    assert (folder / "notes.txt").read_text() == "mine" and all(p.is_file() for p in paths)

    # A previous export is replaced whole: the combined file instead of one per object.
    fresh = tmp_path / "fresh"
    export.export_changes(objs, fresh)
    (path,) = export.export_changes(objs, fresh, combined=True)
    assert sorted(p.name for p in fresh.iterdir()) == [".scan-changes.json", "changes.glb"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~_umask()
    assert stat.S_IMODE(fresh.stat().st_mode) == 0o777 & ~_umask()

    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        export.export_changes(objs, a_file, force=True)


def _umask():
    m = os.umask(0o022)
    os.umask(m)
    return m
