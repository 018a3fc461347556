"""One way to build and load a C kernel as a cffi extension (out-of-line, API mode): the plant solver's
(``emulator/plant/build_kernel.py``) and the DQN step's (``trainer/build_kernel.py``).

A ``CffiKernel`` names the module, its C directory (every ``.c`` there is a source, every ``.h`` a
dependency), the public headers (their declarations and integer ``#define``s with the kernel's prefix
become the cffi ``cdef``) and the compile flags. The package install builds it (``setup.py``:
``cffi_modules``); ``load`` builds it in place on first use when the compiled module is missing or older
than its sources (a scratch directory, then an atomic move), and imports it.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import re
import shutil
import sys
import tempfile
from dataclasses import dataclass

import cffi


@dataclass(frozen=True)
class CffiKernel:
    module: str              # dotted name of the compiled module, e.g. "emulator.plant._kernel"
    kdir: str                # absolute path of the C sources
    headers: tuple[str, ...]  # public headers in kdir, in cdef order
    prefix: str              # the kernel's symbol prefix: its integer #defines are kept in the cdef
    cflags: tuple[str, ...]
    builder: str             # absolute path of the builder module (a dependency)

    @property
    def package_dir(self) -> str:
        """The directory the compiled module lives in (its package's)."""
        return os.path.dirname(self.kdir)

    def sources(self) -> list[str]:
        return sorted(os.path.join(self.kdir, f) for f in os.listdir(self.kdir) if f.endswith(".c"))

    def dependencies(self) -> list[str]:
        """Every file the compiled module depends on (for staleness checks)."""
        deps = self.sources() + sorted(os.path.join(self.kdir, f) for f in os.listdir(self.kdir) if f.endswith(".h"))
        return deps + [os.path.abspath(__file__), self.builder]

    def cdef_text(self) -> str:
        """The headers as cffi declarations: comments, includes and guards removed, the prefix's integer
        #defines kept."""
        define = re.compile(rf"^#define\s+({re.escape(self.prefix)}\w+)\s+(\d+)\b")
        out: list[str] = []
        for h in self.headers:
            with open(os.path.join(self.kdir, h), encoding="utf-8") as f:
                text = re.sub(r"/\*.*?\*/", "", f.read(), flags=re.S)
            for line in text.splitlines():
                s = line.strip()
                if s.startswith("#"):
                    m = define.match(s)
                    if m:
                        out.append(f"#define {m.group(1)} {m.group(2)}")
                    continue
                if s:
                    out.append(line)
        return "\n".join(out) + "\n"

    def make_ffibuilder(self, absolute: bool = False) -> cffi.FFI:
        """The builder; setuptools wants source paths relative to the project root (the install's cwd),
        ``absolute=True`` (lazy in-place build, any cwd) uses absolute paths."""
        ffi = cffi.FFI()
        ffi.cdef(self.cdef_text())
        rel = os.path.relpath(self.kdir, os.getcwd())
        if absolute or rel.startswith(".."):
            srcs = self.sources()
        else:
            srcs = [os.path.join(rel, os.path.basename(p)) for p in self.sources()]
        preamble = "".join(f'#include "{h}"\n' for h in self.headers)
        ffi.set_source(self.module, preamble, sources=srcs, include_dirs=[self.kdir],
                       extra_compile_args=list(self.cflags), libraries=["m"])
        return ffi

    def build_inplace(self) -> str:
        """Compile the module in a scratch directory under ``<package>/build/`` and move it into the
        package directory atomically. Returns the module path."""
        scratch_root = os.path.join(self.package_dir, "build")
        os.makedirs(scratch_root, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="cffi-kernel-", dir=scratch_root) as tmp:
            built = self.make_ffibuilder(absolute=True).compile(tmpdir=tmp, verbose=False)
            target = os.path.join(self.package_dir, os.path.basename(built))
            staging = target + f".tmp{os.getpid()}"
            shutil.copy2(built, staging)
            os.replace(staging, target)
        return target

    def load(self):
        """The compiled module, built here first when it is missing or older than its sources (a module
        installed elsewhere is used as it is). Raises whatever the build or the import raises."""
        spec = importlib.util.find_spec(self.module)
        stale = spec is None or spec.origin is None
        if not stale and os.path.dirname(os.path.abspath(spec.origin)) == self.package_dir:
            deps = [p for p in self.dependencies() if os.path.exists(p)]
            stale = bool(deps) and max(os.path.getmtime(p) for p in deps) > os.path.getmtime(spec.origin)
        if stale:
            self.build_inplace()
            importlib.invalidate_caches()
            sys.modules.pop(self.module, None)
        return importlib.import_module(self.module)
