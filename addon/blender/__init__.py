"""The bpy bridge: Cycles rendering, mesh <-> arrays, result attributes and collections, export."""


def register_renderers() -> bool:
    """Provide the bridge's renderers ("cycles") to :func:`addon.core.rendering.make_renderer`.

    Returns False, registering nothing, where ``bpy`` cannot be imported; asking for
    ``"cycles"`` then fails with a clear :class:`~addon.core.errors.InputError`.
    """
    try:
        from . import render_cycles  # noqa: F401  (registers "cycles" on import)
    except ImportError as e:
        if e.name not in ("bpy", "mathutils"):
            raise
        return False
    return True
