"""Scan Changes: find what changed between two 3D scans of a room.

Layers: ``core`` (pure numpy: io, geometry, the method's stages), ``segmenters`` (2D mask
sources), ``blender`` (the bpy bridge), ``ui`` (operators and panels). Only ``blender``
and ``ui`` import bpy, and only when Blender registers the add-on.
"""


def register():
    from .ui import register as _register

    _register()


def unregister():
    from .ui import unregister as _unregister

    _unregister()
