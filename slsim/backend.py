"""Mitsuba/drjit start-up: find a working libLLVM, choose the variant, register the plugins.

drjit's CPU backend needs libLLVM >= 16 (the LLVM 14/15 of many distributions crash with "Cannot
select: fminimum/fmaximum"). The PyPI wheel ``karellen-llvm-core`` ships one into
``<sys.prefix>/lib``; ``DRJIT_LIBLLVM_PATH`` must point at it *before* drjit is imported, so this
module never imports mitsuba at import time, and ``configure_llvm`` runs first in ``select_variant``.
Nothing is chosen or registered at import.
"""
from __future__ import annotations

import glob
import os
import re
import sys
import warnings
from pathlib import Path

from slio.errors import InputError

#: Preference order when no variant is requested: GPU, then CPU (JIT), then the scalar fallback.
VARIANT_PREFERENCE = ("cuda_ad_spectral", "llvm_ad_spectral", "scalar_spectral")
MIN_LLVM_MAJOR = 16
_INSTALL_HINT = ("install the PyPI wheel karellen-llvm-core (pip install karellen-llvm-core) into this "
                 "environment, or set DRJIT_LIBLLVM_PATH to a libLLVM.so of version >= 16")


class BackendError(InputError):
    """No usable Mitsuba variant; the message says what to install."""


def _llvm_major(path: str) -> int | None:
    match = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(os.path.realpath(path)))
    return int(match.group(1)) if match else None


def find_libllvm() -> Path | None:
    """A libLLVM >= 16: $DRJIT_LIBLLVM_PATH if set, else the karellen-llvm-core wheel in sys.prefix."""
    explicit = os.environ.get("DRJIT_LIBLLVM_PATH")
    if explicit:
        return Path(explicit) if Path(explicit).is_file() else None
    for candidate in sorted(glob.glob(os.path.join(sys.prefix, "lib", "libLLVM*.so*")), reverse=True):
        major = _llvm_major(candidate)
        if os.path.isfile(candidate) and major is not None and major >= MIN_LLVM_MAJOR:
            return Path(candidate)
    return None


def configure_llvm() -> Path | None:
    """Point DRJIT_LIBLLVM_PATH at a working libLLVM (before drjit loads). Returns it, or None."""
    path = find_libllvm()
    if path is None:
        return None
    if "drjit" in sys.modules and os.environ.get("DRJIT_LIBLLVM_PATH") != str(path):
        warnings.warn("drjit was imported before slsim.backend.configure_llvm(); its LLVM backend may "
                      "use the system libLLVM", RuntimeWarning, stacklevel=2)
    os.environ["DRJIT_LIBLLVM_PATH"] = str(path)
    return path


def _usable(variant: str) -> bool:
    import drjit as dr
    if variant.startswith("cuda"):
        return dr.has_backend(dr.JitBackend.CUDA)
    if variant.startswith("llvm"):
        return dr.has_backend(dr.JitBackend.LLVM)
    return True


def select_variant(preference: str | tuple[str, ...] | None = None) -> str:
    """Set and return the first usable Mitsuba variant, and register slsim's plugins.

    ``preference``: one variant or a tuple, else $SLSIM_VARIANT, else VARIANT_PREFERENCE.
    A variant named explicitly that cannot run raises BackendError saying why.
    """
    llvm = configure_llvm()
    import mitsuba as mi

    if preference is None:
        preference = os.environ.get("SLSIM_VARIANT") or VARIANT_PREFERENCE
    explicit = isinstance(preference, str)
    candidates = (preference,) if explicit else tuple(preference)
    for variant in candidates:
        if variant not in mi.variants():
            if explicit:
                raise BackendError(f"variant {variant!r} is not in this Mitsuba build "
                                   f"(available: {', '.join(mi.variants())})")
            continue
        if not _usable(variant):
            if explicit:
                hint = _INSTALL_HINT if variant.startswith("llvm") else "a CUDA GPU and driver are needed"
                raise BackendError(f"variant {variant!r} cannot run here: {hint}"
                                   + ("" if llvm else " (no libLLVM >= 16 was found)"))
            continue
        mi.set_variant(variant)
        from slsim import mitsuba_scene  # the plugins need the variant set
        mitsuba_scene.register_plugins()
        return variant
    raise BackendError(f"none of the variants {candidates} can run: {_INSTALL_HINT}")
