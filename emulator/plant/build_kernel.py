"""cffi builder (out-of-line, API mode) of the plant solver's fused iteration kernel:
module ``emulator.plant._kernel`` (``firmware.cffi_kernel``).

Used by the package install (``setup.py``: ``cffi_modules=[..., "emulator/plant/build_kernel.py:ffibuilder"]``)
and lazily on first use by ``emulator/plant/solver.py`` (``PLANT.load()``) when the compiled module is missing
or older than the C sources. Portable flags: ``-std=c99 -O3`` (the lane loops vectorise), no ``-march``, no fast-math.
"""

from __future__ import annotations

import os

from firmware.cffi_kernel import CffiKernel

HERE = os.path.dirname(os.path.abspath(__file__))
# -O3: the lane loops (one SIMD vector of episodes) vectorise; -fno-math-errno lets sqrt vectorise, and
# -fno-trapping-math lets a lane loop's selects by floating-point comparisons (the load model's clips and
# segments) become vector blends: with trapping math the compiler keeps them as branches and the loop
# scalar. Neither changes a computed value (no fast-math: no reassociation, reciprocals or finite-only)
CFLAGS = ("-std=c99", "-O3", "-ffp-contract=fast", "-fno-fast-math", "-fno-math-errno", "-fno-trapping-math", "-Wall",
          "-Wextra", "-Wno-unused-parameter")
KDIR = os.path.join(HERE, "kernel")
PLANT = CffiKernel("emulator.plant._kernel", os.path.abspath(__file__), (KDIR,), (KDIR,),
                   (os.path.join(KDIR, "nrk.h"),), "NRK_", CFLAGS)

ffibuilder = PLANT.make_ffibuilder()

if __name__ == "__main__":
    print(PLANT.build_inplace())
