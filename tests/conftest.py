"""Shared test setup: the repo root and tests/ on sys.path (for ``scenes`` and fixtures)."""

import os
import sys
import tempfile
from pathlib import Path

TESTS = Path(__file__).resolve().parent
for p in (TESTS, TESTS.parent):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

# Keep Blender's user config out of the user's home for every bpy test.
os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="scan-changes-blender-"))
