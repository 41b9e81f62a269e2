"""Small array kernels compiled by numba on first use, once per process.

numba costs about 0.3 s to import and 0.2-0.6 s to compile or load each kernel from its
on-disk cache, so a kernel is compiled only where it is called (index builds: their fork
server compiles them once for every worker, see :mod:`dmg.index.warm`), never at import.
The kernels take explicit signatures: one compiled version, no dispatch on argument types.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

log = logging.getLogger(__name__)


class Kernel:
    """``fn`` compiled with the signature ``signature(numba.types)`` on the first call (or
    :meth:`compiled`); calls then go straight to the machine code."""

    def __init__(self, fn: Callable[..., Any], signature: Callable[[Any], Any]) -> None:
        self.fn = fn
        self.signature = signature
        self._compiled: Callable[..., Any] | None = None

    @property
    def ready(self) -> bool:
        """Whether it is compiled in this process (a call costs no start-up)."""
        return self._compiled is not None

    def compiled(self) -> Callable[..., Any]:
        if self._compiled is None:
            import numba  # noqa: PLC0415 - a 0.3 s import, paid only where kernels run

            sig = self.signature(numba.types)
            try:
                self._compiled = numba.njit(sig, cache=True, nogil=True)(self.fn)
            except RuntimeError as e:  # no writable cache location: this process only
                log.debug("numba cache unavailable (%s); compiling without it", e)
                self._compiled = numba.njit(sig, nogil=True)(self.fn)
        return self._compiled

    def __call__(self, *args: Any) -> Any:
        return self.compiled()(*args)
