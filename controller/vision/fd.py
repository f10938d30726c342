"""Fourier-descriptor recognition (paper §2.2, Table 2).

The outer contour as complex numbers z = x + j*y (resampled to FD_POINTS
points equally spaced by arc length, oriented so that F(1) is the dominant
harmonic), its FFT F(k); translation removed by F(0) = 0, scale by dividing
by |F(1)|, rotation and starting point by taking magnitudes. The descriptor
keeps harmonics k = -K..K except 0 and 1. The distance to a library part is
the least-squares (sum of squared differences) error of the descriptors.

Magnitudes are unchanged by mirroring (a flipped part has the same
descriptor), so flipped parts are recognised without extra work.

    fourier_descriptor(contour_px) -> np.ndarray
    fd_distances(descriptor, library) -> dict[str, float]
    make_recogniser(library) -> Callable[[Region, np.ndarray], Recognition]

Score calibration: score = 2 ** (-d / FD_REJECT_DISTANCE), so 0.5 at the
rejection threshold; a region whose best distance exceeds the threshold gets
label None (an unknown object, still an obstacle).
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from controller.vision.recognition import Recognition

if TYPE_CHECKING:
    from controller.vision.library import Library
    from controller.vision.preprocess import Region

FD_POINTS = 256
FD_HARMONICS = 16
#: least-squares FD distance at which score = 0.5 and beyond which a region is unknown: renders of
#: the library's own parts stay below 0.0007, distinct parts are more than 0.006 apart (bench/vision.py)
FD_REJECT_DISTANCE = 0.002


def resample_closed(contour: np.ndarray, n: int) -> np.ndarray:
    """``n`` points equally spaced by arc length along a closed polyline (N, 2)."""
    z = resample_closed_complex(contour, n)
    return np.stack([z.real, z.imag], axis=1)


def resample_closed_complex(contour: np.ndarray, n: int) -> np.ndarray:
    """``resample_closed`` as complex numbers x + j*y (np.interp interpolates both parts at once)."""
    p = np.asarray(contour, float)
    closed = np.empty(len(p) + 1, complex)
    closed.real[:-1], closed.imag[:-1] = p[:, 0], p[:, 1]
    closed[-1] = closed[0]
    s = np.zeros(len(closed))
    np.cumsum(np.abs(np.diff(closed)), out=s[1:])
    t = np.linspace(0.0, s[-1], n, endpoint=False)
    return np.interp(t, s, closed)


def fourier_descriptor(contour_px: np.ndarray, harmonics: int = FD_HARMONICS, points: int = FD_POINTS) -> np.ndarray:
    """Normalised FD magnitudes |F(k)|/|F(1)| for k = 2..K and -K..-1 (length 2K - 1)."""
    return fourier_descriptors([contour_px], harmonics, points)[0]


def fourier_descriptors(contours: "Sequence[np.ndarray]", harmonics: int = FD_HARMONICS,
                        points: int = FD_POINTS) -> np.ndarray:
    """``fourier_descriptor`` of several contours, (n, 2K - 1).

    Each contour is resampled to ``points`` points equally spaced by arc length, oriented so
    F(1) dominates, transformed and normalised; all at once: the contours are laid end to end
    along one arc-length axis (1 px apart) for one np.interp, then one FFT.
    """
    if not contours:
        return np.zeros((0, 2 * harmonics - 1))
    p = np.concatenate([np.asarray(c, float).reshape(-1, 2) for c in contours])
    sizes = np.array([len(c) for c in contours]) + 1  # with the closing point (the first again)
    ends = np.cumsum(sizes)
    # point j of the chain is the input point j - (contours before it); each closing point the first
    idx = np.arange(ends[-1]) - np.repeat(np.arange(len(sizes)), sizes)
    idx[ends - 1] = ends - sizes - np.arange(len(sizes))
    z = np.empty(len(idx), complex)
    z.real, z.imag = p[idx, 0], p[idx, 1]
    step = np.abs(np.diff(z))
    step[ends[:-1] - 1] = 1.0  # from one contour's closing point to the next contour's start
    s = np.zeros(len(z))
    np.cumsum(step, out=s[1:])
    start, length = s[ends - sizes], s[ends - 1]
    length = length - start
    t = start[:, None] + length[:, None] * (np.arange(points) / points)[None, :]
    zs = np.interp(t.ravel(), s, z).reshape(len(sizes), points)
    # y down: positive shoelace = increasing phase = F(1) dominant; shoelace = Im(sum conj(z_i) z_i+1) / 2
    clockwise = (np.conj(zs) * np.roll(zs, -1, axis=1)).sum(axis=1).imag < 0
    zs[clockwise] = zs[clockwise, ::-1]
    f = np.fft.fft(zs, axis=1)
    f[:, 0] = 0.0
    mag = np.abs(f) / np.maximum(np.abs(f[:, 1:2]), 1e-12)
    return np.concatenate([mag[:, 2:harmonics + 1], mag[:, -harmonics:]], axis=1)


def fd_distances(descriptor: np.ndarray, library: "Library", fd_matrix: np.ndarray | None = None
                 ) -> dict[str, float]:
    """Least-squares FD distance to every library part (``fd_matrix``: ``library.fd_matrix``, if at hand)."""
    m = library.fd_matrix if fd_matrix is None else fd_matrix
    d = ((m - descriptor[None, :]) ** 2).sum(axis=1)
    return {name: float(v) for name, v in zip(library.names, d.tolist())}


def fd_distance_matrix(regions: "Sequence[Region]", fd_matrix: np.ndarray) -> np.ndarray:
    """(n regions, n parts) least-squares FD distances of the regions' contours to the rows of ``fd_matrix``."""
    if not regions:
        return np.zeros((0, len(fd_matrix)))
    desc = fourier_descriptors([r.contour_px for r in regions])
    return ((desc[:, None, :] - fd_matrix[None, :, :]) ** 2).sum(axis=2)


def score_of(distance: float) -> float:
    """Calibrated score in [0, 1]: 1 for a perfect match, 0.5 at the rejection threshold."""
    return float(2.0 ** (-distance / FD_REJECT_DISTANCE))


def _recognition(dist: dict[str, float]) -> Recognition:
    best = min(dist, key=dist.get)
    label = best if dist[best] <= FD_REJECT_DISTANCE else None
    return Recognition(label, score_of(dist[best]), dist)


def recognise_fd(region: "Region", library: "Library", fd_matrix: np.ndarray | None = None) -> Recognition:
    """(label | None, score, per-part distances) for one region."""
    return _recognition(fd_distances(fourier_descriptor(region.contour_px), library, fd_matrix))


def make_recogniser(library: "Library", **_options) -> Callable[["Region", np.ndarray], Recognition]:
    """The FD recogniser bound to a library (the gray image is not needed)."""
    fd_matrix = library.fd_matrix  # stacked once, not per region
    return lambda region, gray: recognise_fd(region, library, fd_matrix)


def make_batch_recogniser(library: "Library", **_options
                          ) -> Callable[["Sequence[Region]", np.ndarray], list[Recognition]]:
    """``make_recogniser`` for all regions of an image at once (one distance matrix)."""
    fd_matrix, names = library.fd_matrix, library.names

    def recognise_all(regions, gray):
        d = fd_distance_matrix(regions, fd_matrix)
        return [_recognition(dict(zip(names, row))) for row in d.tolist()]

    return recognise_all
