"""cffi builder (out-of-line, API mode) of the relay firmware: module ``firmware._rfw``
(``firmware.cffi_kernel``).

Used by the package install (``setup.py``: ``cffi_modules=["firmware/build_cffi.py:ffibuilder", ...]``) and
lazily by ``firmware/rfw.py`` (``RFW.load()``) when the compiled module is missing or older than the C
sources. The C sources (firmware/src, and firmware/gen: the CAN frame pack/unpack cantools generates from
emulator/can/nestrelay.dbc) are compiled with the flags of ``firmware/Makefile``.
"""

from __future__ import annotations

import os

from firmware.cffi_kernel import CffiKernel

HERE = os.path.dirname(os.path.abspath(__file__))
INCLUDE = os.path.join(HERE, "include")
SRC = os.path.join(HERE, "src")
GEN = os.path.join(HERE, "gen")
CFLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-O2", "-ffp-contract=off")
# cffi's generated wrapper converts object pointers to function pointers (ISO C forbids it, -Wpedantic)
# and distutils has no per-source flags, so the extension is built with every Makefile flag except
# -Wpedantic; code generation is the same (-std=c99 -O2 -ffp-contract=off, no fast-math). The
# Makefile build (tests/test_firmware.py) holds the firmware sources to -Wpedantic -Werror.
EXT_CFLAGS = tuple(f for f in CFLAGS if f != "-Wpedantic") + ("-fno-fast-math",)
HEADERS = (os.path.join(INCLUDE, "rfw_tables.h"), os.path.join(INCLUDE, "rfw.h"), os.path.join(GEN, "rfw_can.h"))
RFW = CffiKernel("firmware._rfw", os.path.abspath(__file__), (SRC, GEN), (INCLUDE, SRC, GEN), HEADERS, "RFW_",
                 EXT_CFLAGS)

ffibuilder = RFW.make_ffibuilder()

if __name__ == "__main__":
    print(RFW.build_inplace())
