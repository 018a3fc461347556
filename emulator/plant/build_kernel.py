"""cffi builder (out-of-line, API mode) of the plant solver's fused iteration kernel:
module ``emulator.plant._kernel``.

Used by the package install (``setup.py``: ``cffi_modules=[..., "emulator/plant/build_kernel.py:ffibuilder"]``)
and lazily on first use by ``emulator/plant/solver.py`` (:func:`build_inplace`) when the compiled module is missing
or older than the C sources. Portable flags: ``-std=c99 -O3`` (the lane loops vectorise), no ``-march``, no fast-math.
"""

from __future__ import annotations

import os
import re

import cffi

HERE = os.path.dirname(os.path.abspath(__file__))
KDIR = os.path.join(HERE, "kernel")
HEADERS = ("nrk.h",)
# -O3: the lane loops (one SIMD vector of episodes) vectorise; -fno-math-errno lets sqrt vectorise, and
# -fno-trapping-math lets a lane loop's selects by floating-point comparisons (the load model's clips and
# segments) become vector blends: with trapping math the compiler keeps them as branches and the loop
# scalar. Neither changes a computed value (no fast-math: no reassociation, reciprocals or finite-only)
CFLAGS = ["-std=c99", "-O3", "-ffp-contract=fast", "-fno-fast-math", "-fno-math-errno", "-fno-trapping-math", "-Wall",
          "-Wextra", "-Wno-unused-parameter"]
_INT_DEFINE = re.compile(r"^#define\s+(NRK_\w+)\s+(\d+)\b")


def sources() -> list[str]:
    return sorted(os.path.join(KDIR, f) for f in os.listdir(KDIR) if f.endswith(".c"))


def dependencies() -> list[str]:
    """Every file the compiled module depends on (for staleness checks)."""
    deps = sources() + sorted(os.path.join(KDIR, f) for f in os.listdir(KDIR) if f.endswith(".h"))
    return deps + [os.path.abspath(__file__)]


def cdef_text() -> str:
    """nrk.h as cffi declarations: comments, includes and guards removed, integer #defines kept."""
    out: list[str] = []
    for h in HEADERS:
        with open(os.path.join(KDIR, h), encoding="utf-8") as f:
            text = re.sub(r"/\*.*?\*/", "", f.read(), flags=re.S)
        for line in text.splitlines():
            s = line.strip()
            if s.startswith("#"):
                m = _INT_DEFINE.match(s)
                if m:
                    out.append(f"#define {m.group(1)} {m.group(2)}")
                continue
            if s:
                out.append(line)
    return "\n".join(out) + "\n"


def make_ffibuilder(absolute: bool = False) -> cffi.FFI:
    """The builder; setuptools wants source paths relative to the project root (the install's cwd),
    ``absolute=True`` (lazy in-place build, any cwd) uses absolute paths."""
    ffi = cffi.FFI()
    ffi.cdef(cdef_text())
    rel = os.path.relpath(KDIR, os.getcwd())
    if absolute or rel.startswith(".."):
        srcs = sources()
    else:
        srcs = [os.path.join(rel, os.path.basename(p)) for p in sources()]
    ffi.set_source("emulator.plant._kernel", '#include "nrk.h"\n', sources=srcs, include_dirs=[KDIR],
                   extra_compile_args=CFLAGS, libraries=["m"])
    return ffi


def build_inplace() -> str:
    """Compile ``emulator.plant._kernel`` in a scratch directory under emulator/plant/build/ and move
    the module into emulator/plant/ atomically. Returns the module path."""
    import shutil
    import tempfile

    scratch_root = os.path.join(HERE, "build")
    os.makedirs(scratch_root, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cffi-kernel-", dir=scratch_root) as tmp:
        built = make_ffibuilder(absolute=True).compile(tmpdir=tmp, verbose=False)
        target = os.path.join(HERE, os.path.basename(built))
        staging = target + f".tmp{os.getpid()}"
        shutil.copy2(built, staging)
        os.replace(staging, target)
    return target


ffibuilder = make_ffibuilder()

if __name__ == "__main__":
    print(build_inplace())
