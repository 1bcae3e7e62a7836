"""The environment of a process that runs builds (the command line, the sidebar's build
child): set before numpy is imported there, so it is imported from this module alone,
which imports nothing numerical.

A build allocates and frees many short-lived arrays of several MiB (rows, Gram blocks,
the solver's vectors).  numpy advises the kernel to back every array of 4 MiB and more
with transparent huge pages; where the kernel honours that advice by compacting memory
at the page fault (Linux's default ``defrag`` setting, ``madvise``), each such array
costs a stall on its first touch, which these arrays do not repay (the README's
benchmark section has the measured build times).  A value the user has set is kept;
elsewhere than Linux numpy ignores it.
"""

from __future__ import annotations

import os
from typing import MutableMapping

#: Variables a build process starts with, unless already set.
BUILD_ENVIRONMENT = {"NUMPY_MADVISE_HUGEPAGE": "0"}


def with_build_environment(environ: MutableMapping[str, str] = os.environ) -> MutableMapping[str, str]:
    """``environ`` with :data:`BUILD_ENVIRONMENT`'s variables set where it lacks them (in
    place; returned for a child's ``env``).  For the running process it has effect only
    before numpy's first import."""
    for name, value in BUILD_ENVIRONMENT.items():
        environ.setdefault(name, value)
    return environ
