"""A detection in a separate Python process, for Blender's UI.

Blender's UI runs on one thread, and a worker *thread* cannot keep it responsive: the
pipeline's compiled stages (supervoxels, cut pursuit, ...) hold Python's GIL for seconds.
So the add-on starts this module in a child process of the same Python (Blender's own
``sys.executable``, with Blender's ``sys.path`` so the bundled wheels import), much as
Blender's extension manager runs its jobs in a background process.

Protocol (pickles on the child's stdin / stdout; the child's own prints go to stderr):

* parent -> child, once: ``{"reference": Scan, "rescan": Scan, "params": DetectParams,
  "remote": [renderer names the parent renders, e.g. "cycles"]}``;
* child -> parent: ``("progress", stage, fraction)``, ``("log", text)``,
  ``("open", name, scan, intrinsics)`` / ``("render", key, pose)`` / ``("close", key)``
  (answered with ``("ok", value)`` or ``("error", text)``: the parent runs the bpy
  renderer on Blender's main thread), and last ``("result", DetectionResult, timings)``,
  ``("input_error", path, problem)`` or ``("failed", traceback text)``.

Killing the child cancels the run at once; nothing it computed is applied.
"""
from __future__ import annotations

import os
import pickle
import sys
import traceback

from .errors import InputError
from .rendering import Renderer, register_backend


class _Channel:
    def __init__(self, rfile, wfile):
        self.rfile, self.wfile = rfile, wfile

    def send(self, msg) -> None:
        pickle.dump(msg, self.wfile, protocol=pickle.HIGHEST_PROTOCOL)
        self.wfile.flush()

    def ask(self, msg):
        self.send(msg)
        kind, value = pickle.load(self.rfile)
        if kind == "input_error":
            raise InputError(*value)
        if kind != "ok":
            raise RuntimeError(f"the parent's renderer failed: {value}")
        return value


class RemoteRenderer(Renderer):
    """A renderer living in the parent process (Blender); every call is a round trip."""

    def __init__(self, channel: _Channel, name: str, scan, intrinsics):
        self.name = name
        self._channel = channel
        self._key = channel.ask(("open", name, scan, intrinsics))

    def render(self, pose_c2w):
        return self._channel.ask(("render", self._key, pose_c2w))

    def close(self) -> None:
        key, self._key = self._key, None
        if key is not None:
            self._channel.ask(("close", key))


def serve(rfile, wfile) -> int:
    """Run one job from ``rfile``, reporting on ``wfile`` (see the module docstring)."""
    from .pipeline import Detection

    channel = _Channel(rfile, wfile)
    try:
        job = pickle.load(rfile)
        for name in job.get("remote", []):
            register_backend(name, lambda scan, intr, name=name: RemoteRenderer(
                channel, name, scan, intr))
        det = Detection(job["reference"], job["rescan"], job["params"],
                        log=lambda m: channel.send(("log", str(m))))
        for stage, fraction in det.steps():
            channel.send(("progress", stage, float(fraction)))
        channel.send(("result", det.result, det.timings))
    except InputError as e:
        channel.send(("input_error", (e.path, e.problem)))
    except Exception:  # noqa: BLE001 - reported to the parent, which shows it
        channel.send(("failed", traceback.format_exc()))
    return 0


def main() -> int:
    """Child entry point: pickles on fd 0 / the original fd 1; stray prints to stderr."""
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # libraries that print must not corrupt the message stream
    sys.stdout = sys.stderr
    return serve(sys.stdin.buffer, out)
