"""``make extension``: validate the add-on and build its installable zip(s) into ``dist/``.

Usage::

    .venv/bin/python headless/build_extension.py [--no-wheels] [--platforms linux-x64,...]
                                                 [--output-dir dist] [--wheels-dir wheels]

Blender's own extension tool does the validating and zipping: it ships inside the ``bpy``
wheel (``bpy/<ver>/scripts/addons_core/bl_pkg/cli/blender_ext.py``) and runs under plain
Python, so no Blender executable is needed.

The add-on imports scipy, networkx, trimesh, OpenCV, onnxruntime, pycut-pursuit,
scikit-image and embreex (automatic viewpoints, the embree renderer), which Blender does
not ship. Their wheels (and the wheels of their runtime
dependencies, never numpy: Blender ships it) are fetched with ``pip download`` into
``wheels/`` at the versions installed in the venv, for every platform where PyPI has them
all. The committed ``blender_manifest.toml`` stays clean: the files go to a staging folder
whose copy of the manifest gains ``wheels = [...]`` and ``platforms = [...]``, and one zip
per platform is built from there (``--split-platforms``). ``--no-wheels`` builds a single
platform-independent zip without wheels, for a Blender whose Python already has the packages
(the test suite uses it to keep the install test fast).
"""
from __future__ import annotations

import argparse
import importlib.metadata as md
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# What the add-on imports that Blender does not ship (distribution names).
REQUIRED = ["scipy", "networkx", "trimesh", "opencv-python-headless", "onnxruntime",
            "pycut-pursuit", "scikit-image", "embreex"]
# Shipped by Blender (numpy) or never needed inside it.
NEVER_BUNDLE = {"numpy", "bpy"}

# The package's files (the manifest's [build] include list says the same in gitignore
# syntax, so a plain `blender --command extension build` in the repo packs the same set).
PACKAGE_FILES = ["__init__.py", "LICENSE", "README.md"]
PACKAGE_DIRS = ["addon"]

# Blender platform -> wheel platform tags pip may take (pip does not widen manylinux tags
# by itself). Blender 4.2 needs glibc >= 2.28 and macOS >= 11.2.
PLATFORM_TAGS = {
    "linux-x64": [f"manylinux_2_{v}_x86_64" for v in range(28, 16, -1)]
                 + ["manylinux2014_x86_64", "manylinux2010_x86_64", "manylinux1_x86_64"],
    "windows-x64": ["win_amd64"],
    "macos-arm64": [f"macosx_{v}_0_arm64" for v in (14, 13, 12, 11)]
                   + [f"macosx_{v}_0_universal2" for v in (14, 13, 12, 11)]
                   + ["macosx_10_9_universal2"],
    "macos-x64": [f"macosx_{v}_0_x86_64" for v in (14, 13, 12, 11)]
                 + [f"macosx_10_{v}_x86_64" for v in (15, 14, 13, 12, 9)]
                 + [f"macosx_{v}_0_universal2" for v in (14, 13, 12, 11)]
                 + ["macosx_10_9_universal2"],
}
PYTHON_VERSION = "3.11"


class BuildError(Exception):
    """A build step failed; the message says which and why."""


def extension_tool() -> Path:
    """Path of ``blender_ext.py`` inside the installed ``bpy`` wheel."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise BuildError("the bpy wheel is not installed in this Python (run `make setup`)")
    base = Path(list(spec.submodule_search_locations)[0])
    found = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not found:
        raise BuildError(f"no bl_pkg/cli/blender_ext.py under {base}")
    return found[-1]


def run_tool(*args) -> str:
    """Run Blender's extension tool; returns its output, raises BuildError on failure."""
    proc = subprocess.run([sys.executable, str(extension_tool()), *map(str, args)],
                          capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise BuildError(f"blender_ext {args[0]} failed:\n{out}")
    return out


def dependency_closure(names=REQUIRED) -> dict:
    """The packages to bundle: ``names`` plus their runtime requirements, recursively.

    Versions are the ones installed in this venv (the tested set). Requirements behind an
    ``extra`` or an environment marker that is false here are skipped; numpy and bpy never
    enter. Returns {normalised name: version}.
    """
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    todo, found = [canonicalize_name(n) for n in names], {}
    while todo:
        name = todo.pop()
        if name in found or name in NEVER_BUNDLE:
            continue
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError:
            raise BuildError(f"{name} is not installed in this venv (run `make setup`)") from None
        found[name] = dist.version
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is not None and not req.marker.evaluate({"extra": ""}):
                continue
            todo.append(canonicalize_name(req.name))
    return dict(sorted(found.items()))


def supported_tags(platform: str) -> set:
    """Wheel tags CPython 3.11 on ``platform`` can install (cp311, abi3, pure Python)."""
    from packaging import tags

    version = tuple(int(x) for x in PYTHON_VERSION.split("."))
    plats = PLATFORM_TAGS[platform]
    return set(tags.cpython_tags(version, abis=["cp311", "abi3", "none"], platforms=plats)) | \
        set(tags.compatible_tags(version, platforms=plats))


def find_wheel(wheels_dir: Path, name: str, version: str, platform: str):
    """The wheel in ``wheels_dir`` for ``name==version`` that runs on ``platform``, or None."""
    from packaging.utils import canonicalize_name, parse_wheel_filename

    ok = supported_tags(platform)
    for path in sorted(wheels_dir.glob("*.whl")):
        wname, wver, _, wtags = parse_wheel_filename(path.name)
        if canonicalize_name(wname) == name and str(wver) == version and wtags & ok:
            return path
    return None


def fetch_wheels(packages: dict, platforms: list, wheels_dir: Path) -> dict:
    """Download missing wheels; returns {platform: [wheel paths]} for the platforms where
    every package has a wheel (linux-x64 must, the others are dropped with a message)."""
    wheels_dir.mkdir(parents=True, exist_ok=True)
    chosen = {}
    for platform in platforms:
        paths, missing = [], []
        for name, version in packages.items():
            path = find_wheel(wheels_dir, name, version, platform)
            if path is None:
                cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:",
                       "--no-deps", "--python-version", PYTHON_VERSION, "--implementation", "cp",
                       "--abi", "cp311", "--abi", "abi3", "--abi", "none", "--dest", str(wheels_dir)]
                for tag in PLATFORM_TAGS[platform] + ["any"]:
                    cmd += ["--platform", tag]
                subprocess.run(cmd + [f"{name}=={version}"], capture_output=True, text=True)
                path = find_wheel(wheels_dir, name, version, platform)
            (paths if path else missing).append(path or f"{name}=={version}")
        if missing:
            if platform == "linux-x64":
                raise BuildError(f"no {platform} wheel for: {', '.join(missing)}")
            print(f"skipping {platform}: PyPI has no wheel for {', '.join(missing)}")
            continue
        chosen[platform] = paths
    return chosen


def staged_manifest(text: str, wheels: list, platforms: list) -> str:
    """The manifest with ``wheels`` and ``platforms`` keys added before its first table."""
    lines = text.splitlines(keepends=True)
    first_table = next(i for i, line in enumerate(lines) if re.match(r"\s*\[", line))
    extra = ""
    if platforms:
        extra += "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n"
    if wheels:
        extra += "wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]\n"
    return "".join(lines[:first_table]) + extra + "\n" + "".join(lines[first_table:])


def stage(stage_dir: Path, wheel_paths: list, platforms: list) -> Path:
    """Copy the package's files (and wheels) into ``stage_dir``; returns it."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".*")
    for name in PACKAGE_FILES:
        if not (ROOT / name).is_file():
            raise BuildError(f"{ROOT / name} is missing; the package needs it")
        shutil.copy2(ROOT / name, stage_dir / name)
    for name in PACKAGE_DIRS:
        shutil.copytree(ROOT / name, stage_dir / name, ignore=ignore)
    names = sorted({p.name for p in wheel_paths})
    if names:
        (stage_dir / "wheels").mkdir()
        for p in {p.name: p for p in wheel_paths}.values():
            shutil.copy2(p, stage_dir / "wheels" / p.name)
    manifest = (ROOT / "blender_manifest.toml").read_text()
    (stage_dir / "blender_manifest.toml").write_text(staged_manifest(manifest, names, platforms))
    return stage_dir


def build(output_dir: Path, with_wheels: bool = True, platforms=None,
          wheels_dir: Path = ROOT / "wheels") -> list:
    """Validate, stage and build; returns the paths of the zip(s) written."""
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    run_tool("validate", ROOT)
    wheel_paths, plats = [], []
    if with_wheels:
        chosen = fetch_wheels(dependency_closure(), list(platforms or PLATFORM_TAGS), wheels_dir)
        plats = sorted(chosen)
        wheel_paths = [p for ps in chosen.values() for p in ps]
    output_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{manifest['id']}-{manifest['version']}"
    for old in output_dir.glob(f"{stem}*.zip"):
        old.unlink()  # a previous build's per-platform zips must not linger
    with tempfile.TemporaryDirectory(prefix="scan_changes_stage_") as tmp:
        src = Path(tmp) / manifest["id"]
        src.mkdir()
        stage(src, wheel_paths, plats)
        run_tool("validate", src)
        args = ["build", "--source-dir", src, "--output-dir", output_dir.resolve()]
        run_tool(*(args + (["--split-platforms"] if plats else [])))
    zips = sorted(output_dir.glob(f"{stem}*.zip"))
    for z in zips:
        run_tool("validate", z)
    return zips


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--no-wheels", action="store_true",
                    help="build one zip without bundled wheels (the Python has the packages)")
    ap.add_argument("--platforms", default=",".join(PLATFORM_TAGS),
                    help="comma-separated Blender platforms (default: %(default)s)")
    ap.add_argument("--output-dir", default=str(ROOT / "dist"))
    ap.add_argument("--wheels-dir", default=str(ROOT / "wheels"))
    args = ap.parse_args(argv)
    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    unknown = [p for p in platforms if p not in PLATFORM_TAGS]
    if unknown:
        print(f"unknown platform(s) {', '.join(unknown)}; choose from {', '.join(PLATFORM_TAGS)}",
              file=sys.stderr)
        return 2
    try:
        zips = build(Path(args.output_dir), not args.no_wheels, platforms, Path(args.wheels_dir))
    except BuildError as e:
        print(f"build_extension: {e}", file=sys.stderr)
        return 1
    for z in zips:
        print(f"built {z} ({z.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
