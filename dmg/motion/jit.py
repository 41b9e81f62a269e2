"""Small array kernels compiled by numba on first use, once per process.

numba costs about 0.3 s to import and 0.2-0.6 s to compile or load each kernel from its
on-disk cache, so a kernel is compiled only where it is called (index builds: their fork
server compiles them once for every worker, see :mod:`dmg.index.warm`), never at import.
The kernels take explicit signatures: one compiled version, no dispatch on argument types.
Plain functions that kernels call (``helpers``) are registered with numba at the first
compile that needs them (``numba.extending.register_jitable``), so several kernels share one
helper instead of each nesting its own copy.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)

# Helpers already registered with numba in this process (a second registration would add a
# second, ambiguous overload).
_registered: set[Callable[..., Any]] = set()


class Kernel:
    """``fn`` compiled with the signature ``signature(numba.types)`` on the first call (or
    :meth:`compiled`); calls then go straight to the machine code.

    ``helpers``: the module-level plain functions ``fn`` calls, compiled into it. They must
    be in ``fn``'s own module: numba's on-disk cache is invalidated by a change to the
    kernel's source file only, not to the files of the functions it calls."""

    def __init__(self, fn: Callable[..., Any], signature: Callable[[Any], Any],
                 helpers: tuple[Callable[..., Any], ...] = ()) -> None:
        for h in helpers:
            if h.__module__ != fn.__module__:
                raise ValueError(f"helpers: {h.__qualname__} is in {h.__module__}, not in "
                                 f"{fn.__module__} with the kernel {fn.__qualname__}")
        self.fn = fn
        self.signature = signature
        self.helpers = helpers
        self._compiled: Callable[..., Any] | None = None

    @property
    def ready(self) -> bool:
        """Whether it is compiled in this process (a call costs no start-up)."""
        return self._compiled is not None

    def compiled(self) -> Callable[..., Any]:
        if self._compiled is None:
            import numba  # noqa: PLC0415 - a 0.3 s import, paid only where kernels run
            import numba.extending  # noqa: PLC0415

            for h in self.helpers:
                if h not in _registered:
                    numba.extending.register_jitable(h)
                    _registered.add(h)
            sig = self.signature(numba.types)
            try:
                self._compiled = numba.njit(sig, cache=True, nogil=True)(self.fn)
            except RuntimeError as e:  # no writable cache location: this process only
                log.debug("numba cache unavailable (%s); compiling without it", e)
                self._compiled = numba.njit(sig, nogil=True)(self.fn)
        return self._compiled

    def __call__(self, *args: Any) -> Any:
        return self.compiled()(*args)
