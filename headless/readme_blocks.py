"""Figures in README.md and docs/ come from the commands that make them: each command
rewrites its own block.

A block is the text between ``<!-- NAME:start -->`` and ``<!-- NAME:end -->`` in a
Markdown file (README.md or a page in docs/); :func:`write_between_markers` replaces it
atomically. Where each block lives: the benchmark tiers in ``docs/benchmark.md``, the
ablations and oracle masks in ``docs/ablations.md``, speed in ``docs/speed.md``, SAM in
``docs/sam.md``, the extension matrix in ``docs/extension.md``, the pooled headline
tables in ``README.md``.
"""

from __future__ import annotations

import os
from pathlib import Path

from addon.core.errors import InputError


def markers(name: str) -> tuple:
    """The start and end marker lines of block ``name``."""
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def write_between_markers(path, name: str, text: str) -> None:
    """Replace block ``name`` of ``path`` with ``text`` (written to a temporary file, then
    moved into place).

    :class:`InputError`, before anything is written, when ``path`` is not a file, has no
    such block (both marker lines, the start one first), or has either marker more than
    once; the message names the file and the markers, so a command pointed at the wrong
    file says so instead of dropping its figures.
    """
    path = Path(path)
    start, end = markers(name)
    if not path.is_file():
        raise InputError(path, f"no such file to write the {start} ... {end} block into")
    doc = path.read_text(encoding="utf-8")
    n_start, n_end = doc.count(start), doc.count(end)
    if n_start == 0 or n_end == 0:
        raise InputError(path, f"has no {start} ... {end} markers")
    if n_start > 1 or n_end > 1:
        raise InputError(path, f"has {n_start} {start} and {n_end} {end} markers (one each)")
    if doc.index(end) < doc.index(start):
        raise InputError(path, f"has {end} before {start}")
    head, rest = doc.split(start, 1)
    tail = rest.split(end, 1)[1]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(f"{head}{start}\n{text.strip(chr(10))}\n{end}{tail}", encoding="utf-8")
    os.replace(tmp, path)
