"""Preprocessing and segmentation (paper §2.1), robust to polarity, uneven light, noise and blur.

    segment(gray, *, min_area_px=60.0) -> list[Region]

Steps: median filter (3x3); background polarity and level from the image
border; flat-field correction (a plane fitted to the background, so +-15 %
illumination across the image does not move the threshold); Otsu
binarisation of the (log) contrast against that background (never below
``MIN_CONTRAST`` gray levels, so an empty table yields no parts); opening then
closing (3x3); hole filling; one connected region per part; Canny edges of
each filled silhouette (for the paper's MSM).

Each region also carries a soft silhouette ``coverage`` (the fraction of
each pixel covered by the part, from the raw gray levels between the local
part and background levels, holes filled), from which the area centroid and
area are measured to sub-pixel accuracy, and a sub-pixel outer contour (the
0.5 iso-line of the coverage).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from controller.vision.errors import ImageError

MEDIAN_KSIZE = 3
MIN_CONTRAST = 14.0  # gray levels between part and background, at least
UNIFORM_SPREAD = 8.0  # an image whose 0.5..99.5 % gray spread is below this is blank
SPLIT_RADIUS_PX = 3  # erosion radius of the touching-parts neck test
_K3 = np.ones((3, 3), np.uint8)


@dataclass(frozen=True, eq=False)
class Region:
    """One connected foreground region (a part, several touching parts, or an unknown object).

    Coordinates are image px (x right, y down, origin at the centre of the
    top-left pixel). Arrays cover ``bbox`` = (x0, y0, w, h) of the full image.
    """

    bbox: tuple[int, int, int, int]
    mask: np.ndarray  # (h, w) bool: filled silhouette (holes filled), binary
    coverage: np.ndarray  # (h, w) float32 0..1: soft filled silhouette
    contour_px: np.ndarray  # (N, 2) float: sub-pixel outer contour, counter-clockwise on screen
    centroid_px: tuple[float, float]  # area centroid of the soft silhouette
    area_px: float  # area of the soft silhouette
    radius_px: float  # max distance of the outer contour from the centroid
    pixel_centroid_px: tuple[float, float]  # centroid of the binary mask's pixels (paper Eq. 5)
    edge_px: np.ndarray  # (M, 2) int: Canny edge pixels of the filled silhouette (x, y)
    flags: tuple[str, ...] = field(default=())  # "touches_border", "touching_parts"

    @property
    def offset(self) -> tuple[int, int]:
        return self.bbox[0], self.bbox[1]

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        """The binary silhouette as a full-image bool array of ``shape`` (h, w)."""
        out = np.zeros(shape, bool)
        x0, y0, w, h = self.bbox
        out[y0:y0 + h, x0:x0 + w] = self.mask
        return out


@dataclass(frozen=True)
class Background:
    """Polarity and illumination of the background: level(x, y) = a + b*x + c*y (gray)."""

    light: bool
    plane: tuple[float, float, float]

    def level(self, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        a, b, c = self.plane
        return a + b * xs + c * ys


def check_image(gray: np.ndarray, name: str = "image") -> np.ndarray:
    """Validate a gray image (2-D uint8, non-empty); raise ImageError naming ``name``."""
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.size == 0:
        raise ImageError(f"{name}: not a non-empty 2-D gray image")
    if gray.dtype != np.uint8:
        raise ImageError(f"{name}: gray image must be uint8, got {gray.dtype}")
    return gray


def estimate_background(med: np.ndarray) -> tuple[Background, np.ndarray]:
    """Polarity from the border, plane fit of the background; returns it and |image - background|."""
    h, w = med.shape
    border = np.concatenate([med[0], med[-1], med[:, 0], med[:, -1]])
    otsu, _ = cv2.threshold(med, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    light = float(np.median(border)) > otsu
    # fit the plane on a coarse grid of pixels on the background side, away from parts
    step = max(1, min(h, w) // 64)
    small = med[::step, ::step].astype(np.float32)
    bg = small > otsu if light else small <= otsu
    bg = cv2.erode(bg.astype(np.uint8), _K3).astype(bool)
    ys, xs = np.nonzero(bg)
    if len(xs) < 3:
        level = float(np.median(border))
        plane = (level, 0.0, 0.0)
    else:
        a = np.stack([np.ones_like(xs), xs * step, ys * step], axis=1).astype(np.float64)
        plane = tuple(float(v) for v in np.linalg.lstsq(a, small[ys, xs].astype(np.float64), rcond=None)[0])
    background = Background(light, plane)
    gx = np.arange(w, dtype=np.float32)
    gy = np.arange(h, dtype=np.float32)
    level = (plane[0] + plane[1] * gx)[None, :] + (plane[2] * gy)[:, None]
    diff = (level - med) if light else (med - level)
    return background, diff


def foreground_mask(gray: np.ndarray, name: str = "image") -> tuple[np.ndarray, Background, np.ndarray]:
    """Binary foreground (uint8 0/1, before hole filling), the background model and the median image."""
    med = cv2.medianBlur(gray, MEDIAN_KSIZE)
    lo, hi = np.percentile(med, (0.5, 99.5))
    if hi - lo < UNIFORM_SPREAD:
        raise ImageError(f"{name}: image is uniform (gray {lo:.0f}..{hi:.0f}): all black, all white or no contrast")
    background, diff = estimate_background(med)
    # Otsu on log contrast: a dark part on a dark table is split from the background as
    # well as a bright one (on linear contrast the bright parts would pull the threshold up)
    scale = 255.0 / np.log1p(255.0)
    d8 = (np.log1p(np.clip(diff, 0, 255)) * scale).astype(np.uint8)
    t, _ = cv2.threshold(d8, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    t_gray = float(np.expm1(t / scale))
    fg = (diff > max(t_gray, MIN_CONTRAST)).astype(np.uint8)
    fg = cv2.morphologyEx(fg, cv2.MORPH_OPEN, _K3)
    fg = cv2.morphologyEx(fg, cv2.MORPH_CLOSE, _K3)
    return fg, background, med


def _soft_coverage(gray: np.ndarray, fg: np.ndarray, filled: np.ndarray, bg_level: np.ndarray,
                   light: bool) -> np.ndarray:
    """Fraction of each pixel covered by the part, from the raw gray between local part and background levels."""
    g = gray.astype(np.float32)
    inner = cv2.erode(filled, _K3, iterations=2)
    outer = cv2.dilate(filled, _K3, iterations=2)
    solid = (inner & fg).astype(np.float32)  # part material (holes excluded) well inside the edge
    num = cv2.GaussianBlur(g * solid, (0, 0), 2.5)
    den = cv2.GaussianBlur(solid, (0, 0), 2.5)
    part_level = np.where(den > 1e-3, num / np.maximum(den, 1e-3), bg_level - 60.0 if light else bg_level + 60.0)
    span = part_level - bg_level
    span = np.where(np.abs(span) < MIN_CONTRAST, np.sign(span + 1e-6) * MIN_CONTRAST, span)
    alpha = np.clip((g - bg_level) / span, 0.0, 1.0)
    alpha[inner > 0] = 1.0
    alpha[outer == 0] = 0.0
    return alpha


def _subpixel_contour(coverage: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Outer 0.5 iso-line of the coverage (marching squares), counter-clockwise on screen, crop px (x, y)."""
    from skimage.measure import find_contours

    padded = np.pad(coverage, 1)
    lines = find_contours(padded, 0.5)
    if not lines:
        return fallback
    line = max(lines, key=len)[:, ::-1] - 1.0  # (row, col) -> (x, y), undo the pad
    if len(line) > 1 and np.allclose(line[0], line[-1]):
        line = line[:-1]
    x, y = line[:, 0], line[:, 1]
    signed = 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))
    # with y down, a positive shoelace sum runs clockwise on screen
    return line[::-1].copy() if signed > 0 else line


def _looks_merged(mask_u8: np.ndarray, area: float) -> bool:
    """True when a narrow neck splits the silhouette into two or more substantial blobs."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * SPLIT_RADIUS_PX + 1, 2 * SPLIT_RADIUS_PX + 1))
    eroded = cv2.erode(mask_u8, k)
    n, _, stats, _ = cv2.connectedComponentsWithStats(eroded, connectivity=8)
    big = [s for s in stats[1:, cv2.CC_STAT_AREA] if s >= max(120.0, 0.15 * area)]
    return len(big) >= 2


def segment(gray: np.ndarray, *, min_area_px: float = 60.0, name: str = "image") -> list[Region]:
    """Regions of the image, largest first. Raises ImageError for a non-image or a uniform image."""
    gray = check_image(gray, name)
    h, w = gray.shape
    fg, background, _ = foreground_mask(gray, name)
    contours, _ = cv2.findContours(fg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    regions = []
    pad = 4
    for c in contours:
        if cv2.contourArea(c) < min_area_px:
            continue
        bx, by, bw, bh = cv2.boundingRect(c)
        x0, y0 = max(bx - pad, 0), max(by - pad, 0)
        x1, y1 = min(bx + bw + pad, w), min(by + bh + pad, h)
        cw, ch = x1 - x0, y1 - y0
        filled = np.zeros((ch, cw), np.uint8)
        cv2.drawContours(filled, [c - (x0, y0)], -1, 1, thickness=cv2.FILLED)
        ys, xs = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        level = background.level(xs, ys)
        cov = _soft_coverage(gray[y0:y1, x0:x1], fg[y0:y1, x0:x1] & filled, filled, level, background.light)
        area = float(cov.sum())
        if area < min_area_px:
            continue
        cx = float((cov * xs).sum() / area)
        cy = float((cov * ys).sum() / area)
        npx = float(filled.sum())
        pcx = float((filled * xs).sum() / npx)
        pcy = float((filled * ys).sum() / npx)
        pix = c.reshape(-1, 2).astype(np.float64) - (x0, y0)
        contour = _subpixel_contour(cov, pix) + (x0, y0)
        radius = float(np.hypot(contour[:, 0] - cx, contour[:, 1] - cy).max())
        edges = cv2.Canny(filled * 255, 50, 150)
        ey, ex = np.nonzero(edges)
        flags = []
        if bx == 0 or by == 0 or bx + bw >= w or by + bh >= h:
            flags.append("touches_border")
        if _looks_merged(filled, area):
            flags.append("touching_parts")
        regions.append(Region((x0, y0, cw, ch), filled.astype(bool), cov, contour, (cx, cy), area, radius,
                              (pcx, pcy), np.stack([ex + x0, ey + y0], axis=1), tuple(flags)))
    regions.sort(key=lambda r: -r.area_px)
    return regions
