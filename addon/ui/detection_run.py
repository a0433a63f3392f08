"""One Detect changes run inside Blender, independent of how it is driven.

:class:`DetectionRun` reads the two scan objects, builds the pipeline's
:class:`~..core.pipeline.Detection` and advances its ``steps()`` generator one yield at a
time (:meth:`DetectionRun.step`). Nothing in the scene changes until :meth:`finish`
writes the results; :meth:`cancel` closes the generator (the pipeline's renderers clean
up their temporary scenes), leaving the file exactly as it was.

The operator drives it blocking on the main thread (background mode, scripts) or, in the
UI, through :class:`BackgroundRun`: the whole pipeline, Cycles included, runs in a
background process (a worker thread would not do: compiled stages hold the GIL for
seconds and Cycles renders only on the main thread), and the modal timer only polls the
progress and applies the result at the end.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import tempfile
import threading
import time

import bpy
import numpy as np

from ..blender.mesh import read_mesh, scan_from_raw
from ..blender.scene_results import apply_result, original_colors_active, prepare_result, source_arrays
from ..core.errors import InputError
from ..core.pipeline import STAGES, Detection, DetectParams
from .preferences import get_preferences
from .properties import PARAM_FIELDS

# The pose sources of the panel, as DetectParams.viewpoints.
_VIEWPOINTS = {"SCAN": "frames", "FILE": "frames", "AUTO": "auto", "BOTH": "both"}


def params_from_settings(settings, prefs=None) -> DetectParams:
    """DetectParams from the panel's settings and the add-on preferences."""
    params = DetectParams(**{k: getattr(settings, k) for k in PARAM_FIELDS})
    params.viewpoints = _VIEWPOINTS[settings.pose_source]
    if prefs is not None:
        params.cache_dir = bpy.path.abspath(prefs.cache_dir) if prefs.cache_dir else ""
    if params.segmenter == "sam":
        enc = bpy.path.abspath(prefs.sam_encoder) if prefs is not None and prefs.sam_encoder else ""
        dec = bpy.path.abspath(prefs.sam_decoder) if prefs is not None and prefs.sam_decoder else ""
        if not (enc and dec):
            raise InputError(
                None,
                "the SAM segmenter needs its encoder and decoder ONNX files: "
                "set them in Preferences > Add-ons > Scan Changes",
            )
        params.sam_encoder, params.sam_decoder = enc, dec
    return params.validate(ui=True)  # messages name the panel's labels, not the flags


def _frames_from_file(path: str, rescan_obj):
    """Frames of a frames.json (poses in the rescan mesh's own coordinates) in world space."""
    from ..core.io_3rscan import read_frames_json

    if not path:
        raise InputError(None, "choose a frames.json file, or another pose source")
    frames = read_frames_json(bpy.path.abspath(path))
    return frames.transformed(np.array(rescan_obj.matrix_world, dtype=np.float64))


class DetectionRun:
    """A detection on the scene's reference and rescan objects.

    Parameters
    ----------
    context : bpy.types.Context
        Its scene's ``scan_changes`` settings name the objects and parameters.

    Raises
    ------
    InputError
        When the objects or the parameters are not usable (nothing has changed then).
    """

    def __init__(self, context):
        settings = context.scene.scan_changes
        ref_obj, res_obj = settings.reference, settings.rescan
        if ref_obj is None or res_obj is None:
            raise InputError(None, "choose a reference and a rescan mesh object first")
        if ref_obj == res_obj:
            raise InputError(None, "the reference and the rescan must be two different objects")
        for name, obj in (("reference", ref_obj), ("rescan", res_obj)):
            if obj.mode == "EDIT":  # the mesh as edited so far, not as it was before
                obj.update_from_editmode()
            if obj.type != "MESH" or len(obj.data.vertices) == 0 or len(obj.data.polygons) == 0:
                raise InputError(None, f"the {name} {obj.name!r} is not a mesh with faces")
        self.params = params_from_settings(settings, get_preferences(context))
        self.scene_name = context.scene.name
        self.object_names = {"reference": ref_obj.name, "rescan": res_obj.name}
        self.vertex_counts = {"reference": len(ref_obj.data.vertices), "rescan": len(res_obj.data.vertices)}
        # Only bulk copies here (milliseconds); the Scans are built by build(), which the
        # UI runs on its worker thread.
        self._raw = {}
        for name, obj in (("reference", ref_obj), ("rescan", res_obj)):
            # Read the scan's own colours even while an earlier result's colours show.
            with original_colors_active(obj):
                self._raw[name] = read_mesh(obj)
        self._file_frames = None
        if settings.pose_source == "FILE":
            self._file_frames = _frames_from_file(settings.frames_path, res_obj)
        self.messages: list = []
        if settings.pose_source in ("SCAN", "BOTH") and self._raw["rescan"]["frames"] is None:
            self.messages.append(f"{res_obj.name!r} has no frames: using automatic viewpoints")
        # For writing the result later without reading the meshes again.
        self._arrays = {name: source_arrays(obj.data) for name, obj in (("reference", ref_obj), ("rescan", res_obj))}
        self.prepared = None
        self.detection = None
        self._steps = None
        self.stage, self.fraction = "start", 0.0
        self.started = time.perf_counter()
        self.done = False

    def build(self) -> Detection:
        """The Scans and the pipeline's Detection (numpy only: any thread)."""
        if self.detection is None:
            scans = {name: scan_from_raw(raw, scan_id=raw["name"], world=True) for name, raw in self._raw.items()}
            if self._file_frames is not None:
                scans["rescan"].frames = self._file_frames
            self._colors = {name: scan.colors for name, scan in scans.items()}
            self.detection = Detection(scans["reference"], scans["rescan"], self.params, log=self.messages.append)
            self._steps = self.detection.steps()
        return self.detection

    @property
    def progress(self) -> float:
        """Overall progress in [0, 1] (stage index in the pipeline's own
        :data:`~..core.pipeline.STAGES`, "check" included, plus the fraction within it)."""
        if self.done:
            return 1.0
        k = STAGES.index(self.stage) if self.stage in STAGES else 0
        return min(1.0, (k + float(self.fraction)) / len(STAGES))

    def step(self) -> bool:
        """Advance the pipeline by one yield; False once it has finished."""
        if self.done:
            return False
        self.build()
        try:
            self.stage, self.fraction = next(self._steps)
        except StopIteration:
            self.done = True
        return not self.done

    def cancel(self) -> None:
        """Stop the pipeline (its generator runs its cleanup); the scene stays as it was."""
        if self._steps is not None:
            self._steps.close()
        self.done = True

    @property
    def shown(self):
        """The result as the scene shows it: its listed objects (``changes.json`` keeps all)."""
        return self.detection.result.listed_only()

    def prepare(self) -> None:
        """The numpy half of :meth:`finish` (colours, cut meshes), for a worker thread."""
        self.prepared = prepare_result(self.detection.result, self._arrays, self._colors)

    def finish(self, context) -> dict:
        """Write the results into the scene and the results list; returns id -> object.

        Every detection is written, the unlisted ones hidden, at the run's
        ``min_confidence`` (the panel's slider when the run started): the scene shows what
        ``changes.json`` lists, and the slider filters it afterwards (:func:`show_confidence`).
        """
        if self.detection is None or self.detection.result is None:
            raise RuntimeError("the detection has not finished")
        scene = bpy.data.scenes.get(self.scene_name) or context.scene
        objs = {}
        for name, obj_name in self.object_names.items():
            obj = bpy.data.objects.get(obj_name)
            if obj is None or obj.type != "MESH" or len(obj.data.vertices) != self.vertex_counts[name]:
                raise InputError(None, f"the {name} {obj_name!r} was deleted or edited during the run")
            objs[name] = obj
        made = apply_result(
            self.detection.result,
            objs["reference"],
            objs["rescan"],
            scene,
            prepared=self.prepared,
            threshold=self.params.min_confidence,
        )
        settings = scene.scan_changes
        settings.run_seconds = time.perf_counter() - self.started
        fill_results_list(scene)
        settings.results_index = -1
        return made

    def summary(self) -> str:
        result = self.detection.result if self.detection is not None else None
        if result is None:
            return summary_text(0, [], time.perf_counter() - self.started)
        return summary_text(
            len(result.objects), [o.type for o in result.listed_only().objects], time.perf_counter() - self.started
        )


def summary_text(n_total: int, shown_types: list, seconds: float = 0.0) -> str:
    """The panel's summary line: how many changes show of how many, by type (the shown
    types: a move split by the threshold counts as added / removed), and the run's time."""
    counts = {t: sum(typ == t for typ in shown_types) for t in ("added", "removed", "moved")}
    text = (
        f"{len(shown_types)} of {n_total} changes shown ({counts['added']} added, "
        f"{counts['removed']} removed, {counts['moved']} moved)"
    )
    return text + (f" in {seconds:.1f} s" if seconds > 0 else "")


def fill_results_list(scene) -> None:
    """The results list (and summary) of ``scene`` from its change objects: one row per
    detection, ``listed`` as shown (the list hides the others), types as shown. Rows are
    updated in place while the changes are the same ones (the active row stays)."""
    from ..blender.scene_results import LISTED_PROP, change_objects

    settings = scene.scan_changes
    objs = change_objects(scene)
    if [item.change_id for item in settings.results] != [int(o["change_id"]) for o in objs]:
        settings.results.clear()
        for _ in objs:
            settings.results.add()
        settings.results_index = -1
    for item, obj in zip(settings.results, objs):
        item.change_id, item.change_type, item.scan = int(obj["change_id"]), str(obj["type"]), str(obj["scan"])
        item.n_vertices = int(obj["n_vertices"])
        item.size = tuple(np.asarray(obj["bbox_max"], float) - np.asarray(obj["bbox_min"], float))
        item.score = float(obj["score"])
        item.listed = bool(obj.get(LISTED_PROP, True))
        if item.object != obj:
            item.object = obj
    settings.summary = summary_text(
        len(objs), [i.change_type for i in settings.results if i.listed], settings.run_seconds
    )


def show_confidence(scene, threshold: float) -> bool:
    """The confidence slider's work, no run: ``scene``'s result shown at ``threshold``
    (:func:`~..blender.scene_results.filter_results`: scan colours and labels, the change
    objects' visibility and collections) and its results list filtered. False when there
    is nothing to filter or the scans no longer fit the result (said on the console: a
    slider cannot report)."""
    from ..blender.scene_results import filter_results, results_collection

    if results_collection(scene) is None:
        return False
    try:
        filter_results(threshold, scene)
    except InputError as e:
        print(f"Scan Changes: the results cannot be filtered: {e}", flush=True)
        return False
    fill_results_list(scene)
    return True


# The child's script, written as DIR/child.py and run as ``blender -b --factory-startup
# --python-exit-code 1 -P DIR/child.py -- ROOT PACKAGE DIR`` or ``python DIR/child.py --
# ROOT PACKAGE DIR``. It loads the add-on's folder ROOT under the parent's package name
# (pickled classes resolve on both sides), registers the Cycles renderer and runs the job
# in DIR.
_CHILD = r"""
import importlib, importlib.util, os, sys, types
root, name, folder = sys.argv[sys.argv.index("--") + 1:][:3]
for p in os.environ.get("SCAN_CHANGES_SYS_PATH", "").split(os.pathsep):
    if p and p not in sys.path:
        sys.path.append(p)  # Blender's numpy and the extension's bundled wheels
try:  # bpy first: it sets up its own "bl_ext" package, which must not be shadowed
    import bpy  # noqa: F401
except ImportError:
    pass
if name:
    parts = name.split(".")
    for i in range(1, len(parts)):
        mod = types.ModuleType(".".join(parts[:i]))
        mod.__path__ = []
        sys.modules.setdefault(mod.__name__, mod)
    spec = importlib.util.spec_from_file_location(
        name, os.path.join(root, "__init__.py"), submodule_search_locations=[root])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[name] = pkg
    spec.loader.exec_module(pkg)
    prefix = name + "."
else:
    sys.path.insert(0, root)
    prefix = ""
importlib.import_module(prefix + "addon.blender").register_renderers()
sys.exit(importlib.import_module(prefix + "addon.core.remote").serve(folder))
"""
CHILD_SCRIPT = "child.py"
#: Environment variable naming the Blender executable the background run starts, instead
#: of the running Blender's own (``bpy.app.binary_path``, empty in the ``bpy`` module).
BLENDER_ENV = "SCAN_CHANGES_BLENDER"
_ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
_PACKAGE = __name__[: -len(".addon.ui.detection_run")] if __name__.endswith(".addon.ui.detection_run") else ""


def blender_executable() -> str:
    """The Blender binary the background run starts: the file named by
    :data:`BLENDER_ENV` when it is set, else the running Blender's own; "" where there is
    none (the ``bpy`` module: the child is this Python then).

    Raises
    ------
    InputError
        :data:`BLENDER_ENV` names no file.
    """
    override = os.environ.get(BLENDER_ENV, "")
    if override:
        if not os.path.isfile(override):
            raise InputError(
                override,
                f"is not a file; {BLENDER_ENV} must name the Blender executable for background runs (or be unset)",
            )
        return override
    blender = bpy.app.binary_path
    return blender if blender and os.path.isfile(blender) else ""


def child_command(folder: str) -> list:
    """The background process of a run (writes its script into ``folder``): a background
    Blender where there is a binary (:func:`blender_executable`), else this Python (the
    ``bpy`` module)."""
    script = os.path.join(folder, CHILD_SCRIPT)
    with open(script, "w", encoding="utf-8") as f:
        f.write(_CHILD)
    args = ["--", _ROOT, _PACKAGE, folder]
    blender = blender_executable()
    if blender:
        return [blender, "-b", "--factory-startup", "--python-exit-code", "1", "-P", script, *args]
    return [sys.executable, script, *args]


def popen_kwargs(windows: bool | None = None) -> dict:
    """Popen's arguments that give the child its own process group, as Blender's own
    extension jobs do: Ctrl-C in the terminal that started Blender does not reach it (the
    parent kills it on cancel). ``windows``: the platform (this one's by default)."""
    if windows is None:
        windows = os.name == "nt"
    if windows:
        return {"creationflags": getattr(subprocess, "CREATE_NEW_PROCESS_GROUP", 0x00000200)}
    return {"start_new_session": True}


class BackgroundRun:
    """A :class:`DetectionRun` whose pipeline runs in a background process.

    A worker thread writes the job (the scans as read at the start, the parameters),
    starts the process (:func:`child_command`, :mod:`..core.remote`), relays its progress
    and log lines into :attr:`run` and reads its result. The main thread calls
    :meth:`tick` from the modal timer, which only looks at the worker: ``"running"``,
    ``"done"`` (the result is ready for :meth:`DetectionRun.finish`), ``"failed"``
    (:attr:`error` says why) or ``"cancelled"``. :meth:`cancel` returns at once and kills
    the process; the scene stays as it was.
    """

    active = None  # the run in progress in this Blender session (one at a time)

    def __init__(self, run: DetectionRun):
        self.run = run
        self.error: BaseException | None = None
        self.cancel_reason = ""
        self._stop = threading.Event()
        self._proc = None
        self.thread = threading.Thread(target=self._work, name="scan_changes detect", daemon=True)

    def start(self) -> "BackgroundRun":
        type(self).active = self
        self.thread.start()
        return self

    def _work(self) -> None:
        from ..core import remote

        with tempfile.TemporaryDirectory(prefix="scan_changes_run_") as folder:
            try:
                det = self.run.build()
                with open(os.path.join(folder, remote.JOB), "wb") as f:
                    pickle.dump(
                        {"reference": det.reference, "rescan": det.rescan, "params": det.params},
                        f,
                        protocol=pickle.HIGHEST_PROTOCOL,
                    )
                env = {**os.environ, "SCAN_CHANGES_SYS_PATH": os.pathsep.join(p for p in sys.path if p)}
                if self._stop.is_set():
                    return
                self._proc = proc = subprocess.Popen(
                    child_command(folder),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    env=env,
                    text=True,
                    encoding="utf-8",
                    errors="replace",
                    **popen_kwargs(),
                )
                if self._stop.is_set():
                    proc.kill()
                self._relay(proc, folder)
            except BaseException as e:  # noqa: BLE001 - reported by the main thread
                if not self._stop.is_set():
                    self.error = e
            finally:
                if self._proc is not None:
                    self._proc.kill()
                    self._proc.wait()
                    self._proc.stdout.close()

    def _relay(self, proc, folder: str) -> None:
        from ..core import remote

        for line in proc.stdout:
            msg = remote.read_message(line)
            if msg is None:
                continue
            kind, fields = msg
            if kind == "progress":
                self.run.stage, self.run.fraction = fields[0], float(fields[1])
            elif kind == "log":
                self.run.messages.append(json.loads(fields[0]))
            elif kind == "input_error":
                raise InputError(*json.loads(fields[0]))
            elif kind == "failed":
                raise RuntimeError("the detection process failed:\n" + json.loads(fields[0]))
            elif kind == "result":
                with open(os.path.join(folder, remote.RESULT), "rb") as f:
                    det = self.run.detection
                    det.result, det.timings = pickle.load(f)
                self.run.prepare()  # here, so the main thread only writes
                self.run.done = True
                return
        if not self._stop.is_set():
            raise RuntimeError(f"the detection process ended without a result (exit code {proc.wait()})")

    @property
    def cancelled(self) -> bool:
        return self._stop.is_set()

    def tick(self) -> str:
        """The run's state; never blocks (the modal timer's whole work while running)."""
        if self._stop.is_set():
            return "cancelled"
        if self.thread.is_alive():
            return "running"
        self._release()
        return "failed" if self.error is not None else "done"

    def cancel(self, reason: str = "cancelled") -> None:
        """Stop the run (main thread): the process is killed, nothing is applied."""
        if not self._stop.is_set():
            self.cancel_reason = reason
            self._stop.set()
            if self._proc is not None:
                self._proc.kill()
        self._release()

    def _release(self) -> None:
        if type(self).active is self:
            type(self).active = None

    @classmethod
    def busy(cls) -> bool:
        """A run is active, or a cancelled one's worker has not stopped yet."""
        return any(t.name == "scan_changes detect" and t.is_alive() for t in threading.enumerate())


def cancel_active_run(reason: str) -> None:
    """Undo, redo or loading a file during a run: cancel it first (main thread)."""
    if BackgroundRun.active is not None:
        BackgroundRun.active.cancel(reason)
