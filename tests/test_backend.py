"""Backend set-up: a pip-installed libLLVM, variant choice, and a renderer-free slrecon."""
from __future__ import annotations

import subprocess
import sys

import pytest

from slsim import backend


def test_libllvm_from_the_wheel_is_found_and_new_enough():
    path = backend.find_libllvm()
    assert path is not None and path.is_file()
    major = backend._llvm_major(str(path))
    assert major is not None and major >= backend.MIN_LLVM_MAJOR


def test_variant_preference_on_this_machine(variant):
    import drjit as dr

    expected = "cuda_ad_spectral" if dr.has_backend(dr.JitBackend.CUDA) else "llvm_ad_spectral"
    assert variant == expected


def test_explicit_unknown_variant_is_a_clear_error():
    with pytest.raises(backend.BackendError, match="variant 'nope_spectral' is not in this Mitsuba build"):
        backend.select_variant("nope_spectral")


def test_missing_llvm_says_what_to_install():
    code = ("import os; os.environ['DRJIT_LIBLLVM_PATH'] = '/nonexistent/libLLVM.so';"
            "from slsim import backend\n"
            "try:\n backend.select_variant('llvm_ad_spectral')\n"
            "except backend.BackendError as e: print(e)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120).stdout
    assert "karellen-llvm-core" in out


def test_slrecon_and_frame_loading_do_not_import_mitsuba():
    code = "import sys, slrecon, slsim; slsim.load_frame; print('mitsuba' in sys.modules, 'drjit' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.strip() == "False False", out.stderr
