"""User-facing errors of the TetraQuad core.

Every error a user can cause (bad file, bad mesh, bad parameters) is raised as a
:class:`TetraQuadError` whose message is one line that names the problem.  The Blender
layer reports it through ``Operator.report`` and ``batch.py`` prints it and exits 2.
"""

from __future__ import annotations


class TetraQuadError(ValueError):
    """A problem with the user's input, described in one line."""

    def __init__(self, message: str) -> None:
        super().__init__(" ".join(str(message).split()))


class FormatError(TetraQuadError):
    """A file that cannot be read as what it claims to be."""


class BuildError(TetraQuadError):
    """Input that cannot be turned into a TetraQuad (empty, flat, over budget...)."""
