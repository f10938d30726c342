"""Preprocessing and segmentation (paper §2.1), robust to polarity, uneven light, noise and blur.

    segment(gray, *, min_area_px=60.0) -> list[Region]

Steps: median filter (3x3); background polarity from the image border;
flat-field correction (a plane fitted to the unsaturated background, so
+-15 % illumination across the image does not move the threshold); Otsu
binarisation of the (log) contrast against that background (never below
``MIN_CONTRAST`` gray levels, so an empty table yields no parts); for each
connected component: hole filling, opening then closing (3x3, done per
component crop because it is cheaper than on the whole image), one filled
region per part; Canny edges of each filled silhouette (``Region.edge_px``,
computed on first use, for the paper's MSM). A uniform image (all black,
all white) raises ImageError.

Each region also carries a soft silhouette ``coverage`` (the fraction of
each pixel covered by the part, from the raw gray levels between the local
part and background levels, holes filled), from which the area centroid and
area are measured to sub-pixel accuracy, and a sub-pixel outer contour (the
0.5 iso-line of the coverage, traced at 1/4 px).

``segment(gray, precise=pred)`` measures only the regions ``pred`` wants
that way; the others stay coarse (``coarse_region``: binary coverage, the
pixel-centre contour, the binary centroid and area), which is enough for an
obstacle's cylinder and costs a fraction (no soft coverage, no 4x contour).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Callable, Sequence

import cv2
import numpy as np

from controller.vision.errors import ImageError

MEDIAN_KSIZE = 3
MIN_CONTRAST = 14.0  # gray levels between part and background, at least
UNIFORM_SPREAD = 8.0  # an image whose 0.5..99.5 % gray spread is below this is blank
SPLIT_RADIUS_PX = 3  # erosion radius of the touching-parts neck test
CONTOUR_UPSAMPLE = 4
_K3 = np.ones((3, 3), np.uint8)
#: gray level -> bin of the log contrast histogram
_LOG_BIN = np.rint(np.log1p(np.arange(256.0)) * (255.0 / np.log1p(255.0))).astype(int)
_K_SPLIT = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * SPLIT_RADIUS_PX + 1, 2 * SPLIT_RADIUS_PX + 1))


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
    flags: tuple[str, ...] = field(default=())  # "touches_border", "touching_parts"

    @functools.cached_property
    def edge_px(self) -> np.ndarray:
        """(M, 2) int image px (x, y): Canny edge pixels of the filled silhouette (paper §2.1)."""
        edges = cv2.Canny(self.mask.astype(np.uint8) * 255, 50, 150)
        ey, ex = np.nonzero(edges)
        return np.stack([ex + self.bbox[0], ey + self.bbox[1]], axis=1)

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


def otsu_threshold(hist: np.ndarray) -> int:
    """Otsu's threshold of a histogram: the bin t maximising the between-class variance of [0, t] vs (t, end]."""
    h = hist.astype(np.float64)
    bins = np.arange(len(h), dtype=np.float64)
    w0 = np.cumsum(h)
    total = w0[-1]
    if total <= 0:
        return 0
    m0 = np.cumsum(h * bins)
    w1 = total - w0
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (m0[-1] * w0 - total * m0) ** 2 / (w0 * w1)
    between[~np.isfinite(between)] = -1.0
    return int(np.argmax(between))


def shoelace(p: np.ndarray) -> float:
    """Signed area of a closed polygon (N, 2); positive = clockwise on screen in the y-down image frame."""
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]) + x[-1] * y[0] - x[0] * y[-1])


def _hist(img: np.ndarray) -> np.ndarray:
    return cv2.calcHist([img], [0], None, [256], [0, 256]).ravel()


def plane_image(plane: tuple[float, float, float], w: int, h: int, step: int = 8) -> np.ndarray:
    """The plane a + b*x + c*y as a (h, w) uint8 image (bilinear upsampling of a coarse grid: exact
    for a plane to 1 gray level except within step/2 px of the border, where it is held constant)."""
    gw, gh = -(-w // step), -(-h // step)
    xs = (np.arange(gw, dtype=np.float32) + 0.5) * (w / gw) - 0.5
    ys = (np.arange(gh, dtype=np.float32) + 0.5) * (h / gh) - 0.5
    coarse = plane[0] + plane[1] * xs[None, :] + plane[2] * ys[:, None]
    coarse = np.rint(coarse).clip(0, 255).astype(np.uint8)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)


def estimate_background(med: np.ndarray, otsu: int) -> tuple[Background, np.ndarray]:
    """Polarity from the border, plane fit of the background; returns it and the contrast image (uint8).

    The contrast is (background - image) on a light background, (image - background) on a dark one.
    """
    h, w = med.shape
    border = np.concatenate([med[0], med[-1], med[:, 0], med[:, -1]])
    light = float(np.median(border)) > otsu
    # fit the plane on a coarse grid of pixels on the background side, away from parts
    step = max(1, min(h, w) // 64)
    small = med[::step, ::step]
    bg = ((small > otsu) if light else (small <= otsu)) & (small > 0) & (small < 255)  # saturated: off the plane
    bg = cv2.erode(bg.astype(np.uint8), _K3)
    n = cv2.countNonZero(bg)
    if n < 3:
        plane = (float(np.median(border)), 0.0, 0.0)
    else:
        # least squares by the 3x3 normal equations (a quarter of lstsq's cost), their sums from
        # the mask's row/column profiles in int64: exact, so the same matrix as a.T @ a of the
        # points; lstsq when the background points are (nearly) collinear, e.g. one row of them
        x = np.arange(bg.shape[1], dtype=np.int64) * step
        y = np.arange(bg.shape[0], dtype=np.int64) * step
        bg64 = bg.astype(np.int64)
        g64 = small * bg64  # gray on the background points, 0 elsewhere
        cols, rows = bg64.sum(axis=0), bg64.sum(axis=1)
        sx, sy, sxy = int(cols @ x), int(rows @ y), int(y @ (bg64 @ x))
        gram = np.array([[n, sx, sy], [sx, int(cols @ (x * x)), sxy], [sy, sxy, int(rows @ (y * y))]],
                        dtype=np.float64)
        if np.linalg.cond(gram) < 1e10:
            rhs = np.array([int(g64.sum()), int(g64.sum(axis=0) @ x), int(g64.sum(axis=1) @ y)], dtype=np.float64)
            coef = np.linalg.solve(gram, rhs)
        else:
            ys, xs = np.nonzero(bg)
            a = np.stack([np.ones_like(xs), xs * step, ys * step], axis=1).astype(np.float64)
            coef = np.linalg.lstsq(a, small[ys, xs].astype(np.float64), rcond=None)[0]
        plane = tuple(float(v) for v in coef)
    background = Background(light, plane)
    level = plane_image(plane, w, h)
    diff = cv2.subtract(level, med) if light else cv2.subtract(med, level)
    return background, diff


def foreground_mask(gray: np.ndarray, name: str = "image") -> tuple[np.ndarray, Background]:
    """Binary foreground (uint8 0/1, before morphology and hole filling) and the background model."""
    med = cv2.medianBlur(gray, MEDIAN_KSIZE)
    hist = _hist(med[::2, ::2] if med.size > 1 << 18 else med)
    cdf = np.cumsum(hist) / hist.sum()
    lo, hi = int(np.searchsorted(cdf, 0.005)), int(np.searchsorted(cdf, 0.995))
    if hi - lo < UNIFORM_SPREAD:
        raise ImageError(f"{name}: image is uniform (gray {lo}..{hi}): all black, all white or no contrast")
    background, diff = estimate_background(med, otsu_threshold(hist))
    # Otsu on log contrast: a dark part on a dark table is split from the background as
    # well as a bright one (on linear contrast the bright parts would pull the threshold up)
    dh = _hist(diff[::2, ::2])
    t_log = otsu_threshold(np.bincount(_LOG_BIN, weights=dh, minlength=256))
    t_gray = float(np.expm1(t_log * np.log1p(255.0) / 255.0))
    _, fg = cv2.threshold(diff, max(t_gray, MIN_CONTRAST), 1, cv2.THRESH_BINARY)
    return fg, background


def _soft_coverage(gray: np.ndarray, fg: np.ndarray, filled: np.ndarray, x0: int, y0: int,
                   background: Background) -> np.ndarray:
    """Fraction of each pixel covered by the part, from the raw gray between local part and background levels.

    1 well inside the filled silhouette, 0 well outside; in the 4-px band along the edge
    (g - background) / (part level - background), the part level being the local mean of the
    part's own pixels nearby. (A skewed texture, bright speckles on dark rubber, biases that mean:
    clipping the texture to its quantiles first fixed the area but cost angle accuracy, measured.)
    The crop lies at (x0, y0) in the image; the background level is needed on the band only.
    """
    inner = cv2.erode(filled, _K3, iterations=2)
    outer = cv2.dilate(filled, _K3, iterations=2)
    alpha = inner.astype(np.float32)
    # flat indices: gathering with them is several times cheaper than with a tuple of index arrays
    band = np.flatnonzero(outer > inner)
    solid = cv2.bitwise_and(inner, fg).astype(np.float32)  # part material (holes excluded) well inside the edge
    num = cv2.GaussianBlur(gray.astype(np.float32) * solid, (0, 0), 2.5).take(band)
    den = cv2.GaussianBlur(solid, (0, 0), 2.5).take(band)
    ys, xs = np.divmod(band, filled.shape[1])
    a, b, c = background.plane
    bg = c * (ys + y0).astype(np.float32) + (a + b * (xs + x0).astype(np.float32))  # float32 like the image plane
    fallback = bg - 60.0 if background.light else bg + 60.0
    span = np.where(den > 1e-3, num / np.maximum(den, 1e-3), fallback) - bg
    span = np.where(np.abs(span) < MIN_CONTRAST, np.where(span < 0, -MIN_CONTRAST, MIN_CONTRAST), span)
    alpha.ravel()[band] = np.minimum(np.maximum((gray.take(band) - bg) / span, 0.0), 1.0)  # np.clip, cheaper
    return alpha


def _subpixel_contour(coverage: np.ndarray) -> np.ndarray:
    """Outer 0.5 iso-line of the coverage at 1/CONTOUR_UPSAMPLE px, counter-clockwise on screen, crop px (x, y).

    The iso-line of the bilinearly interpolated coverage is traced on a
    CONTOUR_UPSAMPLE x grid (cv2.resize INTER_LINEAR + cv2.findContours).
    """
    u = CONTOUR_UPSAMPLE
    h, w = coverage.shape
    up = cv2.resize(coverage, (w * u, h * u), interpolation=cv2.INTER_LINEAR)
    contours, _ = cv2.findContours(cv2.compare(up, 0.5, cv2.CMP_GE), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    line = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    line = (line + 0.5) / u - 0.5  # fine pixel centres -> crop px
    signed = shoelace(line)
    # with y down, a positive shoelace sum runs clockwise on screen
    return line[::-1].copy() if signed > 0 else line


def _neck_blobs(mask_u8: np.ndarray) -> np.ndarray:
    """Areas (px) of the blobs the silhouette falls into once eroded by SPLIT_RADIUS_PX."""
    eroded = cv2.erode(mask_u8, _K_SPLIT)
    # the labels' pixel counts: connectedComponentsWithStats' areas at half its cost
    n, labels = cv2.connectedComponents(eroded, connectivity=8)
    return np.bincount(labels.ravel(), minlength=n)[1:]


def _looks_merged(mask_u8: np.ndarray, area: float, blobs: np.ndarray | None = None) -> bool:
    """True when a narrow neck splits the silhouette into two or more substantial blobs
    (``blobs``: its ``_neck_blobs``, when already at hand)."""
    blobs = _neck_blobs(mask_u8) if blobs is None else blobs
    return int(np.count_nonzero(blobs >= max(120.0, 0.15 * area))) >= 2


def _silhouettes(component: np.ndarray, min_area_px: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Opening then closing (3x3) of one filled component's crop; its filled parts of at least min_area,
    each with its outer contour (all pixels, cv2's (N, 1, 2) int32: the filled part's own outer contour)."""
    clean = cv2.morphologyEx(cv2.morphologyEx(component, cv2.MORPH_OPEN, _K3), cv2.MORPH_CLOSE, _K3)
    contours, _ = cv2.findContours(clean, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in contours:
        if cv2.contourArea(c) >= min_area_px:
            filled = np.zeros_like(component)
            cv2.drawContours(filled, [c], -1, 1, thickness=cv2.FILLED)
            out.append((filled, c))
    return out


def _measure(gray: np.ndarray, fg: np.ndarray, filled: np.ndarray, x0: int, y0: int, background: Background,
             image_shape: tuple[int, int], min_area_px: float, coarse: "Region | None" = None,
             blobs: np.ndarray | None = None) -> Region | None:
    """A Region from one filled silhouette (crop at x0, y0), or None when its soft area is too small.
    ``coarse``, ``blobs``: the silhouette's ``coarse_region`` and ``_neck_blobs``, when already made
    (their binary centroid, border test and blobs are the same)."""
    ch, cw = filled.shape
    cov = _soft_coverage(gray, fg, filled, x0, y0, background)
    m = cv2.moments(cov)
    area = float(m["m00"])
    if area < min_area_px:
        return None
    cx, cy = x0 + m["m10"] / area, y0 + m["m01"] / area
    if coarse is None:
        mb = cv2.moments(filled, binaryImage=True)
        pcx, pcy = x0 + mb["m10"] / mb["m00"], y0 + mb["m01"] / mb["m00"]
    else:
        pcx, pcy = coarse.pixel_centroid_px
    contour = _subpixel_contour(cov) + (x0, y0)
    radius = float(np.hypot(contour[:, 0] - cx, contour[:, 1] - cy).max())
    if coarse is None or blobs is None:
        flags = _flags(filled, x0, y0, image_shape, area)
    else:
        flags = tuple(f for f in coarse.flags if f != "touching_parts")
        flags += ("touching_parts",) if _looks_merged(filled, area, blobs) else ()
    return Region((x0, y0, cw, ch), coarse.mask if coarse is not None else filled.astype(bool), cov, contour,
                  (cx, cy), area, radius, (pcx, pcy), flags)


def _flags(filled: np.ndarray, x0: int, y0: int, image_shape: tuple[int, int], area: float,
           blobs: np.ndarray | None = None, outline: np.ndarray | None = None) -> tuple[str, ...]:
    """"touches_border" and "touching_parts" of a filled silhouette (crop at x0, y0) of ``area`` px
    (``blobs``: its ``_neck_blobs``, ``outline``: its outer contour, when already at hand)."""
    h, w = image_shape
    flags = []
    bx, by, bw, bh = cv2.boundingRect(filled if outline is None else outline)
    if y0 + by == 0 or x0 + bx == 0 or y0 + by + bh == h or x0 + bx + bw == w:
        flags.append("touches_border")
    if _looks_merged(filled, area, blobs):
        flags.append("touching_parts")
    return tuple(flags)


def coarse_region(filled: np.ndarray, x0: int, y0: int, image_shape: tuple[int, int],
                  min_area_px: float, blobs: np.ndarray | None = None,
                  outline: np.ndarray | None = None) -> Region | None:
    """A Region from one filled silhouette's pixels alone (crop at x0, y0), or None below min_area:
    coverage = the binary mask, contour = its outer pixel centres (counter-clockwise on screen),
    centroid and area of the mask; radius + 0.5 px (the pixel-centre contour lies inside the edge).
    ``blobs``: the silhouette's ``_neck_blobs``, ``outline``: its outer contour (``_silhouettes``),
    when already at hand."""
    ch, cw = filled.shape
    mb = cv2.moments(filled, binaryImage=True)
    area = float(mb["m00"])
    if area < min_area_px:
        return None
    cx, cy = x0 + mb["m10"] / area, y0 + mb["m01"] / area
    if outline is None:
        contours, _ = cv2.findContours(filled, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        outline = max(contours, key=len)
    line = outline.reshape(-1, 2).astype(np.float64)
    if shoelace(line) > 0:  # clockwise on screen (y down)
        line = line[::-1].copy()
    contour = line + (x0, y0)
    radius = float(np.hypot(contour[:, 0] - cx, contour[:, 1] - cy).max()) + 0.5
    return Region((x0, y0, cw, ch), filled.astype(bool), filled.astype(np.float32), contour, (cx, cy), area,
                  radius, (cx, cy), _flags(filled, x0, y0, image_shape, area, blobs, outline))


def neck_ratio(region: Region) -> float:
    """Narrowest width between the region's two widest blobs / the smaller blob's width (1.0: one blob).

    From the distance transform of the filled mask: its two strongest well-separated maxima are the
    blob centres; the smallest distance value on the segment joining them is the neck's half width.
    Two touching parts give a small ratio; one compact part gives 1.
    """
    from skimage.feature import peak_local_max

    dt = cv2.distanceTransform(np.pad(region.mask.astype(np.uint8), 1), cv2.DIST_L2, 5)
    r_max = float(dt.max())
    peaks = peak_local_max(dt, min_distance=max(3, int(r_max * 0.8)), threshold_abs=max(4.0, 0.4 * r_max),
                           num_peaks=2, exclude_border=False)
    if len(peaks) < 2:
        return 1.0
    (y0, x0), (y1, x1) = peaks
    n = int(np.hypot(y1 - y0, x1 - x0)) + 2
    line = dt[np.linspace(y0, y1, n).round().astype(int), np.linspace(x0, x1, n).round().astype(int)]
    return float(line.min() / min(dt[y0, x0], dt[y1, x1]))


def segment(gray: np.ndarray, *, min_area_px: float = 60.0, name: str = "image",
            precise: Callable[[list[Region]], Sequence[bool]] | None = None) -> list[Region]:
    """Regions of the image, largest first. Raises ImageError for a non-image or a uniform image.
    ``precise``: given all regions' ``coarse_region``, which to measure in full (default: all)."""
    gray = check_image(gray, name)
    h, w = gray.shape
    fg, background = foreground_mask(gray, name)
    contours, _ = cv2.findContours(fg, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    regions, pieces = [], []
    pad = 4
    for c in contours:
        if len(c) < 4 or cv2.contourArea(c) < min_area_px:
            continue
        bx, by, bw, bh = cv2.boundingRect(c)
        x0, y0 = max(bx - pad, 0), max(by - pad, 0)
        x1, y1 = min(bx + bw + pad, w), min(by + bh + pad, h)
        # morphology per filled component crop: cheaper than on the whole image, same use
        component = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.drawContours(component, [c], -1, 1, thickness=cv2.FILLED, offset=(-x0, -y0))
        pieces += [(filled, x0, y0, x1, y1, outline) for filled, outline in _silhouettes(component, min_area_px)]
    if precise is None:  # (piece, its region when kept coarse, its coarse region, its neck blobs)
        todo = [(piece, None, None, None) for piece in pieces]
    else:  # coarse regions first, then the wanted ones measured in full (one call: a batch)
        coarse = []
        for piece in pieces:
            blobs = _neck_blobs(piece[0])
            r = coarse_region(piece[0], piece[1], piece[2], (h, w), min_area_px, blobs, piece[5])
            if r is not None:
                coarse.append((piece, r, blobs))
        todo = [(piece, None if full else r, r, blobs)
                for (piece, r, blobs), full in zip(coarse, precise([r for _, r, _ in coarse]))]
    for (filled, x0, y0, x1, y1, _), kept, r, blobs in todo:
        region = kept if kept is not None else _measure(gray[y0:y1, x0:x1], fg[y0:y1, x0:x1], filled, x0, y0,
                                                        background, (h, w), min_area_px, r, blobs)
        if region is not None:
            regions.append(region)
    regions.sort(key=lambda r: -r.area_px)
    return regions
