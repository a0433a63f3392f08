"""Calls from a worker thread that must run on Blender's main thread.

bpy is not thread-safe: the thread that talks to a detection's worker process (so the UI
never freezes) hands each bpy step it asks for (building the Cycles render scene, one
render, removing the scene) to :data:`CALLS`, and the modal operator's timer runs them
with :meth:`serve` between UI events. :meth:`MainThreadCalls.cancel` (Esc, undo, file load) makes every
waiting and later call raise :class:`Cancelled`, so the worker unwinds at once.
"""
from __future__ import annotations

import queue
import threading
import time


class Cancelled(Exception):
    """The run was cancelled while the worker waited for the main thread."""


def on_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


class MainThreadCalls:
    """A queue of function calls the worker waits on and the main thread runs."""

    def __init__(self):
        self._queue: queue.Queue = queue.Queue()
        self._cancelled = threading.Event()
        self._live: list = []  # objects holding bpy data (renderers) to close on cancel

    def reset(self) -> None:
        """Before a run: forget an earlier cancel and drop stale calls."""
        self._cancelled.clear()
        self._drain()

    @property
    def cancelled(self) -> bool:
        return self._cancelled.is_set()

    def call(self, fn, *args):
        """Run ``fn(*args)`` on the main thread and return its value (worker side).

        On the main thread itself it simply calls ``fn``. Raises :class:`Cancelled` once
        :meth:`cancel` was called; re-raises what ``fn`` raised.
        """
        if on_main_thread():
            return fn(*args)
        if self._cancelled.is_set():
            raise Cancelled()
        box: dict = {}
        done = threading.Event()
        self._queue.put((fn, args, box, done))
        while not done.wait(0.05):
            if self._cancelled.is_set():
                raise Cancelled()
        if "error" in box:
            raise box["error"]
        return box["value"]

    def serve(self, budget: float = 0.05) -> int:
        """Run queued calls on the main thread until ``budget`` seconds have passed (at
        least the first one); returns how many ran."""
        t_end = time.perf_counter() + budget
        n = 0
        while n == 0 or time.perf_counter() < t_end:
            try:
                fn, args, box, done = self._queue.get_nowait()
            except queue.Empty:
                break
            try:
                box["value"] = fn(*args)
            except BaseException as e:  # noqa: BLE001 - handed to the waiting worker
                box["error"] = e
            done.set()
            n += 1
        return n

    def cancel(self) -> None:
        """Fail every waiting and later call with :class:`Cancelled` and close what the
        run holds in bpy (its render scenes) now, on the main thread."""
        self._cancelled.set()
        self._drain()
        while self._live:
            self._live.pop().close()

    def open(self, factory, *args):
        """``factory(*args)`` on the main thread, kept to be closed on cancel; returns it."""
        return self.call(self._open, factory, *args)

    def close(self, obj) -> None:
        """Close ``obj`` (from :meth:`open`) on the main thread unless cancel() did."""
        try:
            self.call(self._close, obj)
        except Cancelled:
            pass

    def _open(self, factory, *args):
        obj = factory(*args)
        self._live.append(obj)
        return obj

    def _close(self, obj) -> None:
        if obj in self._live:  # not closed by cancel() already
            self._live.remove(obj)
            obj.close()

    def _drain(self) -> None:
        while True:
            try:
                _, _, box, done = self._queue.get_nowait()
            except queue.Empty:
                return
            box["error"] = Cancelled()
            done.set()


CALLS = MainThreadCalls()

