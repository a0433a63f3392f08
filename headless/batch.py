"""Many scan pairs in one run: local worker processes, a Dask cluster, resumable, fault-tolerant.

Called by ``headless/run.py detect --3rscan ROOT --all --out OUT`` with::

    --workers N                  N local worker processes
    --scheduler tcp://HOST:PORT  the tasks go to an existing Dask distributed cluster
    --resume                     skip pairs whose outputs are complete and valid

Each task is one pair, a pure function of ``(root, rescan_id, params dict, out)``
(:func:`run_pair`): load the pair, run ``detect_one`` into ``OUT/<rescan_id>/`` (written
atomically by ``addon/core/output_folder.py``), return the pair's record. It runs anywhere the
repo, the venv, ROOT and OUT are reachable under the same paths.

How the pairs are run
---------------------
* ``workers == 1`` and no scheduler: in this process, one pair after the other.
* ``workers > 1``: a Dask ``LocalCluster(n_workers=N, processes=True,
  threads_per_worker=1)`` on loopback: N spawned processes (each imports bpy itself when
  it needs it) under nannies that restart a worker that dies. Dask rather than a
  ``ProcessPoolExecutor`` because its scheduler knows which task a dead worker held and
  reruns only that one (a broken process pool fails every task in flight), and because
  local and cluster runs then share one code path.
* ``scheduler``: the same tasks submitted to ``distributed.Client(address)``. Start the
  workers with the repo importable and one thread each, e.g.
  ``PYTHONPATH=/path/to/repo dask worker tcp://HOST:PORT --nthreads 1`` (a worker process
  runs one pair at a time anyway: bpy and the silenced stdout are per process).
  Every progress line comes from this process; the workers' stdout is silenced per pair.

Faults
------
* A worker killed mid-pair: Dask reschedules its task on another worker (the
  scheduler's ``allowed-failures``, default 3 deaths, then ``KilledWorker`` marks the pair
  failed). An internal exception is retried once (``retries=1`` on submit); bad input
  (:class:`InputError`) is not retried. A killed worker can leave its staging folder
  ``OUT/<id>/.scan-changes-staging-*`` behind: the batch removes those at its start and
  end. Run one batch per OUT at a time.
* SIGINT or SIGTERM: the local workers are shut down, leftovers swept, the summary
  written with ``"interrupted": true`` and the not-yet-run pairs ``pending``;
  ``KeyboardInterrupt`` is re-raised (run.py exits 130). A pair whose worker finished
  its atomic write before it stopped stays ``pending`` in the summary with a complete
  folder (``--resume`` skips it). Tasks already running on an external cluster may still
  finish; their writes are atomic.
* The output folder cannot be written (read-only, not a folder, disk full): the batch
  stops and raises one :class:`InputError` line (exit 2).

``OUT/batch_summary.json`` (rewritten atomically after every pair) holds every pair's
record (``status`` done / skipped / failed / pending, ``reason`` and ``error`` = input /
output / internal for failures, ``seconds``, ``objects`` and counts by type, ``worker``)
and totals. Exit status (:attr:`BatchSummary.exit_code`): 0 when every pair is done or
skipped, 1 when any failed with an internal error, else 2 when any failed on bad input.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import glob
import json
import os
import signal
import socket
import sys
import tempfile
import threading
import time
import traceback
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from addon.core.errors import InputError  # noqa: E402
from addon.core.output_folder import write_json_atomic  # noqa: E402
from addon.core.pipeline import DetectParams  # noqa: E402

SUMMARY_NAME = "batch_summary.json"
# Reruns of a task that raised an internal exception (worker deaths are counted apart,
# by the scheduler's allowed-failures).
RETRIES = 1
TYPES = ("added", "removed", "moved")
# errno values that mean "this folder cannot take our files", whatever the path.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS}

# One pair at a time per process: bpy's scene and the redirected stdout are process-wide,
# so a worker started with several threads must not run two pairs at once.
_PAIR_LOCK = threading.Lock()


def print_line(line: str) -> None:
    """The default progress sink: one line on stdout, flushed (logs see it at once)."""
    print(line, flush=True)


def add_batch_arguments(parser) -> None:
    """Add ``--workers N``, ``--scheduler tcp://HOST:PORT`` and ``--resume`` to ``parser``."""
    g = parser.add_argument_group("batch (with --all)")
    g.add_argument(
        "--workers",
        type=int,
        default=1,
        help="local worker processes (a Dask LocalCluster when > 1; default 1 = this process)",
    )
    g.add_argument(
        "--scheduler", default=None, help="address of a running Dask scheduler (tcp://HOST:PORT) to send the pairs to"
    )
    g.add_argument("--resume", action="store_true", help="skip pairs whose output folder is complete and valid")


# --------------------------------------------------------------------------- one pair


def run_pair(root: str, rescan_id: str, params: dict, out: str, force: bool = False) -> dict:
    """Detect the changes of one pair into ``OUT/<rescan_id>/``; the unit of work of a batch.

    Parameters
    ----------
    root : str, the 3RScan folder
    rescan_id : str
    params : dict, ``dataclasses.asdict(DetectParams)``
    out : str, the batch's output folder
    force : bool, write ``OUT/<rescan_id>/`` even when it holds files this tool did not
        write (they are kept; see ``addon.core.output_folder``)

    Returns
    -------
    dict
        ``rescan``, ``status`` ("done" or "failed"), ``seconds``, ``worker``
        ("host:pid"); when done ``objects`` and the counts ``added``/``removed``/``moved``;
        when failed ``error`` ("input", or "output" when OUT cannot be written) and
        ``reason`` (the one-line message). Internal errors are raised, so that the
        cluster can retry them.
    """
    _drop_inherited_blender_paths()
    from addon.core.io_3rscan import load_3rscan_pair, pair_fingerprint
    from headless.run import _reset_blender, detect_one

    record = {"rescan": rescan_id, "worker": f"{socket.gethostname()}:{os.getpid()}"}
    target = Path(out) / rescan_id
    t0 = time.perf_counter()
    with _PAIR_LOCK, _silenced_stdout():
        try:
            p = DetectParams(**params).validate()
            # Once an earlier pair loaded bpy (Cycles, the rendered report), start this
            # one from an empty Blender file, as a fresh process would.
            _reset_blender()
            summary = detect_one(
                load_3rscan_pair(root, rescan_id), p, target, force=force, inputs=pair_fingerprint(root, rescan_id)
            )
        except InputError as e:
            # atomic_dir names OUT itself when it cannot make its temporary folder there.
            where = None if e.path is None else os.path.abspath(e.path)
            kind = "output" if where in (os.path.abspath(out), os.path.abspath(target)) else "input"
            record.update(status="failed", error=kind, reason=str(e), objects=None)
        except OSError as e:
            if not _is_write_failure(e, Path(out)):
                raise
            record.update(
                status="failed",
                error="output",
                objects=None,
                reason=f"{target}: cannot write the outputs ({e.strerror or e})",
            )
        else:
            record.update(status="done", objects=int(summary["objects"]), **{t: int(summary[t]) for t in TYPES})
    record["seconds"] = round(time.perf_counter() - t0, 3)
    return record


@contextlib.contextmanager
def _silenced_stdout():
    """Send this process's stdout to the null device: Python's and the C level's.

    detect_one prints a line per stage and Blender prints "Saved: ..." from C for every
    rendered report; across workers those would interleave with the batch's one line per
    pair. (Dask workers log on stderr, which stays.)
    """
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null, contextlib.redirect_stdout(null):
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _drop_inherited_blender_paths() -> None:
    """Remove Blender's script folders from ``sys.path`` in a process that has no bpy yet.

    A spawned worker starts with its parent's ``sys.path``; once the parent imported the
    bpy wheel, that holds ``.../site-packages/bpy/<version>/scripts/modules`` (and
    siblings), whose ``bpy`` package shadows the wheel's and fails with "No module named
    '_bpy'". Importing the wheel here puts them back.
    """
    if "bpy" in sys.modules:
        return

    def blender_scripts(p: str) -> bool:
        parts = Path(p).parts
        return any(a == "bpy" and c == "scripts" for a, c in zip(parts, parts[2:]))

    sys.path[:] = [p for p in sys.path if not blender_scripts(p)]


def _is_write_failure(e: OSError, out: Path) -> bool:
    """True when ``e`` says the output folder cannot take files (full, read-only, denied)."""
    if e.errno in _WRITE_ERRNOS:
        return True
    if e.errno in (errno.EACCES, errno.EPERM) and e.filename:
        return Path(os.path.abspath(e.filename)).is_relative_to(os.path.abspath(out))
    return False


def _internal_record(rescan_id: str, exc: BaseException, tb) -> dict:
    """The record of a pair that failed with an internal error (exception type and message)."""
    return {
        "rescan": rescan_id,
        "status": "failed",
        "error": "internal",
        "reason": f"{type(exc).__name__}: {exc}",
        "objects": None,
        "seconds": None,
        "traceback": "".join(traceback.format_tb(tb)) if tb is not None else "",
    }


# --------------------------------------------------------------------------- outputs on disk

#: Parameters that change how a run goes, not what it finds: a result made with other
#: values of these is still the same result.
RESULT_NEUTRAL = ("cache_dir", "sam_threads")


def output_problem(folder, rescan_id: str, params: "dict | None" = None, inputs: "dict | None" = None) -> "str | None":
    """Why ``folder`` is not a complete, valid result of ``rescan_id`` (None when it is).

    Complete means: the tool's manifest says its last write finished, ``changes.json``
    parses, is version 1 and names ``rescan_id``, and ``reference_labels.ply``,
    ``rescan_labels.ply``, ``report.png`` and every listed object's
    ``objects/<id>_<type>.glb`` exist and are not empty. Given ``params`` (``asdict(DetectParams)``) and ``inputs``
    (``io_3rscan.pair_fingerprint``), the result must also have been made with the same
    parameters (but :data:`RESULT_NEUTRAL`) from the same input files.
    """
    from addon.core.output_folder import manifest_complete

    folder = Path(folder)
    try:
        data = json.loads((folder / "changes.json").read_text())
    except FileNotFoundError:
        return "no changes.json"
    except (OSError, ValueError) as e:
        return f"changes.json is unreadable ({e})"
    if not isinstance(data, dict) or data.get("version") != 1:
        return "changes.json is not a version 1 result"
    if data.get("rescan") != rescan_id:
        return f"changes.json is the result of rescan {data.get('rescan')!r}"
    objects = data.get("objects")
    if not isinstance(objects, list) or not all(isinstance(o, dict) and "id" in o and "type" in o for o in objects):
        return "changes.json has no valid objects list"
    needed = ["reference_labels.ply", "rescan_labels.ply", "report.png"]
    needed += [f"objects/{o['id']}_{o['type']}.glb" for o in objects if o.get("listed", True)]
    for name in needed:
        path = folder / name
        if not path.is_file() or path.stat().st_size == 0:
            return f"{name} is missing or empty"
    if not manifest_complete(folder):
        return "its last write did not finish (the folder's manifest says so)"
    recorded = data.get("params") if isinstance(data.get("params"), dict) else {}
    if params is not None:
        other = [k for k, v in params.items() if k not in RESULT_NEUTRAL and (k not in recorded or recorded[k] != v)]
        if other:
            k = other[0]
            return (
                f"it was made with other parameters ({len(other)}, e.g. "
                f"--{k.replace('_', '-')} {recorded.get(k)!r}, this run {params[k]!r})"
            )
    if inputs is not None and recorded.get("inputs") != inputs:
        return "it was made from other input files (meshes, transform or frames differ)"
    return None


def _resume_problem(root: Path, out: Path, rescan_id: str, pdict: dict) -> "str | None":
    """Why ``--resume`` must run ``rescan_id`` again (None: its result stands)."""
    from addon.core.io_3rscan import pair_fingerprint

    try:
        inputs = pair_fingerprint(root, rescan_id)
    except InputError as e:
        return str(e)
    return output_problem(out / rescan_id, rescan_id, pdict, inputs)


def _skipped_record(folder: Path, rescan_id: str) -> dict:
    """The record of a complete pair that is not run again (counts of the listed objects of
    its changes.json)."""
    objects = [o for o in json.loads((folder / "changes.json").read_text())["objects"] if o.get("listed", True)]
    return {
        "rescan": rescan_id,
        "status": "skipped",
        "seconds": 0.0,
        "objects": len(objects),
        **{t: sum(o["type"] == t for o in objects) for t in TYPES},
    }


def _sweep(out: Path, ids) -> None:
    """Remove what killed workers left in ``out``: staging folders inside the pair folders
    (``addon.core.output_folder`` commits only complete results), pair folders they made and left
    empty, and summary temp files."""
    from addon.core.output_folder import sweep_staging

    sweep_staging(out)
    for rid in ids:
        if (out / rid).is_dir() and not (out / rid).is_symlink():
            sweep_staging(out / rid)
            with contextlib.suppress(OSError):  # a killed worker's new folder, still empty
                (out / rid).rmdir()
    for tmp in glob.glob(glob.escape(str(out / f".{SUMMARY_NAME}.")) + "*.tmp"):
        os.unlink(tmp)


def _batch_leftover(name: str) -> bool:
    """A hidden entry a batch (or a killed worker) leaves in OUT: staging folders, temp files."""
    from addon.core.output_folder import STAGING_PREFIX

    return name.startswith(STAGING_PREFIX) or (name.startswith(f".{SUMMARY_NAME}.") and name.endswith(".tmp"))


def _prepare_out(out: Path, force: bool = False) -> None:
    """Create ``out`` and prove a file can be written in it; InputError (one line) if not.

    An existing OUT must be empty or hold only what batches write (the summary, pair
    folders the tool wrote, leftovers of killed workers); anything else is refused unless
    ``force`` (then nothing of it is deleted: see ``addon.core.output_folder``).
    """
    from addon.core.output_folder import check_output_dir, folder_state

    if out.exists() and out.is_dir():
        for entry in sorted(os.listdir(out)):
            if entry == SUMMARY_NAME:
                if not _is_batch_summary(out / entry):
                    raise InputError(
                        out / entry,
                        "is not a batch summary this tool wrote; it "
                        "is not replaced even with --force: move it "
                        "away or pick another folder",
                    )
                continue
            if _batch_leftover(entry) or force:
                continue
            if (out / entry).is_dir() and folder_state(out / entry) in ("ours", "empty"):
                continue
            raise InputError(
                out,
                f"holds {entry!r}, which this tool did not write; name a new "
                f"or empty batch folder (or add --force to write next to it; "
                f"nothing of yours is deleted)",
            )
    check_output_dir(out, "batch", force=True)  # a file is refused, even with --force
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=out)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise InputError(out, f"cannot write the output folder ({e.strerror or e})") from None


def _is_batch_summary(path: Path) -> bool:
    """True when ``path`` is a batch summary as :meth:`BatchSummary.to_json` writes it."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return (
        isinstance(data, dict)
        and data.get("version") == 1
        and isinstance(data.get("pairs"), list)
        and isinstance(data.get("totals"), dict)
    )


def _check_ids(rescan_ids) -> list:
    """The rescan ids, duplicates dropped (one folder per pair); each must be a folder name."""
    ids = []
    for rid in rescan_ids:
        if not isinstance(rid, str) or not rid or Path(rid).name != rid or rid in (".", "..") or rid == SUMMARY_NAME:
            raise InputError(None, f"rescan id {rid!r} cannot name an output folder")
        if rid not in ids:
            ids.append(rid)
    return ids


# --------------------------------------------------------------------------- the batch


@dataclass
class BatchSummary:
    """Every pair's record and the totals of one batch (``OUT/batch_summary.json``).

    Attributes
    ----------
    out : Path, the output folder
    records : dict rescan id -> record dict, in the order the pairs were given
    params : dict, the DetectParams of every pair
    runner : str, where the pairs ran ("this process", "2 local workers", a scheduler address)
    seconds : float, wall time of the batch
    interrupted : bool, the batch was stopped by SIGINT/SIGTERM or an unwritable OUT
    """

    out: Path
    records: dict
    params: dict
    runner: str
    root: str = ""
    seconds: float = 0.0
    interrupted: bool = False
    started: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%S%z"))

    @property
    def pairs(self) -> list:
        return list(self.records.values())

    @property
    def totals(self) -> dict:
        """Counts by status, failures by kind ("failed_input" includes an unwritable OUT:
        both are the user's to fix, exit 2), changed objects of done and skipped pairs,
        and the seconds the done pairs took in their workers."""
        recs = self.pairs
        status = Counter(r["status"] for r in recs)
        errors = Counter(r["error"] for r in recs if r["status"] == "failed")
        return {
            "pairs": len(recs),
            **{s: status[s] for s in ("done", "skipped", "failed", "pending")},
            "failed_input": errors["input"] + errors["output"],
            "failed_internal": errors["internal"],
            "objects": sum(r["objects"] for r in recs if r["status"] in ("done", "skipped")),
            "pair_seconds": round(sum(r["seconds"] for r in recs if r["status"] == "done"), 3),
        }

    @property
    def exit_code(self) -> int:
        """0 when every pair is done or skipped, 1 on any internal error, else 2 on bad input."""
        t = self.totals
        if t["failed_internal"]:
            return 1
        return 2 if t["failed_input"] else 0

    def to_json(self) -> dict:
        return {
            "version": 1,
            "root": self.root,
            "out": str(self.out),
            "runner": self.runner,
            "started": self.started,
            "seconds": round(self.seconds, 3),
            "interrupted": self.interrupted,
            "params": self.params,
            "totals": self.totals,
            "pairs": self.pairs,
        }

    def write(self) -> None:
        path = self.out / SUMMARY_NAME
        try:
            write_json_atomic(path, self.to_json())
        except OSError as e:
            raise InputError(path, f"cannot write the batch summary ({e.strerror or e})") from None


def _duration(seconds: float) -> str:
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"


class _Progress:
    """One line per finished pair: how many of the total, and the time left at this pace."""

    def __init__(self, summary: BatchSummary, n_run: int, sink):
        self.summary, self.n_run, self.sink = summary, n_run, sink
        self.ran = 0
        self.t0 = time.perf_counter()

    def finished(self, record: dict) -> None:
        self.summary.records[record["rescan"]] = record
        self.ran += 1
        t = self.summary.totals
        if record["status"] == "done":
            what = f"done, {record['objects']} objects in {record['seconds']:.1f} s"
        else:
            what = f"FAILED ({record['error']}): {record['reason']}"
        left = self.n_run - self.ran
        eta = (time.perf_counter() - self.t0) / self.ran * left
        tail = f"{left} left, about {_duration(eta)} to go" if left else "all pairs finished"
        self.sink(f"[{t['done'] + t['skipped'] + t['failed']}/{t['pairs']}] {record['rescan']}: {what}; {tail}")
        self.summary.write()
        if record.get("error") == "output":
            # Every later pair would fail the same way: stop with the one line.
            raise InputError(None, f"{record['reason']} (batch stopped)")


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt in the main thread, like Ctrl-C, while the batch runs."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


#: Memory one pair may take at its peak (README's benchmark: 1.4 GB for a 230k-vertex pair).
PAIR_MEMORY = 3 << 29  # 1.5 GiB


def bounded_workers(workers: int, progress) -> int:
    """``workers`` lowered to what this machine can run at once: one per core, and one per
    :data:`PAIR_MEMORY` of the memory available (a line says so when it lowers them)."""
    from addon.core.pipeline import available_memory

    cores = os.cpu_count() or 1
    memory = available_memory()
    cap = max(1, min(cores, int(memory // PAIR_MEMORY)))
    if workers <= cap:
        return workers
    progress(
        f"--workers {workers} lowered to {cap}: this machine has {cores} cores and "
        f"{memory / 2**30:.1f} GiB of memory available, and a pair takes up to "
        f"{PAIR_MEMORY / 2**30:.1f} GiB"
    )
    return cap


def _run_serial(root, todo, pdict, out, progress: _Progress, force: bool = False) -> None:
    for rid in todo:
        try:
            record = run_pair(str(root), rid, pdict, str(out), force)
        except Exception as e:  # an internal error fails this pair only
            record = _internal_record(rid, e, e.__traceback__)
        progress.finished(record)


def _run_dask(client, root, todo, pdict, out, progress: _Progress, force: bool = False) -> None:
    from distributed import as_completed

    batch = uuid.uuid4().hex[:8]
    futures = {
        client.submit(
            run_pair,
            str(root),
            rid,
            pdict,
            str(out),
            force,
            key=f"scan-changes-{rid}-{batch}",
            retries=RETRIES,
            pure=False,
        ): rid
        for rid in todo
    }
    try:
        for fut in as_completed(futures):
            rid = futures[fut]
            if fut.status == "finished":
                record = fut.result()
            elif fut.status == "cancelled":
                record = _internal_record(rid, RuntimeError("the cluster cancelled the task"), None)
            else:  # "error": the task raised after its retries, or KilledWorker
                record = _internal_record(rid, fut.exception(), fut.traceback())
            progress.finished(record)
    finally:
        client.cancel(list(futures))


def _kill_workers() -> None:
    """Stop the local workers within seconds, busy or not (a worker in a pair's C code does
    not answer a polite close): kill this process's children before the cluster closes."""
    import psutil

    def tracker(p) -> bool:  # multiprocessing's resource tracker cleans up after them
        with contextlib.suppress(psutil.Error):
            return any("resource_tracker" in part for part in p.cmdline())
        return False

    children = [p for p in psutil.Process().children(recursive=True) if not tracker(p)]
    for child in children:
        with contextlib.suppress(psutil.Error):
            child.kill()
    psutil.wait_procs(children, timeout=10)


def _connect(scheduler: str):
    """A Client of the scheduler; gives up after Dask's ``distributed.comm.timeouts.connect``."""
    from distributed import Client

    try:
        return Client(scheduler)
    except (OSError, TimeoutError, ValueError) as e:
        raise InputError(None, f"--scheduler {scheduler}: cannot reach the Dask scheduler ({e})") from None


def run_batch(
    root,
    rescan_ids,
    params: DetectParams,
    out,
    workers: int = 1,
    scheduler=None,
    resume: bool = False,
    progress=print_line,
    force: bool = False,
) -> BatchSummary:
    """Run every pair of ``rescan_ids`` into ``OUT/<rescan_id>/``; see the module docstring.

    Parameters
    ----------
    root : path, the 3RScan folder
    rescan_ids : iterable of str
    params : DetectParams, the same for every pair
    out : path, the batch's output folder (created)
    workers : int >= 1, local worker processes (ignored with ``scheduler``)
    scheduler : str or None, a Dask scheduler address (tcp://HOST:PORT)
    resume : bool, skip pairs whose folder passes :func:`output_problem`
    progress : callable(str), receives one line per finished pair (and a first line)
    force : bool, accept an OUT (and pair folders) holding files the tool did not write;
        they are kept

    Returns
    -------
    BatchSummary, also written to ``OUT/batch_summary.json``; ``exit_code`` is the CLI's.

    Raises
    ------
    InputError : bad arguments, an unreachable scheduler, or OUT cannot be written.
    KeyboardInterrupt : on SIGINT/SIGTERM, after the summary was written.
    """
    out, root = Path(out), Path(root)
    ids = _check_ids(rescan_ids)
    if not isinstance(workers, int) or workers < 1:
        raise InputError(None, f"--workers must be a whole number >= 1, not {workers!r}")
    if scheduler and workers > 1:
        raise InputError(None, "give --workers N or --scheduler ADDRESS, not both")
    params.validate()
    pdict = dataclasses.asdict(params)
    _prepare_out(out, force)
    if not scheduler:
        workers = bounded_workers(workers, progress)
    t0 = time.perf_counter()
    runner = scheduler or (f"{workers} local workers" if workers > 1 else "this process")
    summary = BatchSummary(out=out, records={}, params=pdict, runner=runner, root=str(root))
    with _sigterm_as_interrupt():
        try:
            _sweep(out, ids)
            todo = []
            for rid in ids:
                why = _resume_problem(root, out, rid, pdict) if resume else "not resuming"
                if why is None:
                    summary.records[rid] = _skipped_record(out / rid, rid)
                else:
                    if resume and (out / rid / "changes.json").exists():
                        progress(f"{rid}: run again: {why}")
                    summary.records[rid] = {"rescan": rid, "status": "pending", "objects": None, "seconds": None}
                    todo.append(rid)
            progress(
                f"{len(ids)} pairs: {len(ids) - len(todo)} complete already (skipped), "
                f"{len(todo)} to run in {runner} -> {out}"
            )
            summary.write()
            tracker = _Progress(summary, len(todo), progress)
            if todo and scheduler:
                with _connect(scheduler) as client:
                    _run_dask(client, root, todo, pdict, out, tracker, force)
            elif todo and workers > 1:
                from distributed import Client, LocalCluster

                # Loopback only, and the scheduler's HTTP server on a free port rather
                # than 8787 (which another cluster may hold); no dashboard.
                # Ctrl-C reaches this process alone (the workers leave the terminal's
                # process group: headless/run.py); it kills them and closes the cluster.
                # A Ctrl-C while the cluster starts waits until it has started (a cluster
                # half started cannot be closed).
                from addon.core.output_folder import signals_deferred

                cluster = None
                try:
                    with signals_deferred():
                        cluster = LocalCluster(
                            n_workers=workers,
                            processes=True,
                            threads_per_worker=1,
                            host="127.0.0.1",
                            dashboard_address=None,
                            scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},
                        )
                    with Client(cluster) as client:
                        _run_dask(client, root, todo, pdict, out, tracker, force)
                except BaseException:
                    _kill_workers()
                    raise
                finally:
                    if cluster is not None:
                        with contextlib.suppress(Exception):
                            cluster.close(timeout=10)
            elif todo:
                _run_serial(root, todo, pdict, out, tracker, force)
        except BaseException as e:
            # The workers are gone (the cluster's context closed them): sweep, then record
            # what was finished. The original error is what the caller sees.
            summary.interrupted = True
            _sweep(out, ids)
            summary.seconds = time.perf_counter() - t0
            try:
                summary.write()
            except InputError as werr:
                if not isinstance(e, InputError):
                    progress(f"warning: {werr}")
            raise
        _sweep(out, ids)
        summary.seconds = time.perf_counter() - t0
        summary.write()
    t = summary.totals
    progress(
        f"batch finished in {_duration(summary.seconds)}: {t['done']} done, {t['skipped']} skipped, "
        f"{t['failed']} failed, {t['objects']} changes listed -> {out / SUMMARY_NAME}"
    )
    return summary
