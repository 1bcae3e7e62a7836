"""Registration of one part of the add-on: its Blender classes, and what it attaches to
Blender's own types (pointer properties, menu entries), idempotently.

``register, unregister = registration.part(classes, attach, detach)`` gives a part's
``register()`` (the classes in order, then ``attach()``; a second call does nothing) and
``unregister()`` (``detach()``, then the classes in reverse; nothing when not registered).
"""

from __future__ import annotations

from typing import Callable, Sequence


def part(classes: Sequence[type], attach: Callable[[], None] = lambda: None,
         detach: Callable[[], None] = lambda: None) -> tuple[Callable[[], None], Callable[[], None]]:
    import bpy

    registered = [False]

    def register() -> None:
        if registered[0]:
            return
        for cls in classes:
            bpy.utils.register_class(cls)
        attach()
        registered[0] = True

    def unregister() -> None:
        if not registered[0]:
            return
        detach()
        for cls in reversed(classes):
            if getattr(cls, "is_registered", False):
                bpy.utils.unregister_class(cls)
        registered[0] = False

    return register, unregister
