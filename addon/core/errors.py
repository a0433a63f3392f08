"""The tool's own error for bad input: one clear line naming the file and the problem.

Every reader and stage raises :class:`InputError` for anything a user got wrong (a
missing file, a malformed header, NaN vertices, a pose that is not rigid ...). The CLI
prints ``str(error)`` on one line and exits with code 2; the Blender operators pass it
to ``self.report({'ERROR'}, ...)``. Internal bugs stay ordinary exceptions (exit 1).
"""

from __future__ import annotations

import os


def _shorten(text: str, limit: int) -> str:
    """``text`` cut in the middle to at most ``limit`` characters."""
    if len(text) <= limit:
        return text
    half = (limit - 3) // 2
    return text[:half] + "..." + text[-half:]


class InputError(Exception):
    """Bad input, explained in one line.

    Parameters
    ----------
    path : str or os.PathLike or None
        The file (or folder) the problem is in; ``None`` when no file is involved
        (e.g. a bad command-line value).
    problem : str
        What is wrong, in words a user understands, without a trailing period.
    """

    def __init__(self, path: "str | os.PathLike | None", problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        message = f"{_shorten(self.path, 200)}: {problem}" if self.path else problem
        # One readable line, whatever a file name or a file's contents hold.
        super().__init__(_shorten(message.replace("\r", "\\r").replace("\n", "\\n"), 600))
