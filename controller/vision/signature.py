"""Polar area signature of a soft silhouette, and symmetry detection from it.

The signature s(theta) is the part's area per radian in the direction theta
about its centroid: s(theta) = sum over rho of coverage(rho, theta) * rho * d_rho,
sampled at N_THETA angles (image frame: theta from +x towards +y, i.e.
clockwise on screen). It is exactly rotation covariant (a rotation by a deg
counter-clockwise on screen shifts it by a deg), scales with scale**2, and
is defined for any shape (no star-shape assumption). Bilinear sampling of the
soft coverage makes it sub-pixel.
"""
from __future__ import annotations

import cv2
import numpy as np

N_THETA = 720  # divisible by 2, 3, 4, 5, 6, 8, 9, 10, 12
D_RHO_PX = 0.5
MAX_SYMMETRY = 24
SYMMETRY_TOLERANCE = 0.025  # energy fraction of the harmonics a k-fold symmetry forbids (texture at
# the edge leaves ~1 % in a truly symmetric part's reference)
MIRROR_TOLERANCE = 0.015


def radial_signature(coverage: np.ndarray, centre_xy: tuple[float, float], radius_px: float,
                     n_theta: int = N_THETA) -> np.ndarray:
    """Area per radian s(theta_i), theta_i = 2*pi*i/n_theta, about ``centre_xy`` (coverage px)."""
    max_r = float(radius_px) + 2.0
    n_rho = max(8, int(np.ceil(max_r / D_RHO_PX)))
    polar = cv2.warpPolar(coverage.astype(np.float32, copy=False), (n_rho, n_theta), centre_xy, max_r,
                          cv2.INTER_LINEAR | cv2.WARP_POLAR_LINEAR | cv2.WARP_FILL_OUTLIERS)
    d_rho = max_r / n_rho
    rho = (np.arange(n_rho, dtype=np.float32) + 0.0) * d_rho
    return (polar @ rho).astype(np.float64) * d_rho


def mirrored(signature: np.ndarray) -> np.ndarray:
    """Signature of the shape mirrored left-right (x -> -x): s'(theta) = s(pi - theta)."""
    n = len(signature)
    return signature[(n // 2 - np.arange(n)) % n]


def _harmonic_energy(signature: np.ndarray) -> np.ndarray:
    spec = np.fft.rfft(signature - signature.mean())
    return np.abs(spec[1:]) ** 2  # index m-1 <-> harmonic m


def symmetry_order(signature: np.ndarray, tolerance: float = SYMMETRY_TOLERANCE) -> int:
    """The largest k <= MAX_SYMMETRY such that the shape looks the same turned by 360/k deg (1 if none)."""
    e = _harmonic_energy(signature)
    total = e.sum()
    if total <= 0:
        return 1
    m = np.arange(1, len(e) + 1)
    for k in range(MAX_SYMMETRY, 1, -1):
        if e[m % k != 0].sum() / total < tolerance:
            return k
    return 1


def mirror_residual(signature: np.ndarray) -> float:
    """Min over axes of the relative squared difference between the shape and its mirror image."""
    s = signature - signature.mean()
    t = mirrored(signature) - signature.mean()
    corr = np.fft.irfft(np.conj(np.fft.rfft(s)) * np.fft.rfft(t), n=len(s))
    energy = float(np.dot(s, s))
    return float(max(0.0, 1.0 - corr.max() / energy)) if energy > 0 else 0.0


def is_mirror_symmetric(signature: np.ndarray, tolerance: float = MIRROR_TOLERANCE) -> bool:
    return mirror_residual(signature) < tolerance
