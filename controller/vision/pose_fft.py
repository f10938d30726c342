"""FFT pose (the default): circular cross-correlation of polar area signatures.

The region's signature s_t(theta) (controller.vision.signature) equals the
reference's shifted by the rotation: s_t(theta) = scale**2 * s_r(theta + a).
The normalised circular cross-correlation of the mean-removed signatures is
computed by FFT in O(N log N) (MSM's shift search is O(N^2)); its integer peak
is refined to sub-sample precision by Newton's method on the correlation's
own Fourier series (exact interpolation of the band-limited signal). For
parts that are not mirror symmetric the mirrored reference is matched too and
the better match decides ``flipped``. Scale = sqrt(area ratio) of the soft
silhouettes; location = the region's sub-pixel area centroid.

Ambiguity: the pose is flagged when another, non-equivalent rotation (or the
other side up) explains the region almost as well as the best one.
"""
from __future__ import annotations

import cmath
import math

import numpy as np

from controller.vision.library import LibraryPart, region_signature
from controller.vision.pose import PoseEstimate, reduce_angle
from controller.vision.signature import N_THETA
from controller.vision.preprocess import Region

NEWTON_STEPS = 4
REFINE_HARMONICS = N_THETA // 2  # all: cutting harmonics off costs accuracy (measured)
#: a rival match is "as good" when its mismatch is below max(AMBIGUITY_FACTOR * best, AMBIGUITY_MARGIN);
#: renders of the library's parts match at <= 0.009 with rivals >= 0.04 (a part whose 180-deg rival
#: is below 0.05 is measured 2-fold symmetric, so the flag marks the nearly symmetric band)
AMBIGUITY_FACTOR = 3.0
AMBIGUITY_MARGIN = 0.03
_RIVAL_EXCLUSION_DEG = 12.0


def _normalised(s: np.ndarray) -> np.ndarray:
    d = s - s.mean()
    n = math.sqrt(float(np.dot(d, d)))
    return d / n if n > 0 else d


def _phasors(omega: float, tau: float, m: int) -> np.ndarray:
    """exp(j * omega * k * tau) for k = 0..m-1 as powers of one phasor (a cumulative product costs
    half as much as m complex exponentials; its error stays ~m ulp)."""
    z = np.full(m, cmath.exp(1j * omega * tau))
    z[0] = 1.0
    return np.cumprod(z)


def _refine(spec: np.ndarray, n: int, tau0: float) -> tuple[float, float]:
    """Maximise c(tau) = irfft(spec)(tau) near tau0 by Newton steps; returns (tau, c(tau)).

    c(tau) = (1/n) sum_m w_m Re(spec_m exp(j omega m tau)), w = 1 for DC (and Nyquist), else 2.
    """
    spec = spec[:REFINE_HARMONICS + 1]
    m = len(spec)
    w = np.full(m, 2.0)
    w[0] = 1.0
    if n % 2 == 0 and m == n // 2 + 1:
        w[-1] = 1.0
    a = spec * w
    omega = 2.0 * math.pi / n
    om = omega * np.arange(m, dtype=np.float64)
    om2 = om * om
    tau = tau0
    for _ in range(NEWTON_STEPS):
        e = a * _phasors(omega, tau, m)
        d1 = -float(np.dot(om, e.imag))  # d/dtau Re(a e^{j om tau}) = -om Im(...)
        d2 = -float(np.dot(om2, e.real))
        if d2 >= 0:
            break
        step = max(-1.0, min(1.0, -d1 / d2))
        tau += step
        if abs(step) < 1e-7:
            break
    value = float(np.dot(a, _phasors(omega, tau, m)).real) / n
    return tau, value


def signature_spectrum(signature: np.ndarray) -> np.ndarray:
    """rfft of the mean-removed, unit-energy signature (what the correlation needs of a signature)."""
    return np.fft.rfft(_normalised(signature))


def match_spectra(target: np.ndarray, reference: np.ndarray, n: int, symmetry: int = 1) -> tuple[float, float, float]:
    """``match_signatures`` on precomputed ``signature_spectrum`` values of signatures of length n."""
    spec = np.conj(target) * reference
    corr = np.fft.irfft(spec, n=n)
    k = int(np.argmax(corr))
    tau, value = _refine(spec, n, float(k))
    # best rival: the highest peak away from every symmetry-equivalent copy of the best
    period = n / max(1, symmetry)
    excl = _RIVAL_EXCLUSION_DEG / 360.0 * n
    idx = np.arange(n)
    off = (idx - tau) % period
    rival = corr[np.minimum(off, period - off) > excl]
    rival_value = float(rival.max()) if rival.size else -1.0
    return tau * 360.0 / n, 1.0 - value, 1.0 - rival_value


def match_signatures(target: np.ndarray, reference: np.ndarray, symmetry: int = 1) -> tuple[float, float, float]:
    """(angle_deg CCW, mismatch of the best rotation, mismatch of the best non-equivalent rival).

    Mismatch = 1 - normalised correlation (0 = identical shape).
    """
    return match_spectra(signature_spectrum(target), signature_spectrum(reference), len(target), symmetry)


def is_ambiguous(best: float, rivals: list[float]) -> bool:
    """True when a rival (another rotation, or the other side up) matches nearly as well as the best."""
    return bool(rivals) and min(rivals) < max(AMBIGUITY_FACTOR * best, AMBIGUITY_MARGIN)


def estimate_pose(region: Region, part: LibraryPart) -> PoseEstimate:
    """Pose of ``region`` as an instance of ``part`` (FFT signature correlation)."""
    sig = region_signature(region)
    spec = signature_spectrum(sig)
    k = part.symmetry
    options = [(False, part.spectrum)]
    if not part.mirror_symmetric:
        options.append((True, part.spectrum_mirrored))
    results = [(flip, *match_spectra(spec, ref, len(sig), k)) for flip, ref in options]
    results.sort(key=lambda r: r[2])
    flipped, angle, best, rival = results[0]
    ambiguous = is_ambiguous(best, [rival] + [r[2] for r in results[1:]])
    scale = math.sqrt(region.area_px / part.area_px)
    return PoseEstimate(reduce_angle(angle, k), scale, flipped, region.centroid_px, best, ambiguous)
