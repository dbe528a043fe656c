"""The compiled parts (the package's metadata is in pyproject.toml): the decoder's inner loops, and the
simulator's camera inverse, one Cython module beside each stage that calls it (``KERNEL_MODULES``),
built when the package is installed; slrecon/__init__.py checks that its own are.

Each kernel is a loop nest that numpy could only express with large temporary arrays or a Python
loop per spot. Not numba: loading llvmlite's LLVM into a process that runs Mitsuba's LLVM backend
(drjit) breaks drjit's code generation ("LLVM ERROR: Cannot select"), and slbench renders and
decodes in one process.

``-ffp-contract=off``: no fused multiply-adds, whatever flags the Python build or the environment
add (e.g. -march=x86-64-v3): the kernels then round as their plain C says on every x86-64 CPU, as
the numpy references in tests/ assume."""
from setuptools import Extension, setup

#: each module is compiled from the .pyx of the same dotted path
KERNEL_MODULES = [
    "slrecon._preprocess_kernels",  # preprocess (and decode's colours): block means, halo sums, segment sums
    "slrecon.segment._kernels",     # segment: noise differences, H-maxima, watershed, spot mask and measures
    "slrecon._identify_kernels",    # identify: neighbour-stack alignment
    "slrecon._geometry_kernels",    # geometry: point-to-polyline (epipolar) distances
    "slsim._camera_kernels",        # camera: the distortion's fixed-point inverse (pixel rays)
]

setup(ext_modules=[Extension(name, [name.replace(".", "/") + ".pyx"], extra_compile_args=["-ffp-contract=off"])
                   for name in KERNEL_MODULES])
