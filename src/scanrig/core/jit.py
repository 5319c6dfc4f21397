"""numba kernels compiled on first use: the one way scanrig builds them.

Importing numba takes a quarter of a second and compiling a kernel seconds,
so no module compiles at import time: a command that never reaches a loop
never pays for it.  Each site writes a *builder*, a function that imports
numba inside (marked ``# heavy: numba compiles on first use``), defines its
kernels with ``numba.njit(cache=True, ...)`` and returns them: the dispatcher
itself when there is one, a :class:`types.SimpleNamespace` when there are
several.  :func:`lazy_kernels` turns the builder into a getter::

    @lazy_kernels
    def _kernels() -> types.SimpleNamespace:
        import numba  # heavy: numba compiles on first use

        @numba.njit(cache=True, nogil=True)
        def add_grid(flow, out): ...

        return types.SimpleNamespace(add_grid=add_grid)

    _kernels().add_grid(flow, out)

The builder runs once per process, on the first call, under a lock: stages
run expressions in parallel threads, and two threads arriving together must
not both build (nor one see a half-built result).  ``cache=True`` keeps the
machine code on disk beside the module, so later processes load it in
milliseconds instead of compiling again.  Kernels must use only module
globals (``np``, ``math``), not jitted helpers captured from the builder: numba's
disk cache does not recognise such a closure in the next process and compiles
it anew.
"""

from __future__ import annotations

import functools
import threading
from typing import Callable, TypeVar

__all__ = ["lazy_kernels"]

Kernels = TypeVar("Kernels")


def lazy_kernels(build: Callable[[], Kernels]) -> Callable[[], Kernels]:
    """Decorate a kernel builder: the getter builds on its first call and returns that result ever after.

    Parameters
    ----------
    build : callable, no arguments
        Imports numba, compiles (or loads from numba's disk cache) the
        kernels and returns them.

    Returns
    -------
    callable, no arguments
        Thread-safe getter with ``build``'s name and docstring.  A builder
        that raises (numba missing) is not cached: the next call tries again
        and raises again.
    """
    lock = threading.Lock()
    built: list[Kernels] = []  # empty until the build succeeded, then its one result

    @functools.wraps(build)
    def kernels() -> Kernels:
        if not built:
            with lock:
                if not built:  # another thread may have built while this one waited
                    built.append(build())
        return built[0]

    return kernels
