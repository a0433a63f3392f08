"""The extension package: built by headless/build_extension.py, validated by Blender's own
extension tool, installed with ``extensions.package_install_files`` in background mode,
enabled, and its operators run.

The install test builds with ``--no-wheels`` (this venv already has the packages) so it
needs no downloads; the wheel bundling is checked with placeholder wheel files (the tool
only reads their names), split per platform as ``make extension`` does.
"""
import json
import os
import subprocess
import sys
import textwrap
import tomllib
import zipfile
from pathlib import Path

import pytest

from headless import build_extension as B

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run([sys.executable, str(ROOT / "headless" / "build_extension.py"),
                           "--no-wheels", "--output-dir", str(out)], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    zips = sorted(out.glob("*.zip"))
    assert [z.name for z in zips] == ["scan_changes-0.1.0.zip"]
    return zips[0]


def test_manifest_fields():
    m = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert (m["id"], m["type"], m["blender_version_min"]) == ("scan_changes", "add-on", "4.2.0")
    assert m["license"] == ["SPDX:GPL-3.0-or-later"] and m["schema_version"] == "1.0.0"
    assert "files" in m["permissions"] and "wheels" not in m  # committed manifest stays clean
    assert "GNU GENERAL PUBLIC LICENSE" in (ROOT / "LICENSE").read_text()[:200]


def test_zip_holds_exactly_the_package(built):
    names = set(zipfile.ZipFile(built).namelist())
    expected = {"blender_manifest.toml", "__init__.py", "LICENSE", "README.md"}
    expected |= {p.relative_to(ROOT).as_posix() for p in (ROOT / "addon").rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts and not p.name.endswith(".pyc")}
    assert names == expected
    assert not any(n.startswith(("tests/", "headless/", "assets/", "wheels/")) for n in names)
    # Benchmark-only code (generator, evaluator, tuning, fuzzing) never ships.
    assert not [n for n in names if any(w in n for w in ("synth", "rooms", "evaluat", "fuzz",
                                                         "tune", "benchmark"))]
    B.run_tool("validate", built)  # raises BuildError when Blender's tool rejects it


def test_repo_manifest_alone_packs_the_same_files(built, tmp_path):
    """`blender --command extension build` straight from the repo gives the same content."""
    B.run_tool("build", "--source-dir", ROOT, "--output-dir", tmp_path)
    (direct,) = tmp_path.glob("*.zip")
    assert set(zipfile.ZipFile(direct).namelist()) == set(zipfile.ZipFile(built).namelist())


def test_wheels_listed_and_split_per_platform(tmp_path):
    closure = B.dependency_closure()
    assert "numpy" not in closure and "bpy" not in closure
    for name in ("scipy", "networkx", "trimesh", "opencv-python-headless", "onnxruntime",
                 "pycut-pursuit", "scikit-image", "embreex", "imageio", "tifffile", "pillow"):
        assert name in closure, name
    # Placeholder wheels named like the real ones; the extension tool reads only names.
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    names = ["scipy-1.17.1-cp311-cp311-manylinux_2_27_x86_64.manylinux_2_28_x86_64.whl",
             "scipy-1.17.1-cp311-cp311-win_amd64.whl", "networkx-3.6.1-py3-none-any.whl"]
    for n in names:
        (wheels / n).write_bytes(b"placeholder")
    assert B.find_wheel(wheels, "scipy", "1.17.1", "linux-x64").name == names[0]
    assert B.find_wheel(wheels, "scipy", "1.17.1", "windows-x64").name == names[1]
    assert B.find_wheel(wheels, "scipy", "1.17.1", "macos-arm64") is None
    stage = tmp_path / "stage"
    stage.mkdir()
    B.stage(stage, sorted(wheels.iterdir()), ["linux-x64", "windows-x64"])
    staged = tomllib.loads((stage / "blender_manifest.toml").read_text())
    assert staged["platforms"] == ["linux-x64", "windows-x64"]
    assert sorted(staged["wheels"]) == sorted(f"./wheels/{n}" for n in names)
    out = tmp_path / "out"
    out.mkdir()
    B.run_tool("build", "--source-dir", stage, "--output-dir", out, "--split-platforms")
    per = {z.name: {n for n in zipfile.ZipFile(z).namelist() if n.startswith("wheels/")}
           for z in out.glob("*.zip")}
    assert per == {
        "scan_changes-0.1.0-linux_x64.zip": {f"wheels/{names[0]}", f"wheels/{names[2]}"},
        "scan_changes-0.1.0-windows_x64.zip": {f"wheels/{names[1]}", f"wheels/{names[2]}"},
    }


INSTALL_SCRIPT = textwrap.dedent("""
    import json, os, sys
    import bpy, numpy as np
    bpy.ops.wm.read_homefile(use_empty=True)
    out = {}
    out["install"] = sorted(bpy.ops.extensions.package_install_files(
        filepath=sys.argv[1], repo="user_default", enable_on_install=True))
    out["enabled"] = "bl_ext.user_default.scan_changes" in bpy.context.preferences.addons
    from bl_ext.user_default.scan_changes.addon.core.io_mesh import write_ply
    sys.path.insert(0, sys.argv[3])
    from tests.scenes import changing_room
    room = changing_room(spacing=0.05)
    d = sys.argv[2]
    for name in ("reference", "rescan"):
        s = room[name]
        write_ply(os.path.join(d, name + ".ply"), s.vertices, s.faces, s.colors)
    out["import"] = sorted(bpy.ops.scan_changes.import_pair(
        source="MESHES", reference_path=os.path.join(d, "reference.ply"),
        rescan_path=os.path.join(d, "rescan.ply")))
    s = bpy.context.scene.scan_changes
    s.renderer, s.refine_alignment, s.pose_source = "embree", False, "AUTO"
    s.max_views = 12
    out["detect"] = sorted(bpy.ops.scan_changes.detect())
    out["changes"] = [o.name for c in bpy.data.collections for o in c.objects if "change_id" in o]
    print("RESULT " + json.dumps(out))
""")


def test_zip_installs_enables_and_runs(built, tmp_path):
    user = tmp_path / "user"
    user.mkdir()
    script = tmp_path / "install.py"
    script.write_text(INSTALL_SCRIPT)
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(user)}
    proc = subprocess.run([sys.executable, str(script), str(built), str(tmp_path), str(ROOT)],
                          capture_output=True, text=True, env=env, cwd=tmp_path, timeout=300)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line is not None, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(line[len("RESULT "):])
    assert out["install"] == ["FINISHED"] and out["enabled"]
    assert out["import"] == ["FINISHED"] and out["detect"] == ["FINISHED"]
    assert len(out["changes"]) >= 1
    # Installed under the user resources given, not in the repo.
    assert (user / "extensions" / "user_default" / "scan_changes" / "blender_manifest.toml").is_file()
