"""``make test-extension``: the extension as users get it, in every Blender it claims.

For each Blender version of :data:`VERSIONS` (the ``bpy`` wheel from PyPI, Python 3.11):

1. a clean venv ``out/matrix/bpy-<version>`` holding only that wheel, what pip pulls in for
   it, and the NumPy Blender bundles (:data:`BLENDER_NUMPY`); made once and reused (pip's
   cache keeps the downloads);
2. the real extension zip with its bundled wheels (``headless/build_extension.py``,
   linux-x64), built once from the development venv;
3. a fresh Blender user folder (``BLENDER_USER_RESOURCES``), the zip installed with
   Blender's own installer (``bpy.ops.extensions.package_install_files``) and enabled;
4. on the demo pair: import (3RScan layout) -> Detect changes (Cycles, the scan's frames;
   driven as the UI drives it, the main thread's longest stretches timed)
   -> export glTF (one result collection excluded from the view layer, one object hidden)
   -> the ``blender -c scan_changes detect`` command's entry point -> clear, each checked.

The driver runs in the clean venv from a temporary folder, so neither the repository nor
the development venv is importable there. Prints one line per version; ``--readme
README.md`` writes them between the ``extension-matrix`` markers. Exit code 1 when a
version fails.

Usage::

    .venv/bin/python headless/extension_matrix.py [--versions 4.2.23,4.5.18,5.0.1]
                                                  [--readme README.md]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from headless import build_extension  # noqa: E402

VERSIONS = ("4.2.23", "4.5.18", "5.0.1")  # the newest 4.2 LTS, 4.5 LTS and 5.0 on PyPI
# The NumPy every Blender from 4.2 to 5.0 bundles (its build_environment/versions.cmake).
# The bpy 4.2 wheels on PyPI leave numpy unpinned, so pip alone would bring NumPy 2, which
# no Blender 4.2 has; 4.5 and 5.0 pin numpy<2 themselves.
BLENDER_NUMPY = "1.26.4"
WORK = ROOT / "out" / "matrix"
PYTHON = os.environ.get("PYTHON", "python3.11")

DRIVER = textwrap.dedent(r'''
    import json, os, sys, time, traceback
    import bpy
    zip_path, demo, work = sys.argv[1:4]
    RESCAN = "e25ba4c4-b70f-7fb9-532a-9b4f0cd51606"
    out = {"blender": bpy.app.version_string, "steps": {}}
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
        from bl_ext.user_default.scan_changes.addon.ui.run import BackgroundRun, DetectionRun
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
        from bl_ext.user_default.scan_changes.addon.blender.results import change_objects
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
        check(len(files) == len(objs), f"{len(files)} files for {len(objs)} objects")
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
''')


def log(msg: str) -> None:
    print(f"[matrix] {msg}", flush=True)


def clean_venv(version: str) -> Path:
    """``out/matrix/bpy-<version>`` with only the bpy wheel; made once, then reused."""
    venv = WORK / f"bpy-{version}"
    python = venv / "bin" / "python"
    stamp = venv / f".installed-numpy-{BLENDER_NUMPY}"
    if not stamp.is_file():
        log(f"creating {venv} (bpy=={version})")
        if not python.is_file():
            subprocess.run([PYTHON, "-m", "venv", str(venv)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--upgrade", "pip"],
                       check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", f"bpy=={version}",
                        f"numpy=={BLENDER_NUMPY}"], check=True)
        stamp.touch()
    return python


def build_zip() -> Path:
    """The real linux-x64 zip with its wheels (rebuilt each run: it is quick)."""
    dist = WORK / "dist"
    zips = build_extension.build(dist, with_wheels=True, platforms=["linux-x64"],
                                 wheels_dir=build_extension.ROOT / "wheels")
    (z,) = [z for z in zips if "linux_x64" in z.name]
    log(f"built {z.name} ({z.stat().st_size / 1e6:.0f} MB)")
    return z


def run_version(version: str, zip_path: Path) -> dict:
    python = clean_venv(version)
    with tempfile.TemporaryDirectory(prefix=f"scan_changes_matrix_{version}_") as tmp:
        tmp = Path(tmp)
        (tmp / "user").mkdir()
        driver = tmp / "driver.py"
        driver.write_text(DRIVER)
        env = {k: v for k, v in os.environ.items()
               if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
        env.update(BLENDER_USER_RESOURCES=str(tmp / "user"), PYTHONNOUSERSITE="1")
        t0 = time.perf_counter()
        proc = subprocess.run([str(python), "-I", str(driver), str(zip_path),
                               str(ROOT / "assets" / "demo"), str(tmp)],
                              capture_output=True, text=True, env=env, cwd=tmp, timeout=1800)
        wall = time.perf_counter() - t0
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("MATRIX ")), None)
    if line is None:
        return {"blender": version, "error": f"driver exited {proc.returncode}: "
                + (proc.stderr.strip().splitlines() or ["no output"])[-1], "wall": wall,
                "log": proc.stdout[-2000:] + proc.stderr[-4000:]}
    out = json.loads(line[len("MATRIX "):])
    out["wall"] = wall
    if "error" in out:
        out["log"] = proc.stdout[-2000:] + proc.stderr[-4000:]
    return out


def format_line(version: str, r: dict) -> str:
    steps = ", ".join(f"{k} {v} s" for k, v in r.get("steps", {}).items())
    if r.get("ok"):
        b = r["block_ms"]
        return (f"| bpy {version} (Blender {r['blender']}) | pass | {steps} | "
                f"{b['start']} / {b['tick']} / {b['finish']} | "
                f"UI: {r['changes']} changes, {r['glb']} GLB; CLI: {r['cli_glb']} GLB |")
    return f"| bpy {version} | FAIL | {steps} | | {r.get('error', '?')} |"


def write_readme(path: Path, lines: list) -> None:
    from headless.readme_blocks import write_between_markers

    table = "\n".join(["| Blender | result | seconds per step | main-thread ms: start / "
                       "longest tick / apply | output |", "|---|---|---|---|---|", *lines])
    write_between_markers(path, "extension-matrix", table)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--versions", default=",".join(VERSIONS))
    ap.add_argument("--readme", default="")
    args = ap.parse_args(argv)
    WORK.mkdir(parents=True, exist_ok=True)
    zip_path = build_zip()
    lines, failed = [], []
    for version in [v.strip() for v in args.versions.split(",") if v.strip()]:
        r = run_version(version, zip_path)
        line = format_line(version, r)
        print(line, flush=True)
        if not r.get("ok"):
            failed.append(version)
            print(r.get("log", ""), file=sys.stderr)
        lines.append(line)
    if args.readme:
        write_readme(Path(args.readme), lines)
    if failed:
        log(f"FAILED on {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
