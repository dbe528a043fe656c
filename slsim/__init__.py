"""slsim: physically based simulator of the multispectral structured-light endoscope.

Stages, one module each: ``spectra`` (cited data) -> ``projector`` (probe physics) -> ``scene``
(shapes, rig) -> ``camera`` / ``sensor`` -> ``render`` (Mitsuba 3) and ``truth`` (ray casting)
-> ``spec`` (what determines a frame) -> ``pipeline`` (a labelled frame, written with slio.frame)
-> ``sweep`` / ``dataset`` (many frames, a Zarr store: ``slsim.open_dataset``). Importing slsim
only points drjit at a working libLLVM (``backend.configure_llvm``); no Mitsuba variant is chosen
until one is needed.
"""
from slio.frame import Frame, load_frame
from slsim import backend as _backend

_backend.configure_llvm()

__all__ = ["Frame", "load_frame", "open_dataset"]


def __getattr__(name: str):
    """``slsim.open_dataset``, imported on first use (zarr is not loaded by ``import slsim``)."""
    if name == "open_dataset":
        from slsim.dataset import open_dataset

        return open_dataset
    raise AttributeError(f"module 'slsim' has no attribute {name!r}")
