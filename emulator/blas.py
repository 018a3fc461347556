"""numpy's bundled OpenBLAS held to one thread around a block of code (``with one_blas_thread():``).

The plant solver's and the trainer's numpy products are small (tens to a few hundred rows). A second
BLAS thread gains little on them alone, and two processes on a two-core machine, each with two
spinning BLAS threads, run far slower (a batch-128 DQN step of the former numpy trainer took 55 ms
side by side against 1.9 ms on one thread). A threaded product also splits its work by the thread
count, so its last bits, and with them a run, would depend on the machine's cores.
The previous count is restored on exit; without OpenBLAS (another BLAS, no controls) it does nothing.
The plant solver and the nested trainer hold it around their own products; the CLI around every
command, so no BLAS worker thread spins beside a run (the products between theirs would wake it).
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os

import numpy as np

_BLAS: list = []   # [(get_num_threads, set_num_threads)] of numpy's OpenBLAS, or [None]


def openblas():
    """numpy's bundled OpenBLAS thread-count controls ``(get, set)`` (ctypes), or None when not found."""
    if not _BLAS:
        try:
            libdir = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
            lib = ctypes.CDLL(sorted(glob.glob(os.path.join(libdir, "libscipy_openblas*")))[0])
            get, put = lib.scipy_openblas_get_num_threads64_, lib.scipy_openblas_set_num_threads64_
            get.restype, get.argtypes = ctypes.c_int, []
            put.restype, put.argtypes = None, [ctypes.c_int]
            get()
            _BLAS.append((get, put))
        except (OSError, IndexError, AttributeError):
            _BLAS.append(None)
    return _BLAS[0]


@contextlib.contextmanager
def one_blas_thread():
    """Run the block with numpy's OpenBLAS on one thread, then restore its thread count."""
    blas = openblas()
    prev = blas[0]() if blas else 1
    if prev > 1:
        blas[1](1)
    try:
        yield
    finally:
        if prev > 1:
            blas[1](prev)
