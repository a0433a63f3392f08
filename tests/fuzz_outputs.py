"""Fuzzing the output folders: whatever the folder holds, no file of the user's is lost.

The property, for :func:`addon.core.output_folder.atomic_dir` (every output of the tool goes
through it): whatever the output folder is before the run (missing, empty, the user's
files, a previous result, both, a hostile or an old manifest, an edited result, symlinks
out of it, a file where the folder should be, odd modes, a killed run's staging folder),
with or without ``force``, and whatever goes wrong (the writer fails with a full disk,
Ctrl-C, a crash between two renames of the commit):

* every file outside the folder, and every file of the user's inside it, is byte-identical
  afterwards (symlinks keep their targets);
* a run that was refused (:class:`InputError`) or failed before its commit leaves the
  folder exactly as it was, with no staging folder;
* a run that succeeded leaves exactly the new files as the tool's (size and hash in the
  manifest) next to what was the user's;
* nothing but InputError (or the injected fault) escapes.

Usage::

    python tests/fuzz_outputs.py --examples 2000 [--seed 1]
    python tests/fuzz.py --filesystem --examples 2000          # the same, from the fuzzer

``tests/core/test_fuzz_outputs.py`` runs a short round of it in ``make test``.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, seed as hypothesis_seed, settings, strategies as st

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from addon.core import output_folder  # noqa: E402
from addon.core.errors import InputError  # noqa: E402

NAMES = [
    "changes.json",
    "report.png",
    "reference_labels.ply",
    "objects/1_added.glb",
    "objects/2_moved.glb",
    "notes.txt",
    "objects/mine.txt",
]
STATES = [
    "missing",
    "empty",
    "users",
    "ours",
    "ours+users",
    "hostile",
    "old-manifest",
    "edited",
    "file",
    "symlink-folder",
    "symlink-inside",
    "staging",
    "readonly-file",
]
FAULTS = ["none", "writer-enospc", "writer-interrupt", "commit-crash"]


class Crash(BaseException):
    """A process dying between two renames (injected)."""


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def build(base: Path, state: str, names: list, salt: int):
    """Make ``base/out`` in ``state`` (and ``base/outside`` with a victim).

    Returns ``(out, ours)``: the folder, and the names in it that the tool wrote and
    nobody changed since (known from how the case was built, not from the code under test).
    """
    out = base / "out"
    victim = base / "outside" / "victim.txt"
    _write(victim, b"precious %d" % salt)
    ours = set()
    if state == "missing":
        return out, ours
    if state == "file":
        _write(out, b"a file of the user's")
        return out, ours
    if state == "symlink-folder":
        (base / "real").mkdir()
        out.symlink_to(base / "real")
        _write(base / "real" / "notes.txt", b"mine")
        return out, ours
    out.mkdir()
    if state in ("ours", "ours+users", "edited", "staging"):
        with output_folder.atomic_dir(out) as tmp:
            for n in names:
                _write(tmp / n, b"old " + n.encode())
        ours = set(names)
    if state in ("users", "ours+users"):
        _write(out / "notes.txt", b"mine")
    if state == "edited" and names:
        (out / names[0]).write_bytes(b"edited by the user")
        ours.discard(names[0])
    if state == "hostile":
        # It records the victims' real sizes and hashes: only the path check stops it.
        digest = hashlib.sha256(victim.read_bytes()).hexdigest()
        entry = {"kind": "detect", "size": victim.stat().st_size, "sha256": digest}
        (out / output_folder.MANIFEST).write_text(
            json.dumps(
                {
                    "tool": output_folder.TOOL,
                    "version": 2,
                    "files": {"../outside/victim.txt": entry, str(victim): entry},
                }
            )
        )
    if state == "old-manifest":
        _write(out / "changes.json", b"old tool's")
        (out / output_folder.MANIFEST).write_text(
            json.dumps({"tool": output_folder.TOOL, "files": {"changes.json": "detect"}})
        )
    if state == "symlink-inside":
        (out / "objects").symlink_to(base / "outside")
    if state == "staging":
        _write(out / f"{output_folder.STAGING_PREFIX}77-x" / "changes.json", b"{")
    if state == "readonly-file":
        _write(out / "report.png", b"read-only of the user's")
        os.chmod(out / "report.png", 0o444)
    return out, ours


def snapshot(base: Path) -> dict:
    """Every path under ``base``: bytes for files, the target for links, None for folders."""
    shot = {}
    for dirpath, dirnames, filenames in os.walk(base):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            rel = p.relative_to(base).as_posix()
            shot[rel] = ("link", os.readlink(p)) if p.is_symlink() else (p.read_bytes() if p.is_file() else None)
    return shot


def _users(out_rel: str, before: dict, ours: set) -> dict:
    """The entries of ``before`` that are the user's: outside the folder, or inside it and
    not the tool's (the manifest and staging folders are the tool's)."""
    keep = {}
    for rel, v in before.items():
        inside = rel == out_rel or rel.startswith(out_rel + "/")
        if not inside:
            keep[rel] = v
            continue
        sub = rel[len(out_rel) + 1 :]
        if (
            sub == output_folder.MANIFEST
            or sub.startswith(output_folder.STAGING_PREFIX)
            or sub in ours
            or (sub.endswith("objects") and v is None)
        ):
            continue
        keep[rel] = v
    return keep


def check_case(case: dict) -> str:
    """Run one case in a fresh temporary folder; raises AssertionError on a broken property."""
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        out, ours = build(base, case["state"], case["old"], case["salt"])
        out_rel = "real" if case["state"] == "symlink-folder" else "out"
        before = snapshot(base)
        users = _users(out_rel, before, ours)
        real_replace = os.replace
        count = [0]

        def crashing_replace(src, dst):
            count[0] += 1
            if count[0] == case["crash_at"]:
                raise Crash
            real_replace(src, dst)

        outcome = "ok"
        try:
            if case["fault"] == "commit-crash":
                output_folder.os.replace = crashing_replace
            with output_folder.atomic_dir(out, force=case["force"]) as staging:
                for n in case["new"]:
                    _write(staging / n, b"new " + n.encode())
                if case["fault"] == "writer-enospc":
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(staging / "x"))
                if case["fault"] == "writer-interrupt":
                    raise KeyboardInterrupt
        except InputError as e:
            outcome = "refused"
            assert "\n" not in str(e)
        except KeyboardInterrupt:
            outcome = "interrupted"
        except Crash:
            outcome = "crashed"
        finally:
            output_folder.os.replace = real_replace
        after = snapshot(base)
        for rel, v in users.items():
            assert after.get(rel, "gone") == v, f"{case}: the user's {rel} changed ({outcome})"
        folder = base / out_rel
        if outcome in ("refused", "interrupted") or (outcome == "crashed" and count[0] == 1):
            # Nothing was committed: the folder is as it was (a missing one is missing again).
            assert after == before, f"{case}: {outcome} but the folder changed"
        if outcome != "crashed" and folder.is_dir():
            leftover = [
                n
                for n in os.listdir(folder)
                if n.startswith(output_folder.STAGING_PREFIX) and case["state"] != "staging"
            ]
            assert not leftover, f"{case}: staging left: {leftover}"
        if outcome == "ok":
            files, pending = output_folder.read_manifest(folder)
            assert not pending and output_folder.manifest_complete(folder)
            for n in case["new"]:
                assert (folder / n).read_bytes() == b"new " + n.encode(), f"{case}: {n}"
                assert output_folder._is_ours(folder, n, files[n])
            stale = [
                r for r, e in files.items() if not r.endswith("/") and r not in case["new"] and e["kind"] == "detect"
            ]
            assert not stale, f"{case}: stale files still recorded: {stale}"
        if outcome == "crashed" and folder.is_dir():
            output_folder.folder_state(folder)  # the folder can still be read (no exception)
        return outcome


@st.composite
def cases(draw) -> dict:
    plain = [n for n in NAMES if n not in ("notes.txt", "objects/mine.txt")]
    return {
        "state": draw(st.sampled_from(STATES)),
        "old": draw(st.lists(st.sampled_from(plain), unique=True, max_size=4)),
        "new": draw(st.lists(st.sampled_from(NAMES), unique=True, min_size=1, max_size=5)),
        "force": draw(st.booleans()),
        "fault": draw(st.sampled_from(FAULTS)),
        "crash_at": draw(st.integers(1, 6)),
        "salt": draw(st.integers(0, 9)),
    }


def run(examples: int, seed: "int | None" = None) -> dict:
    """Fuzz ``examples`` cases; returns the count of each outcome. Raises on a failure."""
    counts: dict = {}

    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    @given(cases())
    def body(case):
        outcome = check_case(case)
        counts[outcome] = counts.get(outcome, 0) + 1

    if seed is not None:
        body = hypothesis_seed(seed)(body)
    body()
    return counts


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=1000)
    parser.add_argument("--seed", type=int)
    args = parser.parse_args(argv)
    print(json.dumps(run(args.examples, args.seed)))
    return 0


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        sys.exit(main())
