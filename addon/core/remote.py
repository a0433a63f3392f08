"""A detection in a separate process, for Blender's UI.

Blender's UI runs on one thread, and a worker *thread* cannot keep it responsive: the
pipeline's compiled stages hold Python's GIL for seconds, and Cycles renders on the main
thread only (its first frame, with the scene sync, takes seconds). So the add-on runs the
whole detection, Cycles included, in a background process, as Blender's extension
manager runs its jobs: a background Blender (``blender -b``) where there is a Blender
binary, else the same Python with the ``bpy`` module. Blender's UI only polls.

Protocol, through a private folder DIR:

* parent -> child: ``DIR/job.pickle`` = ``{"reference": Scan, "rescan": Scan,
  "params": DetectParams}``;
* child -> parent, lines on stdout starting with :data:`PREFIX` (Blender prints other
  lines there too): ``progress STAGE FRACTION``, ``log JSON-TEXT``, ``input_error
  JSON-[path, problem]``, ``failed JSON-TRACEBACK``, and last ``result``, once
  ``DIR/result.pickle`` = ``(DetectionResult, timings)`` is written (atomically).

Killing the child cancels the run at once; nothing it computed is applied.
"""

from __future__ import annotations

import json
import os
import pickle
import sys
import traceback

from .errors import InputError

PREFIX = "SCANCHANGES\t"
JOB, RESULT = "job.pickle", "result.pickle"


def _send(*fields) -> None:
    sys.__stdout__.write(PREFIX + "\t".join(str(f) for f in fields) + "\n")
    sys.__stdout__.flush()


def serve(folder: str) -> int:
    """Run the job in ``folder`` and report on stdout (see the module docstring)."""
    from .pipeline import Detection

    try:
        with open(os.path.join(folder, JOB), "rb") as f:
            job = pickle.load(f)
        det = Detection(job["reference"], job["rescan"], job["params"], log=lambda m: _send("log", json.dumps(str(m))))
        for stage, fraction in det.steps():
            _send("progress", stage, float(fraction))
        tmp = os.path.join(folder, RESULT + ".tmp")
        with open(tmp, "wb") as f:
            pickle.dump((det.result, det.timings), f, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, os.path.join(folder, RESULT))
        _send("result")
    except InputError as e:
        _send("input_error", json.dumps([e.path, e.problem]))
    except Exception:  # noqa: BLE001 - reported to the parent, which shows it
        _send("failed", json.dumps(traceback.format_exc()))
    return 0


def read_message(line: str):
    """``(kind, fields)`` of one of the child's lines, or None for any other line."""
    if not line.startswith(PREFIX):
        return None
    kind, *rest = line.rstrip("\n").split("\t")[1:]
    return kind, rest
