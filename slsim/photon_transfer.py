"""The EMVA 1288 photon-transfer method: a sensor's gain, read noise, dark current and saturation
measured from pairs of flat and dark frames, as a camera is characterised on the bench. Used to
check slsim.sensor against the values it was given (tests/slsim/test_sensor.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PhotonTransfer", "photon_transfer"]


@dataclass(frozen=True, eq=False)
class PhotonTransfer:
    """EMVA 1288 photon-transfer results.

    ``table``: per exposure, ascending, (n,) arrays ``exposure_s``, ``mu_y_dn`` / ``var_y_dn2``
    (mean and temporal variance of the flat pair), ``mu_dark_dn`` / ``var_dark_dn2`` (the dark
    pair), ``in_fit`` (bool, the points used for K).
    """

    gain_dn_per_e: float
    read_noise_e: float
    dark_current_e_per_s: float
    saturation_dn: float          # mu_y - mu_dark at the maximum of the temporal variance
    table: dict[str, np.ndarray]


def _pair_statistics(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """Mean and temporal variance var(A - B) / 2 (EMVA 1288) of two frames of the same scene, DN."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return 0.5 * (a.mean() + b.mean()), 0.5 * float(np.var(a - b))


def photon_transfer(frames_by_exposure: dict[float, tuple[np.ndarray, np.ndarray]],
                    dark_by_exposure: dict[float, tuple[np.ndarray, np.ndarray]], *,
                    linear_fraction: float = 0.7) -> PhotonTransfer:
    """EMVA 1288 estimates from pairs of flat frames and pairs of dark frames at each exposure (s).

    K: least-squares slope, through the origin, of var_y - var_dark against mu_y - mu_dark over the
    points at most ``linear_fraction`` (70 %) of saturation, saturation being mu_y - mu_dark where
    the temporal variance peaks. Read noise: sqrt(var_dark - 1/12) / K at the shortest exposure
    (1/12 DN^2: quantisation; 0 if below). Dark current: slope of mu_dark against exposure, / K.
    """
    if set(frames_by_exposure) != set(dark_by_exposure) or len(frames_by_exposure) < 3:
        raise ValueError("photon_transfer: expected flat and dark pairs at the same >= 3 exposures")
    t = np.array(sorted(frames_by_exposure), dtype=np.float64)
    mu_y, var_y = np.array([_pair_statistics(*frames_by_exposure[x]) for x in t]).T
    mu_dark, var_dark = np.array([_pair_statistics(*dark_by_exposure[x]) for x in t]).T
    signal, variance = mu_y - mu_dark, var_y - var_dark
    saturation = float(signal[np.argmax(variance)])
    in_fit = signal <= linear_fraction * saturation
    if np.count_nonzero(in_fit) < 2:
        raise ValueError(f"photon_transfer: fewer than 2 exposures below {linear_fraction:.0%} of saturation")
    gain = float(np.sum(signal[in_fit] * variance[in_fit]) / np.sum(signal[in_fit] ** 2))
    read_noise = math.sqrt(max(var_dark[0] - 1 / 12, 0.0)) / gain
    dark_current = float(np.polyfit(t, mu_dark, 1)[0]) / gain
    table = {"exposure_s": t, "mu_y_dn": mu_y, "var_y_dn2": var_y, "mu_dark_dn": mu_dark,
             "var_dark_dn2": var_dark, "in_fit": in_fit}
    return PhotonTransfer(gain_dn_per_e=gain, read_noise_e=read_noise, dark_current_e_per_s=dark_current,
                          saturation_dn=saturation, table=table)
