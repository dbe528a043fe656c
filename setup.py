"""The compiled part of slrecon (its metadata is in pyproject.toml): the decoder's inner loops,
slrecon/_kernels.pyx, built with Cython when the package is installed.

``-ffp-contract=off``: no fused multiply-adds, whatever flags the Python build or the environment
add (e.g. -march=x86-64-v3): the kernels then round as their plain C says on every x86-64 CPU, as
the numpy references in tests/ assume."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("slrecon._kernels", ["slrecon/_kernels.pyx"], extra_compile_args=["-ffp-contract=off"])])
