"""setuptools shim: pyproject.toml holds the project metadata; this adds the cffi extensions
(``firmware._rfw``, the relay firmware, and ``emulator.plant._kernel``, the plant solver's iteration
kernel, and ``trainer._ndq``, the DQN gradient step's kernel), which pyproject.toml cannot express."""

import os
import sys

from setuptools import setup

# the builders import the project's own firmware.cffi_kernel: an isolated build does not put the
# project root on sys.path
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

setup(cffi_modules=["firmware/build_cffi.py:ffibuilder", "emulator/plant/build_kernel.py:ffibuilder",
                     "trainer/build_kernel.py:ffibuilder"])
