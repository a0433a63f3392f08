"""Scan Changes: the Blender extension's entry point (see ``blender_manifest.toml``).

Blender imports this folder as a package (``bl_ext.<repo>.scan_changes``); everything
lives in :mod:`.addon`, whose imports are relative so the package name does not matter.
"""

from .addon import register, unregister

__all__ = ["register", "unregister"]
