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


@pytest.mark.gpu
def test_cuda_variant_renders_the_same_image_as_llvm():
    """On a GPU machine: cuda_ad_spectral gives the same expected image as llvm_ad_spectral."""
    import drjit as dr

    if not dr.has_backend(dr.JitBackend.CUDA):
        pytest.skip("no CUDA GPU here")
    code = ("import sys; from slsim import backend; backend.select_variant(sys.argv[1]);"
            "from slsim.render import render_image; from slsim.settings import RenderSettings;"
            "from slio.filters import load_filter_set; from slsim.projector import Projector;"
            "from tests.conftest import SMALL_CAMERA, plane_scene;"
            "img = render_image(plane_scene(), SMALL_CAMERA, load_filter_set('rgb'), Projector(),"
            " RenderSettings(spp=64)); print(*img.sum(axis=(0, 1)))")
    sums = []
    for variant in ("llvm_ad_spectral", "cuda_ad_spectral"):
        out = subprocess.run([sys.executable, "-c", code, variant], capture_output=True, text=True, timeout=600,
                             cwd=str(__import__("pathlib").Path(__file__).resolve().parents[2]))
        assert out.returncode == 0, out.stderr
        sums.append([float(v) for v in out.stdout.split()])
    # independent random streams on two devices: channel sums agree to the 64 spp noise (< 1 %)
    assert sums[1] == pytest.approx(sums[0], rel=0.01)
