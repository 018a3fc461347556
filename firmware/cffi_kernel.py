"""One way to build and load a C kernel as a cffi extension (out-of-line, API mode): the relay firmware's
(``firmware/build_cffi.py``), the plant solver's (``emulator/plant/build_kernel.py``) and the DQN step's
(``trainer/build_kernel.py``). It lives in the lowest layer (firmware imports nothing of the project) so
that every layer may use it.

A ``CffiKernel`` names the module, its source directories (every ``.c`` there is a source), its include
directories (every ``.h`` there a dependency), the public headers (their declarations and integer
``#define``s with the kernel's prefix become the cffi ``cdef``) and the compile flags. The package install
builds it (``setup.py``: ``cffi_modules``); ``load`` builds it in place on first use when the compiled
module is missing or older than its sources (a scratch directory, then an atomic move), and imports it.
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
    module: str                     # dotted name of the compiled module, e.g. "emulator.plant._kernel"
    builder: str                    # absolute path of the builder module; its directory is the module's package
    src_dirs: tuple[str, ...]       # absolute paths: every .c in them is compiled
    include_dirs: tuple[str, ...]   # absolute paths: the compiler's include path; every .h in them a dependency
    headers: tuple[str, ...]        # absolute paths of the public headers, in cdef order (the preamble includes them)
    prefix: str                     # the kernel's symbol prefix: its integer #defines are kept in the cdef
    cflags: tuple[str, ...]

    @property
    def package_dir(self) -> str:
        """The directory the compiled module lives in (its package's, the builder's)."""
        return os.path.dirname(self.builder)

    def sources(self) -> list[str]:
        return sorted(os.path.join(d, f) for d in self.src_dirs for f in os.listdir(d) if f.endswith(".c"))

    def dependencies(self) -> list[str]:
        """Every file the compiled module depends on (for staleness checks)."""
        dirs = dict.fromkeys(self.src_dirs + self.include_dirs)
        hdrs = {os.path.join(d, f) for d in dirs for f in os.listdir(d) if f.endswith(".h")} | set(self.headers)
        return self.sources() + sorted(hdrs) + [os.path.abspath(__file__), self.builder]

    def cdef_text(self) -> str:
        """The headers as cffi declarations: comments, includes, guards and ``#ifdef __cplusplus`` blocks
        removed, the prefix's integer #defines kept (decimal or hex, an optional ``u`` and parentheses)."""
        define = re.compile(rf"^#define\s+({re.escape(self.prefix)}\w+)\s+\(?(0x[0-9A-Fa-f]+|\d+)u?\)?(\s|$)")
        out: list[str] = []
        for h in self.headers:
            with open(h, encoding="utf-8") as f:
                text = re.sub(r"/\*.*?\*/", "", f.read(), flags=re.S)
            in_cplusplus = False
            for line in text.splitlines():
                s = line.strip()
                if s.startswith("#ifdef __cplusplus"):
                    in_cplusplus = True
                elif in_cplusplus:
                    in_cplusplus = not s.startswith("#endif")
                elif s.startswith("#"):
                    m = define.match(s)
                    if m:
                        out.append(f"#define {m.group(1)} {int(m.group(2), 0)}")
                elif s:
                    out.append(line)
        return "\n".join(out) + "\n"

    def make_ffibuilder(self, absolute: bool = False) -> cffi.FFI:
        """The builder; setuptools wants source paths relative to the project root (the install's cwd),
        ``absolute=True`` (lazy in-place build, any cwd) uses absolute paths."""
        ffi = cffi.FFI()
        ffi.cdef(self.cdef_text())
        srcs = self.sources()
        if not absolute and not any(os.path.relpath(p, os.getcwd()).startswith("..") for p in srcs):
            srcs = [os.path.relpath(p, os.getcwd()) for p in srcs]
        preamble = "".join(f'#include "{os.path.basename(h)}"\n' for h in self.headers)
        ffi.set_source(self.module, preamble, sources=srcs, include_dirs=list(self.include_dirs),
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
