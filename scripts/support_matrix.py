"""The Blenders, Pythons and platforms the extension supports.

One place for this fact: scripts/build_extension.py fetches wheels for :data:`PLATFORMS`
× :data:`PYTHONS` and checks every zip against :data:`BLENDERS`, the tests do the same,
and scripts/support_table.py writes the README's support table from it.
"""

from __future__ import annotations

from dataclasses import dataclass

#: Blender platform -> the pip ``--platform`` tags its wheels are fetched for; pip also
#: takes older macOS tags (scipy's ``macosx_14_0``) for a ``macosx_15_0`` request.
PLATFORMS: dict[str, tuple[str, ...]] = {
    "linux-x64": ("manylinux2014_x86_64", "manylinux_2_17_x86_64", "manylinux_2_27_x86_64", "manylinux_2_28_x86_64"),
    "windows-x64": ("win_amd64",),
    "macos-arm64": ("macosx_15_0_arm64",),
    "macos-x64": ("macosx_15_0_x86_64",),
}

#: CPython versions the bundled wheels cover: 3.11 (Blender 4.2 - 5.0), 3.13 (5.1 - 5.3)
#: and 3.14 (distribution builds on their system Python, e.g. Debian's 5.2).
PYTHONS = ("3.11", "3.13", "3.14")

_ALL = tuple(PLATFORMS)
#: Blender 5.0 dropped Intel Macs (its bpy wheels stop at 4.5 for macosx x86_64).
_NO_INTEL_MAC = ("linux-x64", "windows-x64", "macos-arm64")


@dataclass(frozen=True)
class Blender:
    """A Blender series: its name, first release, Python and the platforms built for it."""

    series: str
    version: tuple[int, int, int]
    python: str
    platforms: tuple[str, ...]

    @property
    def releases(self) -> tuple[tuple[int, int, int], ...]:
        """The first and a late patch release of the series (both must be admitted)."""
        return (self.version, (self.version[0], self.version[1], 99))


#: The official Blender releases supported.
BLENDERS = (
    Blender("4.2 LTS", (4, 2, 0), "3.11", _ALL),
    Blender("4.5 LTS", (4, 5, 0), "3.11", _ALL),
    Blender("5.0", (5, 0, 0), "3.11", _NO_INTEL_MAC),
    Blender("5.1", (5, 1, 0), "3.13", _NO_INTEL_MAC),
    Blender("5.2 LTS", (5, 2, 0), "3.13", _NO_INTEL_MAC),
    Blender("5.3", (5, 3, 0), "3.13", _NO_INTEL_MAC),
)

#: Distribution builds that run on the system's Python (tested in real windows here).
DISTRIBUTION_BLENDERS = (
    Blender("4.3 (Debian 13)", (4, 3, 2), "3.13", ("linux-x64",)),
    Blender("5.2 (Debian unstable)", (5, 2, 2), "3.14", ("linux-x64",)),
)
