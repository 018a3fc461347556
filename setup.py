"""setuptools shim: pyproject.toml holds the project metadata; this adds the cffi extensions
(``firmware._rfw``, the relay firmware, and ``emulator.plant._kernel``, the plant solver's iteration
kernel, and ``trainer._ndq``, the DQN gradient step's kernel), which pyproject.toml cannot express."""

from setuptools import setup

setup(cffi_modules=["firmware/build_cffi.py:ffibuilder", "emulator/plant/build_kernel.py:ffibuilder",
                     "trainer/build_kernel.py:ffibuilder"])
