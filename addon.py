"""register()/unregister() of the extension: gathers every part, in order.

Each part (properties, operators, ui, the viewport draw handler) exposes
``register()`` and ``unregister()``; they are called in this order and undone in
reverse.  Registering twice or unregistering an unregistered add-on is a no-op.
Nothing here touches the ``gpu`` module (background mode forbids it before the GPU
is initialised): shaders are built lazily on the first draw.
"""

from __future__ import annotations

from . import operators, properties, ui
from .shaders import viewport

_PARTS = (properties, operators, ui, viewport)
_registered = False


def register() -> None:
    global _registered
    if _registered:
        return
    done = []
    try:
        for part in _PARTS:
            part.register()
            done.append(part)
    except Exception:
        for part in reversed(done):
            part.unregister()
        raise
    _registered = True


def unregister() -> None:
    global _registered
    if not _registered:
        return
    for part in reversed(_PARTS):
        part.unregister()
    _registered = False


def is_registered() -> bool:
    return _registered
