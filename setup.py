"""The compiled part of slrecon (its metadata is in pyproject.toml): the decoder's inner loops,
slrecon/_kernels.pyx, built with Cython when the package is installed."""
from setuptools import Extension, setup

setup(ext_modules=[Extension("slrecon._kernels", ["slrecon/_kernels.pyx"])])
