"""README figures come from the commands that make them: each command rewrites its own block.

A block is the text between ``<!-- NAME:start -->`` and ``<!-- NAME:end -->`` in a file
(README.md); :func:`write_between_markers` replaces it atomically.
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
    moved into place). :class:`InputError` when ``path`` has no such block."""
    path = Path(path)
    start, end = markers(name)
    doc = path.read_text(encoding="utf-8")
    if start not in doc or end not in doc:
        raise InputError(path, f"has no {start} ... {end} markers")
    head, rest = doc.split(start, 1)
    tail = rest.split(end, 1)[1]
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(f"{head}{start}\n{text.strip(chr(10))}\n{end}{tail}", encoding="utf-8")
    os.replace(tmp, path)
