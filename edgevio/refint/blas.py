"""BLAS thread control for the reference interpreter.

The interpreter runs BLAS on one thread by default: OpenBLAS's own threads are several times
slower on the skinny products of convolutions (measured), and fight the interpreter's sample
chunk threads. A run on a single chunk may still let BLAS use every core for a product where
that measured faster (small dense fc products): `allowed()` says how many it may use here.
Uses the libraries' own get/set calls (~1 us) rather than threadpoolctl's limit(), which
re-inspects the loaded libraries on every call (~25 us, as long as a small model's step).
"""

from __future__ import annotations

import contextlib
import threading

from threadpoolctl import ThreadpoolController

_LIBS = None  # found on first use: inspecting the loaded libraries costs ~0.5 ms
_STATE = threading.local()


def _libs():
    global _LIBS
    if _LIBS is None:
        _LIBS = ThreadpoolController().select(user_api="blas").lib_controllers
    return _LIBS


def set_threads(k: int) -> None:
    for lib in _libs():
        lib.set_num_threads(k)


def allowed() -> int:
    """BLAS threads a product on this thread may use (1 outside interpreter runs)."""
    return getattr(_STATE, "allowed", 1)


@contextlib.contextmanager
def one_thread(allow: int = 1):
    """BLAS on one thread for the block, then as before; products in it may raise the count
    to `allow` (and must put it back to 1)."""
    libs = _libs()
    before = [lib.get_num_threads() for lib in libs]
    previous_allow = allowed()
    for lib, k in zip(libs, before):
        if k != 1:
            lib.set_num_threads(1)
    _STATE.allowed = min(allow, max(before, default=1))
    try:
        yield
    finally:
        _STATE.allowed = previous_allow
        for lib, k in zip(libs, before):
            if k != 1:
                lib.set_num_threads(k)
