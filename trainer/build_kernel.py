"""cffi builder (out-of-line, API mode) of the DQN gradient step's kernel (trainer/kernel/ndq.h): module
``trainer._ndq`` (``firmware.cffi_kernel``).

Used by the package install (``setup.py``: ``cffi_modules``) and lazily on first use by ``trainer/dqn.py``
(``NDQ.load()``) when the compiled module is missing or older than the C sources. Flags: -O3 (the row
loops vectorise; ``target_clones`` adds an FMA/AVX clone of the entry points, picked at load time on a CPU
that has FMA), -ffp-contract=fast (that clone fuses multiply-adds, as a BLAS does: ndq.c), -fno-math-errno
and -fno-trapping-math (sqrtf and nearbyintf become single instructions; no computed value changes), no
fast-math (no reassociation, reciprocals or finite-only assumptions).
"""

from __future__ import annotations

import os

from firmware.cffi_kernel import CffiKernel

HERE = os.path.dirname(os.path.abspath(__file__))
CFLAGS = ("-std=c99", "-O3", "-ffp-contract=fast", "-fno-fast-math", "-fno-math-errno", "-fno-trapping-math", "-Wall",
          "-Wextra", "-Wno-unused-parameter")
KDIR = os.path.join(HERE, "kernel")
NDQ = CffiKernel("trainer._ndq", os.path.abspath(__file__), (KDIR,), (KDIR,), (os.path.join(KDIR, "ndq.h"),), "NDQ_",
                 CFLAGS)

ffibuilder = NDQ.make_ffibuilder()

if __name__ == "__main__":
    print(NDQ.build_inplace())
