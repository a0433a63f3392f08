"""``make test-extension``: the extension as users get it, in every Blender it claims.

Six environments (:data:`ENVIRONMENTS`): the ``bpy`` wheel from PyPI of Blender 4.2, 4.5
and 5.0 (Python 3.11) and 5.2 and 5.3 (Python 3.13), each with the NumPy that Blender
bundles (:data:`BLENDER_NUMPY`), plus bpy 4.2.23 with the NumPy pip gives it (NumPy 2).
For each:

1. a clean venv ``out/matrix/bpy-<version>-numpy-<numpy>`` holding only that wheel, what
   pip pulls in for it, and that NumPy; made once and reused (pip's cache keeps the
   downloads). Python 3.11 is ``$PYTHON`` or ``python3.11``; Python 3.13 is
   ``$PYTHON313``, pyenv's 3.13.0 or ``python3.13`` (a clear error if none is there);
2. the real linux-x64 extension zip with its bundled cp311 and cp313 wheels
   (``headless/build_extension.py``), built once from the development venv;
3. a fresh Blender user folder (``BLENDER_USER_RESOURCES``), the zip installed with
   Blender's own installer (``bpy.ops.extensions.package_install_files``) and enabled;
4. every bundled module imported under that Blender's Python and NumPy, then on the demo
   pair: import (3RScan layout) -> Detect changes (Cycles, the scan's frames; driven as
   the UI drives it, through the background process, the main thread's longest
   stretches timed) -> export glTF (one result collection excluded from the view layer,
   one object hidden) -> the ``blender -c scan_changes detect`` command's entry point ->
   clear, each checked.

The driver runs in the clean venv from a temporary folder, so neither the repository nor
the development venv is importable there. Prints one line per environment; ``--readme
docs/extension.md`` writes them between the ``extension-matrix`` markers. Exit code 1 when an
environment fails.

Usage::

    .venv/bin/python headless/extension_matrix.py [--versions 4.2.23,5.2.3]
                                                  [--readme docs/extension.md]
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from headless import build_extension  # noqa: E402

# The NumPy each Blender bundles (its build_files/build_environment/cmake/versions.cmake;
# docs/extension.md has the sources): 4.2 and 4.3 1.24.3, 4.4 to 5.0 1.26.4 (their bpy
# wheels require numpy>=1.26,<2), 5.1 on 2.3.4 (bpy: numpy>=2.2,<3).
BLENDER_NUMPY = {"4.2": "1.24.3", "4.5": "1.26.4", "5.0": "1.26.4", "5.2": "2.3.4", "5.3": "2.3.4"}


@dataclass(frozen=True)
class Env:
    bpy: str  # the bpy wheel's version (= Blender's)
    python: str  # the Python it is built for
    numpy: str | None  # pinned NumPy; None: whatever pip picks (NumPy 2 for bpy 4.2)

    @property
    def name(self) -> str:
        return f"bpy-{self.bpy}-numpy-{self.numpy or 'pip'}"


ENVIRONMENTS = (
    Env("4.2.23", "3.11", BLENDER_NUMPY["4.2"]),  # the newest 4.2 LTS on PyPI
    Env("4.5.18", "3.11", BLENDER_NUMPY["4.5"]),  # the newest 4.5 LTS
    Env("5.0.1", "3.11", BLENDER_NUMPY["5.0"]),
    Env("5.2.3", "3.13", BLENDER_NUMPY["5.2"]),  # 5.2 LTS
    Env("5.3.1", "3.13", BLENDER_NUMPY["5.3"]),
    Env("4.2.23", "3.11", None),  # `pip install bpy==4.2.23`: NumPy 2
)
VERSIONS = tuple(dict.fromkeys(e.bpy for e in ENVIRONMENTS))
WORK = ROOT / "out" / "matrix"
PYENV_313 = "3.13.0"

DRIVER = textwrap.dedent(r"""
    import json, os, sys, time, traceback
    import bpy
    zip_path, demo, work = sys.argv[1:4]
    RESCAN = "e25ba4c4-b70f-7fb9-532a-9b4f0cd51606"
    import numpy
    out = {"blender": bpy.app.version_string, "steps": {}, "numpy": numpy.__version__,
           "python": "%d.%d" % sys.version_info[:2]}
    def step(name, fn):
        t0 = time.perf_counter()
        try:
            value = fn()
        except Exception as e:
            traceback.print_exc()
            out["error"] = f"{name}: {type(e).__name__}: {e}"
            raise SystemExit(print("MATRIX " + json.dumps(out), flush=True))
        out["steps"][name] = round(time.perf_counter() - t0, 1)
        return value
    def check(ok, what):
        if not ok:
            raise RuntimeError(what)
    # Nothing of the repository or of the development venv may be importable here.
    for name in ("addon", "headless", "embreex", "scipy", "trimesh"):
        try:
            __import__(name)
        except ImportError:
            continue
        out["error"] = f"not clean: {name} importable before the install"
        raise SystemExit(print("MATRIX " + json.dumps(out), flush=True))
    bpy.ops.wm.read_homefile(use_empty=True)
    def install():
        r = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default",
                                                     enable_on_install=True)
        check(r == {"FINISHED"}, f"install returned {r}")
        check("bl_ext.user_default.scan_changes" in bpy.context.preferences.addons, "not enabled")
    step("install", install)
    def modules():
        # Every bundled module the add-on imports, under this Blender's Python and NumPy
        # (a wheel built for another NumPy fails here, not halfway through a Detect).
        import importlib, importlib.metadata as md
        names = {"scipy.ndimage": "scipy", "scipy.spatial": "scipy", "scipy.sparse.csgraph": "scipy",
                 "scipy.optimize": "scipy", "skimage.segmentation": "scikit-image",
                 "cv2": "opencv-python-headless", "onnxruntime": "onnxruntime",
                 "pycut_pursuit.cp_d0_dist": "pycut-pursuit", "embreex.rtcore_scene": "embreex",
                 "trimesh.registration": "trimesh", "networkx": "networkx", "PIL.Image": "pillow"}
        site = os.path.join(os.environ["BLENDER_USER_RESOURCES"], "extensions")
        for mod, dist in names.items():
            m = importlib.import_module(mod)
            check(os.path.realpath(m.__file__).startswith(os.path.realpath(site)),
                  f"{mod} not from the extension's wheels: {m.__file__}")
        out["wheels"] = {d: md.version(d) for d in sorted(set(names.values()))}
    step("modules", modules)
    scene = bpy.context.scene
    def do_import():
        r = bpy.ops.scan_changes.import_pair(source="3RSCAN", root=demo,
                                              rescan_id=RESCAN)
        check(r == {"FINISHED"}, f"import returned {r}")
        s = scene.scan_changes
        check(s.reference is not None and s.rescan is not None, "no scans set")
        out["vertices"] = [len(s.reference.data.vertices), len(s.rescan.data.vertices)]
    step("import", do_import)
    def detect():
        # What the Detect button does in the UI (the operator's modal code, minus the
        # window event loop a background Blender lacks): the pipeline, Cycles included, in
        # a background process, a timer polling it every 0.1 s, the result applied at the
        # end. Each main-thread stretch is timed.
        from bl_ext.user_default.scan_changes.addon.ui.detection_run import BackgroundRun, DetectionRun
        s = scene.scan_changes
        s.renderer, s.pose_source = "cycles", "SCAN"
        t0 = time.perf_counter()
        run = DetectionRun(bpy.context)
        start = time.perf_counter() - t0
        bg, ticks = BackgroundRun(run).start(), []
        while True:
            t0 = time.perf_counter()
            state = bg.tick()
            ticks.append(time.perf_counter() - t0)
            if state != "running":
                break
            time.sleep(0.1)
        check(state == "done", f"{state}: {bg.error!r}")
        t0 = time.perf_counter()
        run.finish(bpy.context)
        finish = time.perf_counter() - t0
        out["block_ms"] = {"start": round(1000 * start), "tick": round(1000 * max(ticks)),
                           "finish": round(1000 * finish)}
        out["changes"] = len(s.results)
        check(len(s.results) >= 1, "no changes found")
    step("detect", detect)
    def export():
        from bl_ext.user_default.scan_changes.addon.blender.scene_results import change_objects
        objs = change_objects(scene)
        # Users hide and exclude things: the export must not care.
        lc = next(c for c in bpy.context.view_layer.layer_collection.children
                  if c.collection.name.startswith("Changes"))
        for child in lc.children:
            if child.collection.objects:
                child.exclude = True
                break
        shown = [o for o in objs if o.name in bpy.context.view_layer.objects]
        if shown:
            shown[0].hide_set(True)
        d = os.path.join(work, "export")
        r = bpy.ops.scan_changes.export(directory=d, combined=False)
        check(r == {"FINISHED"}, f"export returned {r}")
        files = sorted(f for f in os.listdir(d) if f.endswith(".glb"))
        # One GLB per object the Confidence slider shows (listed), whatever the user hid.
        listed = [o for o in objs if o.get("listed", True)]
        check(len(listed) >= 1, "no listed change object")
        check(len(files) == len(listed), f"{len(files)} files for {len(listed)} listed objects")
        out["glb"] = len(files)
    step("export", export)
    def cli():
        # `blender -c scan_changes detect ...` calls this entry point (registered on enable).
        from bl_ext.user_default.scan_changes.addon import cli as command
        from bl_ext.user_default.scan_changes.addon.ui import _cli
        check(len(_cli) == 1, "the command line is not registered")
        d = os.path.join(work, "cli")
        rc = command.main(["detect", "--3rscan", demo, "--rescan", RESCAN, "--out", d])
        check(rc == 0, f"exit code {rc}")
        out["cli_glb"] = len(os.listdir(os.path.join(d, "objects")))
        check(os.path.getsize(os.path.join(d, "report.png")) > 1000, "no report.png")
    step("cli", cli)
    def clear():
        r = bpy.ops.scan_changes.clear()
        check(r == {"FINISHED"}, f"clear returned {r}")
        check(not any(c.name.startswith("Changes") for c in bpy.data.collections), "left a collection")
        check(len(scene.scan_changes.results) == 0, "left results")
    step("clear", clear)
    out["ok"] = True
    print("MATRIX " + json.dumps(out), flush=True)
""")


def log(msg: str) -> None:
    print(f"[matrix] {msg}", flush=True)


def find_python(version: str) -> str:
    """The interpreter for ``version``: ``$PYTHON`` / ``python3.11`` for 3.11;
    ``$PYTHON313``, pyenv's 3.13.0 (or another 3.13) or ``python3.13`` for 3.13."""
    if version == "3.11":
        return os.environ.get("PYTHON", "python3.11")
    tried = []
    if os.environ.get("PYTHON313"):
        tried.append(os.environ["PYTHON313"])
    roots = []
    try:
        roots.append(subprocess.run(["pyenv", "root"], capture_output=True, text=True, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        pass
    roots.append(os.path.expanduser("~/.pyenv"))
    for r in roots:
        tried.append(os.path.join(r, "versions", PYENV_313, "bin", "python3.13"))
        tried += sorted(glob.glob(os.path.join(r, "versions", "3.13.*", "bin", "python3.13")))
    if shutil.which("python3.13"):
        tried.append(shutil.which("python3.13"))
    tried = list(dict.fromkeys(tried))
    for exe in tried:
        if os.path.isfile(exe) and os.access(exe, os.X_OK):
            return exe
    raise SystemExit(
        "extension_matrix: Python 3.13 is needed for the bpy 5.2/5.3 environments (Blender "
        f"5.1+ embeds CPython 3.13) and none was found (tried: {', '.join(tried) or 'nothing'}). "
        f"Install it with `pyenv install {PYENV_313}` or set PYTHON313=/path/to/python3.13."
    )


def clean_venv(env: Env) -> Path:
    """``out/matrix/<env.name>`` with only the bpy wheel and the NumPy; made once."""
    venv = WORK / env.name
    python = venv / "bin" / "python"
    stamp = venv / ".installed"
    if not stamp.is_file():
        log(f"creating {venv} (bpy=={env.bpy}, numpy {env.numpy or 'as pip picks'})")
        subprocess.run([find_python(env.python), "-m", "venv", "--clear", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--upgrade", "pip"], check=True)
        subprocess.run(
            [
                str(python),
                "-m",
                "pip",
                "install",
                "--quiet",
                f"bpy=={env.bpy}",
                *([f"numpy=={env.numpy}"] if env.numpy else []),
            ],
            check=True,
        )
        stamp.touch()
    return python


def build_zip() -> Path:
    """The real linux-x64 zip with its cp311 and cp313 wheels (rebuilt each run: the
    wheels folder keeps the downloads and the wheel built from source)."""
    dist = WORK / "dist"
    zips = build_extension.build(
        dist, with_wheels=True, platforms=["linux-x64"], wheels_dir=build_extension.ROOT / "wheels"
    )
    (z,) = [z for z in zips if "linux_x64" in z.name]
    log(f"built {z.name} ({z.stat().st_size / 1e6:.0f} MB)")
    return z


def run_env(env: Env, zip_path: Path) -> dict:
    python = clean_venv(env)
    with tempfile.TemporaryDirectory(prefix=f"scan_changes_matrix_{env.name}_") as tmp:
        tmp = Path(tmp)
        (tmp / "user").mkdir()
        driver = tmp / "driver.py"
        driver.write_text(DRIVER)
        penv = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
        penv.update(BLENDER_USER_RESOURCES=str(tmp / "user"), PYTHONNOUSERSITE="1")
        t0 = time.perf_counter()
        proc = subprocess.run(
            [str(python), "-I", str(driver), str(zip_path), str(ROOT / "assets" / "demo"), str(tmp)],
            capture_output=True,
            text=True,
            env=penv,
            cwd=tmp,
            timeout=1800,
        )
        wall = time.perf_counter() - t0
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("MATRIX ")), None)
    if line is None:
        return {
            "error": f"driver exited {proc.returncode}: " + (proc.stderr.strip().splitlines() or ["no output"])[-1],
            "wall": wall,
            "log": proc.stdout[-2000:] + proc.stderr[-4000:],
        }
    out = json.loads(line[len("MATRIX ") :])
    out["wall"] = wall
    if "error" in out:
        out["log"] = proc.stdout[-2000:] + proc.stderr[-4000:]
    elif env.numpy is None and not out["numpy"].startswith("2."):
        out["error"] = f"pip gave numpy {out['numpy']}, not NumPy 2: this row tests nothing new"
        out.pop("ok", None)
    return out


def format_line(env: Env, r: dict) -> str:
    steps = ", ".join(f"{k} {v} s" for k, v in r.get("steps", {}).items())
    numpy = r.get("numpy", env.numpy or "pip's")
    label = f"bpy {env.bpy}, Python {env.python}, NumPy {numpy}" + ("" if env.numpy else " (pip)")
    if r.get("ok"):
        b = r["block_ms"]
        return (
            f"| {label} (Blender {r['blender']}) | pass | {steps} | "
            f"{b['start']} / {b['tick']} / {b['finish']} | "
            f"UI: {r['changes']} changes, {r['glb']} GLB; CLI: {r['cli_glb']} GLB |"
        )
    return f"| {label} | FAIL | {steps} | | {r.get('error', '?')} |"


def write_readme(path: Path, lines: list) -> None:
    from headless.readme_blocks import write_between_markers

    table = "\n".join(
        [
            "| Blender | result | seconds per step | main-thread ms: start / longest tick / apply | output |",
            "|---|---|---|---|---|",
            *lines,
        ]
    )
    write_between_markers(path, "extension-matrix", table)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--versions", default=",".join(VERSIONS), help="bpy versions whose environments run (default: all six)"
    )
    ap.add_argument(
        "--readme",
        default="",
        help="write the table between the extension-matrix markers of this file (docs/extension.md)",
    )
    args = ap.parse_args(argv)
    wanted = {v.strip() for v in args.versions.split(",") if v.strip()}
    envs = [e for e in ENVIRONMENTS if e.bpy in wanted]
    if not envs:
        log(f"no environment for {args.versions}; choose from {', '.join(VERSIONS)}")
        return 2
    for e in envs:  # fail before any work when an interpreter is missing
        find_python(e.python)
    WORK.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    t0 = time.perf_counter()
    zip_path = build_zip()
    log(f"zip ready in {time.perf_counter() - t0:.0f} s")
    lines, failed = [], []
    for env in envs:
        t0 = time.perf_counter()
        r = run_env(env, zip_path)
        line = format_line(env, r)
        print(line, flush=True)
        log(f"{env.name}: {time.perf_counter() - t0:.0f} s (venv included); wheels {r.get('wheels', {})}")
        if not r.get("ok"):
            failed.append(env.name)
            print(r.get("log", ""), file=sys.stderr)
        lines.append(line)
    log(f"matrix done in {time.perf_counter() - t_all:.0f} s")
    if args.readme:
        write_readme(Path(args.readme), lines)
    if failed:
        log(f"FAILED on {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
