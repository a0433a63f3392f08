"""The extension package: built by headless/build_extension.py, validated by Blender's own
extension tool, installed with ``extensions.package_install_files`` in background mode,
enabled, and its operators run.

The install test builds with ``--no-wheels`` (this venv already has the packages) so it
needs no downloads; the wheel bundling (cp311 and cp313 wheels per platform, only wheels
the platform's promised OS loads, never numpy, the Blender range when one Python's wheels
are missing) is checked with placeholder wheel files (the tool only reads their names),
one zip per platform as ``make extension`` builds. ``make test-extension`` installs the
real zip in six clean Blender environments.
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
    proc = subprocess.run(
        [sys.executable, str(ROOT / "headless" / "build_extension.py"), "--no-wheels", "--output-dir", str(out)],
        capture_output=True,
        text=True,
    )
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
    expected |= {
        p.relative_to(ROOT).as_posix()
        for p in (ROOT / "addon").rglob("*")
        if p.is_file() and "__pycache__" not in p.parts and not p.name.endswith(".pyc")
    }
    assert names == expected
    assert "addon/core/data/confidence.json" in names  # the fitted confidence ships as data
    assert not any(n.startswith(("tests/", "headless/", "assets/", "wheels/")) for n in names)
    # Benchmark-only code (generator, evaluator, tuning, fuzzing) never ships.
    assert not [n for n in names if any(w in n for w in ("synth", "rooms", "evaluat", "fuzz", "tune", "benchmark"))]
    B.run_tool("validate", built)  # raises BuildError when Blender's tool rejects it


def test_repo_manifest_alone_packs_the_same_files(built, tmp_path):
    """`blender --command extension build` straight from the repo gives the same content."""
    B.run_tool("build", "--source-dir", ROOT, "--output-dir", tmp_path)
    (direct,) = tmp_path.glob("*.zip")
    assert set(zipfile.ZipFile(direct).namelist()) == set(zipfile.ZipFile(built).namelist())


def _placeholders(folder: Path, platform_tag: str, pythons=("3.11", "3.13"), skip=()):
    """Placeholder wheels (Blender's tool reads only their names) for every bundled package:
    scipy, onnxruntime and pycut-pursuit per Python, the rest pure Python; a numpy wheel
    too, which must never be bundled."""
    folder.mkdir(exist_ok=True)
    names = ["numpy-2.3.4-cp313-cp313-" + platform_tag + ".whl"]
    for py in pythons:
        cp = "cp" + py.replace(".", "")
        for name, version in B.dependency_closure(python=py).items():
            if name in skip:
                continue
            wname = name.replace("-", "_")
            if name in ("scipy", "onnxruntime"):
                names.append(f"{wname}-{version}-{cp}-{cp}-{platform_tag}.whl")
            elif name == "pycut-pursuit":
                src = B.SOURCE_BUILDS.get((name, py, "linux-x64"))
                if src and "manylinux" in platform_tag:
                    names.append(f"{wname}-{src.version}-{src.build_tag}-{cp}-{cp}-{platform_tag}.whl")
                else:
                    names.append(f"{wname}-{version}-{cp}-{cp}-{platform_tag}.whl")
            else:
                names.append(f"{wname}-{version}-py3-none-any.whl")
    for n in names:
        (folder / n).write_bytes(b"placeholder")
    return names


def _zip_manifest(z: Path):
    text = zipfile.ZipFile(z).read("blender_manifest.toml").decode()
    return text, tomllib.loads(text)


def test_closure_never_holds_numpy_and_pins_scipy_for_numpy_124():
    for py in B.PYTHONS:
        closure = B.dependency_closure(python=py)
        assert "numpy" not in closure and "bpy" not in closure
        for name in (
            "scipy",
            "networkx",
            "trimesh",
            "opencv-python-headless",
            "onnxruntime",
            "pycut-pursuit",
            "scikit-image",
            "embreex",
            "imageio",
            "tifffile",
            "pillow",
        ):
            assert name in closure, (py, name)
    # Blender 4.2/4.3 bundle NumPy 1.24.3: the cp311 scipy must accept it.
    assert B.dependency_closure(python="3.11")["scipy"] == "1.15.3"


def test_linux_zip_lists_cp311_and_cp313_wheels_never_numpy(tmp_path):
    wheels = tmp_path / "wheels"
    _placeholders(wheels, "manylinux_2_17_x86_64.manylinux2014_x86_64")
    report = []
    (z,) = B.build(tmp_path / "out", platforms=["linux-x64"], wheels_dir=wheels, download=False, report=report)
    assert z.name == "scan_changes-0.1.0-linux_x64.zip"
    text, m = _zip_manifest(z)
    listed = [w.rsplit("/", 1)[-1] for w in m["wheels"]]
    in_zip = {n.rsplit("/", 1)[-1] for n in zipfile.ZipFile(z).namelist() if n.startswith("wheels/")}
    assert set(listed) == in_zip
    assert not [w for w in listed if w.startswith("numpy")]
    assert {w for w in listed if w.startswith("scipy")} == {
        "scipy-1.15.3-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
        f"scipy-{B.dependency_closure(python='3.13')['scipy']}-cp313-cp313-"
        "manylinux_2_17_x86_64.manylinux2014_x86_64.whl",
    }
    # The cp311 pycut-pursuit is the one built here against NumPy 2 (its build tag).
    assert [w for w in listed if w.startswith("pycut") and "cp311" in w] == [
        "pycut_pursuit-0.1.3-1-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl"
    ]
    assert m["platforms"] == ["linux-x64"] and m["blender_version_min"] == "4.2.0"
    assert "blender_version_max" not in m
    assert "Python 3.11 wheels (Blender 4.2.0 to before 5.1.0): minimum OS glibc 2.17" in text
    assert "Python 3.13 wheels (Blender 5.1.0 and newer)" in text
    assert report and report[0].startswith("scan_changes-0.1.0-linux_x64.zip")


def test_only_wheels_the_platform_loads():
    # The promised minimum OS bounds the tags: no macOS 15 wheel in a macOS 14 zip.
    ok = "onnxruntime-1.32.0-cp313-cp313-macosx_14_0_arm64.whl"
    newer = "onnxruntime-1.32.0-cp313-cp313-macosx_15_0_arm64.whl"
    tags = B.supported_tags("macos-arm64", "3.13")
    from packaging.utils import parse_wheel_filename

    assert parse_wheel_filename(ok)[3] & tags
    assert not parse_wheel_filename(newer)[3] & tags
    assert not parse_wheel_filename(ok.replace("cp313", "cp311"))[3] & tags  # other Python
    # glibc 2.28 is Blender's floor: a manylinux_2_34 wheel would not load everywhere.
    linux = B.supported_tags("linux-x64", "3.11")
    assert not parse_wheel_filename("a-1-cp311-cp311-manylinux_2_34_x86_64.whl")[3] & linux
    assert parse_wheel_filename("a-1-cp311-cp311-manylinux_2_28_x86_64.whl")[3] & linux
    assert parse_wheel_filename("a-1-cp311-cp311-manylinux1_x86_64.whl")[3] & linux
    # Every macOS tag an older wheel may carry is offered (pillow's macosx_10_10 was not,
    # and the Intel-Mac build blamed pillow).
    assert "macosx_10_10_x86_64" in B.PLATFORMS["macos-x64"].tags()
    assert parse_wheel_filename("pillow-13.0.0-cp311-cp311-macosx_10_10_x86_64.whl")[3] & B.supported_tags(
        "macos-x64", "3.11"
    )


def test_zip_states_minimum_os_and_refuses_a_newer_wheel(tmp_path):
    wheels = tmp_path / "wheels"
    _placeholders(wheels, "macosx_14_0_arm64")
    (wheels / "scipy-1.15.3-cp311-cp311-macosx_14_0_arm64.whl").rename(
        wheels / "scipy-1.15.3-cp311-cp311-macosx_12_0_arm64.whl"
    )
    (z,) = B.build(tmp_path / "out", platforms=["macos-arm64"], wheels_dir=wheels, download=False)
    text, m = _zip_manifest(z)
    assert m["platforms"] == ["macos-arm64"]
    assert "Python 3.11 wheels (Blender 4.2.0 to before 5.1.0): minimum OS macOS 14.0" in text
    # A wheel for macOS 15 is not taken: that platform has no zip, and says which package.
    for f in wheels.glob("onnxruntime-*"):
        f.rename(f.with_name(f.name.replace("macosx_14_0", "macosx_15_0")))
    report = []
    assert B.build(tmp_path / "out2", platforms=["macos-arm64"], wheels_dir=wheels, download=False, report=report) == []
    assert report[0].startswith("skipping macos-arm64:") and "onnxruntime==1.32.0" in report[0]
    assert "scipy" not in report[0] and "pillow" not in report[0]


def test_one_pythons_wheels_only_limit_the_blender_range(tmp_path):
    wheels = tmp_path / "wheels"
    _placeholders(wheels, "win_amd64", pythons=("3.11",))
    (z,) = B.build(tmp_path / "out", platforms=["windows-x64"], wheels_dir=wheels, download=False)
    text, m = _zip_manifest(z)
    assert m["blender_version_min"] == "4.2.0" and m["blender_version_max"] == "5.1.0"
    assert not [w for w in m["wheels"] if "cp313" in w]
    assert "No Python 3.13 wheels" in text
    # linux-x64 (the tested platform) must have both.
    lw = tmp_path / "lw"
    _placeholders(lw, "manylinux_2_17_x86_64", pythons=("3.11",))
    with pytest.raises(B.BuildError, match="linux-x64 must have every Python"):
        B.build(tmp_path / "out3", platforms=["linux-x64"], wheels_dir=lw, download=False)


def test_stage_refuses_numpy(tmp_path):
    w = tmp_path / "numpy-1.26.4-cp311-cp311-win_amd64.whl"
    w.write_bytes(b"x")
    (tmp_path / "s").mkdir()
    with pytest.raises(B.BuildError, match="never bundled"):
        B.stage(tmp_path / "s", [w], ["windows-x64"])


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
    proc = subprocess.run(
        [sys.executable, str(script), str(built), str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=300,
    )
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    assert line is not None, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(line[len("RESULT ") :])
    assert out["install"] == ["FINISHED"] and out["enabled"]
    assert out["import"] == ["FINISHED"] and out["detect"] == ["FINISHED"]
    assert len(out["changes"]) >= 1
    # Installed under the user resources given, not in the repo.
    assert (user / "extensions" / "user_default" / "scan_changes" / "blender_manifest.toml").is_file()
