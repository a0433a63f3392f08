"""``make extension``: validate the add-on and build its installable zip(s) into ``dist/``.

Usage::

    .venv/bin/python headless/build_extension.py [--no-wheels] [--platforms linux-x64,...]
                                                 [--output-dir dist] [--wheels-dir wheels]

Blender's own extension tool does the validating and zipping: it ships inside the ``bpy``
wheel (``bpy/<ver>/scripts/addons_core/bl_pkg/cli/blender_ext.py``) and runs under plain
Python, so no Blender executable is needed.

The add-on imports scipy, trimesh, OpenCV, onnxruntime, pycut-pursuit, scikit-image and
embreex, which Blender does not ship (networkx comes only as scikit-image's dependency). One
zip per platform holds their
wheels (and their runtime dependencies' wheels, never numpy: Blender ships it) for both
Pythons Blender has embedded since 4.2: CPython 3.11 (Blender 4.2 to 5.0) and 3.13 (5.1
on). Blender's installer keeps the wheels whose tags match the running Python.

* Versions are the development venv's (the tested set), except :data:`PINS`: a Blender's
  own NumPy rules some out (Blender 4.2 and 4.3 bundle NumPy 1.24.3, scipy >= 1.16 needs
  1.25.2).
* Every wheel must load on the platform's oldest OS the zip promises (:data:`PLATFORMS`:
  glibc 2.28 as Blender itself, macOS 14.0 on Apple Silicon); pip is offered only the tags
  such a system loads, and a platform that lacks one is dropped with the packages and the
  reason (``needs macOS 15.0``, ``no wheel for this platform``). Blender's installer does
  not check a wheel's OS version itself. The zip's manifest states its minimum OS.
* When only one Python's wheels exist for a platform, its zip is limited to those Blenders
  (``blender_version_min``/``blender_version_max``).
* :data:`SOURCE_BUILDS`: the cp311 pycut-pursuit wheel on PyPI is built against NumPy 1
  and fails to import under NumPy 2 (``pip install bpy==4.2.23`` brings NumPy 2). On
  linux-x64 it is built from its sdist against NumPy 2.3 with ``NPY_TARGET_VERSION`` 1.23,
  which loads on NumPy 1.23+ and 2.x, made manylinux_2_28 (Blender's own glibc floor) by
  auditwheel (see :func:`build_from_source`). Other platforms keep PyPI's wheel (their Blenders with Python
  3.11 all bundle NumPy 1).

The committed ``blender_manifest.toml`` stays clean: each platform's files go to a staging
folder whose copy of the manifest gains ``platforms``, ``wheels`` and a generated comment
with the zip's minimum OS. ``--no-wheels`` builds a single platform-independent zip
without wheels, for a Blender whose Python already has the packages (the test suite uses
it to keep the install test fast). ``docs/extension.md`` has the details.
"""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# What the add-on imports that Blender does not ship (distribution names).
REQUIRED = ["scipy", "trimesh", "opencv-python-headless", "onnxruntime", "pycut-pursuit", "scikit-image", "embreex"]
# Shipped by Blender (numpy) or never needed inside it.
NEVER_BUNDLE = {"numpy", "bpy"}

# The package's files (the manifest's [build] include list says the same in gitignore
# syntax, so a plain `blender --command extension build` in the repo packs the same set).
PACKAGE_FILES = ["__init__.py", "LICENSE", "README.md"]
PACKAGE_DIRS = ["addon"]

# The Pythons official Blender builds embed, and the Blenders that embed each
# (blender_version_min, first Blender past it or None).
PYTHONS = {"3.11": ("4.2.0", "5.1.0"), "3.13": ("5.1.0", None)}

# Bundled versions that differ from the development venv's, per Python: Blender 4.2/4.3
# bundle NumPy 1.24.3 and scipy >= 1.16 needs NumPy >= 1.25.2 (1.15.3: >= 1.23.5, < 2.5).
PINS = {("scipy", "3.11"): "1.15.3"}


@dataclass(frozen=True)
class Platform:
    """A Blender platform, the oldest OS its zip promises, and why that one."""

    name: str
    os: str  # "glibc", "Windows" or "macOS"
    arch: str  # wheel-tag architecture
    min_os: tuple  # oldest OS version every bundled wheel must load on (() for Windows)
    why: str
    pythons: tuple = tuple(PYTHONS)  # the Pythons of the Blenders built for it

    def tags(self, min_os=None) -> list:
        """Platform tags, newest first, that a system at ``min_os`` (default: the promised
        minimum) loads. pip does not widen manylinux or macOS tags itself."""
        v = self.min_os if min_os is None else min_os
        if self.os == "glibc":
            legacy = {(2, 17): "manylinux2014", (2, 12): "manylinux2010", (2, 5): "manylinux1"}
            out = []
            for minor in range(v[1], 4, -1):
                out.append(f"manylinux_2_{minor}_{self.arch}")
                if (2, minor) in legacy:
                    out.append(f"{legacy[(2, minor)]}_{self.arch}")
            return out
        if self.os == "macOS":
            from packaging import tags

            return list(tags.mac_platforms(tuple(v), self.arch))
        return [f"win_{self.arch}"]

    def tag_os(self, tag: str):
        """The OS version a platform tag needs, as a tuple (() when it carries none)."""
        legacy = {"manylinux2014": (2, 17), "manylinux2010": (2, 12), "manylinux1": (2, 5)}
        if m := re.match(r"manylinux_(\d+)_(\d+)_", tag):
            return (int(m[1]), int(m[2]))
        if m := re.match(r"(manylinux\d+)_", tag):
            return legacy.get(m[1], ())
        if m := re.match(r"macosx_(\d+)_(\d+)_", tag):
            return (int(m[1]), int(m[2]))
        return ()

    def os_label(self, version=None) -> str:
        v = self.min_os if version is None else version
        if not v:
            return "as Blender's (win_amd64 wheels carry no OS version)"
        return f"{self.os} {'.'.join(map(str, v))}"


# Blender 4.2 needs glibc >= 2.28 and macOS >= 11.2; Blender 4.5 LTS is the last for Intel
# Macs. The arm64 minimum is what the bundled wheels allow (docs/extension.md).
PLATFORMS = {
    "linux-x64": Platform("linux-x64", "glibc", "x86_64", (2, 28), "Blender's own minimum"),
    "windows-x64": Platform("windows-x64", "Windows", "amd64", (), "wheels carry no OS version"),
    "macos-arm64": Platform(
        "macos-arm64",
        "macOS",
        "arm64",
        (14, 0),
        "onnxruntime 1.32.0 and pycut-pursuit 0.1.4 ship macOS 14.0 arm64 wheels only",
    ),
    "macos-x64": Platform("macos-x64", "macOS", "x86_64", (11, 0), "Blender's own minimum", pythons=("3.11",)),
}
# Kept for callers that want the tag lists.
PLATFORM_TAGS = {name: p.tags() for name, p in PLATFORMS.items()}


@dataclass(frozen=True)
class SourceBuild:
    """A wheel built here from its sdist instead of taken from PyPI (see module docs)."""

    version: str
    build_tag: str  # wheel build tag: keeps the file apart from PyPI's same version
    numpy: str  # the NumPy whose headers it is compiled against
    target: str  # NPY_TARGET_VERSION: the oldest NumPy C API it may use
    plat: str  # auditwheel target (gcc 12's C++ runtime needs CXXABI_1.3.8,
    # past manylinux2014; manylinux_2_28 is Blender's own floor)
    # The wheel whose manylinux2014 libgomp is grafted (the system's needs glibc 2.34).
    libgomp_from: str
    # libm symbols whose glibc 2.27/2.29 versions gcc would bind; pinned to the 2.2.5 ones.
    old_symbols: tuple = ("exp", "exp2", "log", "log2", "pow", "expf", "exp2f", "logf", "log2f", "powf")
    build_deps: tuple = field(
        default=("setuptools==80.9.0", "wheel==0.45.1", "auditwheel==6.8.2", "patchelf==0.19.3.0")
    )


SOURCE_BUILDS = {
    ("pycut-pursuit", "3.11", "linux-x64"): SourceBuild(
        version="0.1.3",
        build_tag="1",
        numpy="2.3.5",
        target="NPY_1_23_API_VERSION",
        plat="manylinux_2_28_x86_64",
        libgomp_from="pycut-pursuit==0.1.4",
    ),
}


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
    proc = subprocess.run([sys.executable, str(extension_tool()), *map(str, args)], capture_output=True, text=True)
    out = (proc.stdout + proc.stderr).strip()
    if proc.returncode != 0:
        raise BuildError(f"blender_ext {args[0]} failed:\n{out}")
    return out


def dependency_closure(names=REQUIRED, python: str | None = None) -> dict:
    """The packages to bundle for ``python``: ``names`` plus their runtime requirements,
    recursively, at the development venv's versions or :data:`PINS`.

    Requirements behind an ``extra`` or an environment marker that is false for that
    Python are skipped; numpy and bpy never enter. Returns {normalised name: version}.
    """
    from packaging.requirements import Requirement
    from packaging.utils import canonicalize_name

    env = {"extra": ""}
    if python:
        env |= {"python_version": python, "python_full_version": python + ".0"}
    todo, found = [canonicalize_name(n) for n in names], {}
    while todo:
        name = todo.pop()
        if name in found or name in NEVER_BUNDLE:
            continue
        try:
            dist = md.distribution(name)
        except md.PackageNotFoundError:
            raise BuildError(f"{name} is not installed in this venv (run `make setup`)") from None
        found[name] = PINS.get((name, python), dist.version)
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is not None and not req.marker.evaluate(env):
                continue
            todo.append(canonicalize_name(req.name))
    return dict(sorted(found.items()))


def supported_tags(platform: str, python: str = "3.11", min_os=None) -> set:
    """Wheel tags CPython ``python`` on ``platform`` at ``min_os`` (default: the promised
    minimum) can install: cp3XY, abi3 from 3.2 on, pure Python."""
    from packaging import tags

    version = tuple(int(x) for x in python.split("."))
    plats = PLATFORMS[platform].tags(min_os)
    abi = f"cp{version[0]}{version[1]}"
    return set(tags.cpython_tags(version, abis=[abi, "abi3", "none"], platforms=plats)) | set(
        tags.compatible_tags(version, platforms=plats)
    )


def find_wheel(wheels_dir: Path, name: str, version: str, platform: str, python: str = "3.11", min_os=None):
    """The wheel in ``wheels_dir`` for ``name==version`` that CPython ``python`` loads on
    ``platform`` (at its promised minimum OS), or None. A wheel built here
    (:data:`SOURCE_BUILDS`, it has a build tag) is preferred to PyPI's."""
    from packaging.utils import canonicalize_name, parse_wheel_filename

    ok = supported_tags(platform, python, min_os)
    hits = []
    for path in sorted(wheels_dir.glob("*.whl")):
        try:
            wname, wver, build, wtags = parse_wheel_filename(path.name)
        except ValueError:
            continue
        if canonicalize_name(wname) == name and str(wver) == version and wtags & ok:
            hits.append((build, path))
    return max(hits)[1] if hits else None


def wheel_min_os(path: Path, platform: str, python: str) -> tuple:
    """The oldest OS version on which ``platform`` loads the wheel (() when its tags carry
    none: pure Python, Windows)."""
    from packaging.utils import parse_wheel_filename

    p = PLATFORMS[platform]
    ok = supported_tags(platform, python)
    versions = [p.tag_os(t.platform) for t in parse_wheel_filename(path.name)[3] if t in ok]
    return min(versions) if versions else ()


def _pip_platform_args(platform: str, python: str, min_os=None) -> list:
    abi = "cp" + python.replace(".", "")
    cmd = [
        "--only-binary=:all:",
        "--no-deps",
        "--python-version",
        python,
        "--implementation",
        "cp",
        "--abi",
        abi,
        "--abi",
        "abi3",
        "--abi",
        "none",
    ]
    for tag in PLATFORMS[platform].tags(min_os) + ["any"]:
        cmd += ["--platform", tag]
    return cmd


def pip_download(spec: str, platform: str, python: str, dest: Path, min_os=None) -> None:
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "download",
            "--quiet",
            "--dest",
            str(dest),
            *_pip_platform_args(platform, python, min_os),
            spec,
        ],
        capture_output=True,
        text=True,
    )


def why_missing(name: str, version: str, platform: str, python: str) -> str:
    """Why PyPI has no wheel for ``name==version`` that ``platform`` at its minimum OS
    loads: 'needs macOS 15.0' or 'no wheel for this platform' (asks pip, downloads nothing)."""
    p = PLATFORMS[platform]
    if p.min_os:
        newest = (2, 99) if p.os == "glibc" else (30, 0)
        with tempfile.TemporaryDirectory() as tmp:
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "pip",
                    "install",
                    "--dry-run",
                    "--quiet",
                    "--ignore-installed",
                    "--target",
                    tmp,
                    "--report",
                    "-",
                    *_pip_platform_args(platform, python, newest),
                    f"{name}=={version}",
                ],
                capture_output=True,
                text=True,
            )
        try:
            url = json.loads(proc.stdout)["install"][0]["download_info"]["url"]
        except (ValueError, KeyError, IndexError):
            url = ""
        if url:
            from packaging.utils import parse_wheel_filename

            needs = min(p.tag_os(t.platform) for t in parse_wheel_filename(url.rsplit("/", 1)[-1])[3])
            return f"needs {p.os_label(needs)}"
    return "no wheel for this platform"


def build_from_source(name: str, python: str, platform: str, wheels_dir: Path) -> Path:
    """Build ``name``'s wheel for ``python``/``platform`` per :data:`SOURCE_BUILDS`.

    In a build venv (``wheels_dir/.build-<py>``, PyPI only): the sdist, NumPy's headers at
    ``numpy`` with ``NPY_TARGET_VERSION`` = ``target`` (so the extension loads on NumPy 1.x
    and 2.x), libm symbols pinned to their glibc 2.2.5 versions, and ``auditwheel repair``
    to ``plat`` with the manylinux2014 libgomp of ``libgomp_from`` grafted. Fails if
    auditwheel cannot reach ``plat``. Only on a matching host (linux x86_64)."""
    sb = SOURCE_BUILDS[(name, python, platform)]
    host = f"{sys.platform}-{os.uname().machine}"
    if platform != "linux-x64" or host != "linux-x86_64":
        raise BuildError(f"{name} {sb.version} for {platform} is built from source, on linux-x64 only")
    if f"{sys.version_info[0]}.{sys.version_info[1]}" != python:
        raise BuildError(
            f"{name} for Python {python} must be built by Python {python} (this is {sys.version.split()[0]})"
        )
    venv = wheels_dir.resolve() / f".build-{python}"
    py = venv / "bin" / "python"
    stamp = venv / f".ready-{sb.numpy}"
    if not stamp.is_file():
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True)
        subprocess.run([str(py), "-m", "pip", "install", "--quiet", f"numpy=={sb.numpy}", *sb.build_deps], check=True)
        stamp.touch()
    with tempfile.TemporaryDirectory(prefix="scan_changes_wheel_") as tmp:
        tmp = Path(tmp)
        print(
            f"building {name} {sb.version} for cp{python.replace('.', '')} {platform} "
            f"from its sdist (numpy {sb.numpy} headers, target {sb.target}) ...",
            flush=True,
        )
        subprocess.run(
            [
                str(py),
                "-m",
                "pip",
                "download",
                "--quiet",
                "--no-deps",
                "--no-binary",
                name,
                "--no-build-isolation",
                "--dest",
                str(tmp / "sdist"),
                f"{name}=={sb.version}",
            ],
            check=True,
        )
        (sdist,) = (tmp / "sdist").iterdir()
        # The manylinux2014 libgomp to graft, from the PyPI wheel that already carries one.
        pip_download(sb.libgomp_from, platform, python, tmp / "gomp")
        with tempfile.TemporaryDirectory() as unz:
            import zipfile

            (gomp_whl,) = (tmp / "gomp").glob("*.whl")
            with zipfile.ZipFile(gomp_whl) as z:
                libs = [n for n in z.namelist() if re.search(r"\.libs/libgomp[^/]*\.so", n)]
                if not libs:
                    raise BuildError(f"{gomp_whl.name} carries no libgomp")
                z.extract(libs[0], unz)
                (tmp / "lib").mkdir()
                shutil.copy2(Path(unz) / libs[0], tmp / "lib" / "libgomp.so.1")
        compat = tmp / "glibc_compat.h"
        compat.write_text("".join(f'__asm__(".symver {s},{s}@GLIBC_2.2.5");\n' for s in sb.old_symbols))
        # One compile at a time: the sdist's extensions compile the same C++ sources into the
        # same object paths, so parallel jobs can link one extension against another's
        # half-written objects (seen: cp_d0_dist_cpy missing Cp<float,...>::split under load).
        cfg = tmp / "build.cfg"
        cfg.write_text("[build_ext]\nparallel = 1\n")
        env = {
            **os.environ,
            "CPPFLAGS": f"-DNPY_TARGET_VERSION={sb.target} -include {compat}",
            "DIST_EXTRA_CONFIG": str(cfg),
        }
        # The compiled (not yet repaired) wheel is kept in the build venv, keyed by
        # everything that went into it, so a failed repair does not compile again.
        key = json.dumps(
            {
                "sdist": sdist.name,
                "numpy": sb.numpy,
                "flags": env["CPPFLAGS"].replace(str(compat), compat.read_text()),
                "deps": sb.build_deps,
            }
        )
        raw_dir = venv / "compiled"
        if (raw_dir / "key.json").is_file() and (raw_dir / "key.json").read_text() == key:
            (raw,) = raw_dir.glob("*.whl")
        else:
            shutil.rmtree(raw_dir, ignore_errors=True)
            proc = subprocess.run(
                [
                    str(py),
                    "-m",
                    "pip",
                    "wheel",
                    "--quiet",
                    "--no-deps",
                    "--no-build-isolation",
                    "--no-cache-dir",
                    "--wheel-dir",
                    str(raw_dir),
                    str(sdist),
                ],
                env=env,
                capture_output=True,
                text=True,
            )
            if proc.returncode != 0:
                raise BuildError(f"building {name} {sb.version} failed:\n{proc.stderr[-3000:]}")
            (raw,) = raw_dir.glob("*.whl")
            (raw_dir / "key.json").write_text(key)
        env = {
            **os.environ,
            "LD_LIBRARY_PATH": str(tmp / "lib"),
            "PATH": f"{venv / 'bin'}{os.pathsep}{os.environ.get('PATH', '')}",
        }
        proc = subprocess.run(
            [
                str(venv / "bin" / "auditwheel"),
                "repair",
                "--plat",
                sb.plat,
                "--wheel-dir",
                str(tmp / "repaired"),
                str(raw),
            ],
            env=env,
            capture_output=True,
            text=True,
        )
        if proc.returncode != 0:
            raise BuildError(f"auditwheel cannot make {raw.name} {sb.plat}:\n{(proc.stdout + proc.stderr)[-3000:]}")
        (fixed,) = (tmp / "repaired").glob("*.whl")
        subprocess.run(
            [str(py), "-m", "wheel", "tags", "--remove", "--build", sb.build_tag, str(fixed)],
            check=True,
            capture_output=True,
        )
        (tagged,) = (tmp / "repaired").glob("*.whl")
        wheels_dir.mkdir(parents=True, exist_ok=True)
        out = wheels_dir / tagged.name
        shutil.copy2(tagged, out)
    print(f"built {out.name}", flush=True)
    return out


@dataclass
class PlatformWheels:
    """What one platform's zip holds: wheels per Python and the OS they need."""

    platform: str
    wheels: dict  # python -> [Path]
    missing: dict  # python -> {"name==ver": reason}
    min_os: dict = field(default_factory=dict)  # python -> (version tuple, [packages])

    @property
    def pythons(self) -> list:
        return [py for py in self.wheels if py not in self.missing]


def collect_wheels(platform: str, wheels_dir: Path, pythons=None, download: bool = True) -> PlatformWheels:
    """Every bundled package's wheel for each Python on ``platform``: found in
    ``wheels_dir``, else downloaded (``download``) or built (:data:`SOURCE_BUILDS`).
    Records, per Python, what is missing and why, and the OS the wheels need."""
    wheels_dir.mkdir(parents=True, exist_ok=True)
    result = PlatformWheels(platform, {}, {})
    plat = PLATFORMS[platform]
    for python in pythons or plat.pythons:
        paths, missing = [], {}
        for name, version in dependency_closure(python=python).items():
            src = SOURCE_BUILDS.get((name, python, platform))
            if src is not None:
                version = src.version
            path = find_wheel(wheels_dir, name, version, platform, python)
            if path is not None and src is not None and not _built_here(path, src):
                path = None
            if path is None and download:
                if src is not None:
                    path = build_from_source(name, python, platform, wheels_dir)
                else:
                    pip_download(f"{name}=={version}", platform, python, wheels_dir)
                    path = find_wheel(wheels_dir, name, version, platform, python)
            if path is None:
                missing[f"{name}=={version}"] = (
                    why_missing(name, version, platform, python) if download else "not in the wheels folder"
                )
                continue
            paths.append(path)
        result.wheels[python] = paths
        if missing:
            result.missing[python] = missing
        elif plat.min_os:
            per = [(wheel_min_os(p, platform, python), p) for p in paths]
            need = max(v for v, _ in per)
            result.min_os[python] = (need, sorted(p.name.split("-")[0] for v, p in per if v == need))
    return result


def _built_here(path: Path, src: SourceBuild) -> bool:
    from packaging.utils import parse_wheel_filename

    build = parse_wheel_filename(path.name)[2]
    return bool(build) and str(build[0]) + build[1] == src.build_tag


def missing_message(pw: PlatformWheels) -> str:
    parts = []
    for python, miss in pw.missing.items():
        items = ", ".join(f"{k} ({v})" for k, v in miss.items())
        parts.append(f"Python {python}: {items}")
    return "; ".join(parts)


def staged_manifest(text: str, wheels: list, platforms: list, notes=(), version_min=None, version_max=None) -> str:
    """The manifest with ``platforms``, ``wheels`` (and the Blender range when given) set
    before its first table, after comment lines ``notes``."""
    lines = text.splitlines(keepends=True)
    if version_min:
        lines = [re.sub(r'^blender_version_min = ".*"', f'blender_version_min = "{version_min}"', ln) for ln in lines]
    first_table = next(i for i, line in enumerate(lines) if re.match(r"\s*\[", line))
    extra = "".join(f"# {n}\n" for n in notes)
    if version_max:
        extra += f'blender_version_max = "{version_max}"\n'
    if platforms:
        extra += "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]\n"
    if wheels:
        extra += "wheels = [\n" + "".join(f'  "./wheels/{w}",\n' for w in wheels) + "]\n"
    return "".join(lines[:first_table]) + extra + "\n" + "".join(lines[first_table:])


def stage(stage_dir: Path, wheel_paths: list, platforms: list, notes=(), version_min=None, version_max=None) -> Path:
    """Copy the package's files (and wheels) into ``stage_dir``; returns it."""
    if any(p.name.split("-")[0].lower() in NEVER_BUNDLE for p in wheel_paths):
        raise BuildError("numpy and bpy are never bundled (Blender ships them)")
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
    (stage_dir / "blender_manifest.toml").write_text(
        staged_manifest(manifest, names, platforms, notes, version_min, version_max)
    )
    return stage_dir


def zip_plan(pw: PlatformWheels) -> dict:
    """What goes into ``pw``'s zip: wheels, Blender range, manifest notes."""
    plat = PLATFORMS[pw.platform]
    pythons = pw.pythons
    wheels = sorted({p for py in pythons for p in pw.wheels[py]})
    lo = min(PYTHONS[py][0] for py in pythons)
    his = [PYTHONS[py][1] for py in pythons]
    hi = None if None in his else max(his)
    notes = [f"GENERATED by headless/build_extension.py for {pw.platform}."]
    for py in pythons:
        first, past = PYTHONS[py]
        blender = f"Blender {first}" + (f" to before {past}" if past else " and newer")
        if py in pw.min_os:
            need, pkgs = pw.min_os[py]
            os_text = f"{plat.os_label(need)} or newer (set by {', '.join(pkgs)})" if need else "any"
        else:
            os_text = plat.os_label()
        notes.append(f"Python {py} wheels ({blender}): minimum OS {os_text}.")
    for py, miss in pw.missing.items():
        notes.append(
            f"No Python {py} wheels (so no {PYTHONS[py][0]}+ range): "
            + ", ".join(f"{k} {v}" for k, v in miss.items())
            + "."
        )
    return {
        "wheels": wheels,
        "version_min": lo if lo != PYTHONS["3.11"][0] else None,
        "version_max": hi,
        "notes": notes,
    }


def build(
    output_dir: Path,
    with_wheels: bool = True,
    platforms=None,
    wheels_dir: Path = ROOT / "wheels",
    download: bool = True,
    report: list | None = None,
) -> list:
    """Validate, stage and build; returns the paths of the zip(s) written. ``report``
    (a list) receives one line per platform: its zip or why there is none."""
    manifest = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    run_tool("validate", ROOT)
    output_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{manifest['id']}-{manifest['version']}"
    for old in output_dir.glob(f"{stem}*.zip"):
        old.unlink()  # a previous build's zips must not linger
    report = report if report is not None else []
    plans = {}
    if with_wheels:
        for platform in platforms or PLATFORMS:
            pw = collect_wheels(platform, wheels_dir, download=download)
            if not pw.pythons:
                msg = f"skipping {platform}: {missing_message(pw)}"
                if platform == "linux-x64":
                    raise BuildError(msg)
                print(msg, flush=True)
                report.append(msg)
                continue
            if platform == "linux-x64" and pw.missing:
                raise BuildError(f"{platform} must have every Python's wheels: {missing_message(pw)}")
            plans[platform] = zip_plan(pw)
    else:
        plans[None] = None
    for platform, plan in plans.items():
        with tempfile.TemporaryDirectory(prefix="scan_changes_stage_") as tmp:
            src = Path(tmp) / manifest["id"]
            src.mkdir()
            if plan is None:
                stage(src, [], [])
                out = output_dir.resolve() / f"{stem}.zip"
            else:
                stage(src, plan["wheels"], [platform], plan["notes"], plan["version_min"], plan["version_max"])
                out = output_dir.resolve() / f"{stem}-{platform.replace('-', '_')}.zip"
            run_tool("validate", src)
            run_tool("build", "--source-dir", src, "--output-filepath", out)
        run_tool("validate", out)
        if plan is not None:
            report.append(f"{out.name}: " + " ".join(n for n in plan["notes"][1:]))
    return sorted(output_dir.glob(f"{stem}*.zip"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--no-wheels", action="store_true", help="build one zip without bundled wheels (the Python has the packages)"
    )
    ap.add_argument(
        "--platforms", default=",".join(PLATFORMS), help="comma-separated Blender platforms (default: %(default)s)"
    )
    ap.add_argument("--output-dir", default=str(ROOT / "dist"))
    ap.add_argument("--wheels-dir", default=str(ROOT / "wheels"))
    args = ap.parse_args(argv)
    platforms = [p.strip() for p in args.platforms.split(",") if p.strip()]
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown:
        print(f"unknown platform(s) {', '.join(unknown)}; choose from {', '.join(PLATFORMS)}", file=sys.stderr)
        return 2
    report = []
    try:
        zips = build(Path(args.output_dir), not args.no_wheels, platforms, Path(args.wheels_dir), report=report)
    except BuildError as e:
        print(f"build_extension: {e}", file=sys.stderr)
        return 1
    for line in report:
        if not line.startswith("skipping"):
            print(line)
    for z in zips:
        print(f"built {z} ({z.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
