"""Appearance features of one segmented part for the SVM (paper §2.3, §3.3 SVM-MSM steps 2-3).

For each region: the square crop around its centroid sized by its maximum
radius, turned to the region's own orientation (second-order moments of the
silhouette, sign fixed by the third-order moments, so a rotated or mirrored
part gives nearly the same crop), pixels outside the silhouette filled with
the local background level; then

- HOG of the crop (``skimage.feature.hog``'s vector, computed in whole-array steps),
- GLCM at distance 1 and the paper's offsets [0,1], [-1,1], [-1,0], [-1,-1]
  (0, 45, 90, 135 deg), restricted to silhouette pixels, summarised by
  contrast, correlation, energy and homogeneity (``skimage.feature``),
- a few silhouette/intensity extras (radius, fill ratio, mean and spread of
  gray level inside the part).

Orientation: turning the crop to the moment frame beats training an SVM on
axis-aligned crops of rotated samples (bench/recognition.py, 20 workspaces x 14
parts: 280/280 vs 275/280, held-out 1.000 vs 0.964, less training CPU), so it is
the default; the SVM is still trained on rotated and mirrored samples, which
covers parts whose moments leave the frame undetermined (k >= 3, mirror-symmetric).

Standardisation is done by the model (``StandardScaler`` in controller.vision.svm).
Units: pixels and degrees. ``FEATURE_VERSION`` changes whenever the vector changes;
model files record it and are refused when it differs.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from skimage.feature import graycomatrix

#: Bump when anything below changes the feature vector (model files record it).
FEATURE_VERSION = "hog-glcm-5"

HOG_CROP_PX = 32  # the radius-sized square is resampled to this side (3x3 HOG blocks)
HOG_CELL_PX = 8
HOG_BLOCK_CELLS = 2
HOG_ORIENTATIONS = 9
GLCM_CROP_PX = 48  # native-scale square (texture keeps its pixel frequency)
GLCM_LEVELS = 16  # a divisor of 256
GLCM_DISTANCES = (1, 2)
GLCM_ANGLES_DEG = (0.0, 45.0, 90.0, 135.0)  # paper offsets [0,1], [-1,1], [-1,0], [-1,-1]
GLCM_PROPS = ("contrast", "correlation", "energy", "homogeneity")
MATERIAL_CONTRAST = 14  # gray levels: closer to the background than this is a hole, not material
_GLCM_ANGLES_RAD = [math.radians(a) for a in GLCM_ANGLES_DEG]
_CROSS_3X3 = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


@dataclass(frozen=True)
class PartView:
    """Where a part lies in a gray image: what the feature extractor needs of a region.

    ``contour_px`` is the outer contour (N x 2, x right, y down); ``mask`` a bool
    array of the filled silhouette, either the whole image or the box whose
    top-left pixel is ``mask_origin_px`` (x, y).
    """

    centroid_px: tuple[float, float]
    radius_px: float
    contour_px: np.ndarray
    mask: np.ndarray
    mask_origin_px: tuple[int, int] = (0, 0)


def view_of(region) -> PartView:
    """The PartView of a segmented region (controller.vision.preprocess.Region: bbox-relative mask)."""
    return PartView(tuple(region.centroid_px), float(region.radius_px), region.contour_px, region.mask,
                    (int(region.bbox[0]), int(region.bbox[1])))


def moment_orientation(contour_px: np.ndarray) -> tuple[float, bool]:
    """Intrinsic orientation of a filled contour: (angle of its major axis in deg, mirrored).

    The angle is measured from +x toward +y (image frame); it is turned by 180 deg so the
    third moment along the axis is positive, and ``mirrored`` says the third moment
    across it is negative. Crops sampled along that frame look alike whatever the
    part's rotation or flip (for parts whose moments are not degenerate).
    """
    m = cv2.moments(np.asarray(contour_px, dtype=np.float32).reshape(-1, 1, 2))
    if m["m00"] == 0:
        return 0.0, False
    theta = 0.5 * math.atan2(2.0 * m["mu11"], m["mu20"] - m["mu02"])
    c, s = math.cos(theta), math.sin(theta)
    mu30, mu21, mu12, mu03 = m["mu30"], m["mu21"], m["mu12"], m["mu03"]
    skew_u = c**3 * mu30 + 3 * c * c * s * mu21 + 3 * c * s * s * mu12 + s**3 * mu03
    if skew_u < 0:
        theta += math.pi
        c, s = -c, -s
    skew_v = -(s**3) * mu30 + 3 * s * s * c * mu21 - 3 * s * c * c * mu12 + c**3 * mu03
    return math.degrees(theta), bool(skew_v < 0)


def _crop_transform(center: tuple[float, float], angle_deg: float, mirrored: bool,
                    px_per_crop_px: float, side: int) -> np.ndarray:
    """2x3 affine map from crop pixel (u, v) to image pixel (x, y)."""
    t = math.radians(angle_deg)
    c, s = math.cos(t), math.sin(t)
    flip = -1.0 if mirrored else 1.0
    a = np.array([[c, -s * flip], [s, c * flip]]) * px_per_crop_px
    half = (side - 1) / 2.0
    offset = np.asarray(center, dtype=float) - a @ np.array([half, half])
    return np.hstack([a, offset[:, None]])


def _warp(image: np.ndarray, transform: np.ndarray, side: int, border: int,
          origin: tuple[int, int] = (0, 0)) -> np.ndarray:
    m = transform.copy()
    m[:, 2] -= origin
    return cv2.warpAffine(image, m, (side, side), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderMode=border, borderValue=0)


def normalised_crops(gray: np.ndarray, view: PartView, *, orient: bool = True
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(hog_crop, hog_mask, glcm_crop, glcm_mask): the part's square crops, uint8 / bool.

    glcm_mask is the part's material: the silhouette eroded by 2 px (no edge blur) without
    the holes (pixels within MATERIAL_CONTRAST of the background, eroded by 1 px).

    The HOG crop spans the square of side 2 * radius, resampled to HOG_CROP_PX; the GLCM
    crop is GLCM_CROP_PX at the image's own scale. Pixels outside the silhouette are set
    to the median of the background seen in the crop. ``orient=False`` keeps the
    crops axis-aligned (for measuring the benefit of the normalisation).
    """
    angle, mirrored = moment_orientation(view.contour_px) if orient else (0.0, False)
    # gray and silhouette of the mask's box, warped together; what lies beyond the box is
    # background, replaced below by the background level anyway
    h, w = view.mask.shape
    x0, y0 = view.mask_origin_px
    box = np.dstack([gray[y0:y0 + h, x0:x0 + w], view.mask.astype(np.uint8) * 255])
    crops = []
    background = None  # gray level around the part, from the radius-sized square's corners
    for side, scale in ((HOG_CROP_PX, 2.0 * max(view.radius_px, 1.0) / HOG_CROP_PX),
                        (GLCM_CROP_PX, 1.0)):
        tf = _crop_transform(view.centroid_px, angle, mirrored, scale, side)
        both = _warp(box, tf, side, cv2.BORDER_REPLICATE, (x0, y0))
        crop, inside = both[:, :, 0].copy(), both[:, :, 1] >= 128
        outside = ~inside
        if background is None and outside.any() and inside.any():
            background = _median_u8(crop, outside)
        if background is not None:
            crop[outside] = background
        crops += [crop, inside]
    glcm_crop, glcm_inside = crops[2], crops[3]
    # texture is measured on the material only: away from the silhouette edge (blur mixes in the
    # background) and not in the holes (they show the background, i.e. shape, not material)
    material = cv2.erode(glcm_inside.astype(np.uint8), _CROSS_3X3, iterations=2)
    if background is not None:
        solid = np.abs(glcm_crop.astype(np.int16) - int(background)) > MATERIAL_CONTRAST
        material = cv2.erode(material & solid.astype(np.uint8), _CROSS_3X3)
    return crops[0], crops[1], glcm_crop, material.astype(bool) if material.sum() >= 16 else glcm_inside


def _median_u8(image: np.ndarray, where: np.ndarray) -> np.uint8:
    """``np.uint8(np.median(image[where]))`` of a uint8 image, from its histogram (no sort)."""
    counts = np.cumsum(cv2.calcHist([image], [0], where.view(np.uint8), [256], [0, 256]).ravel())
    n = int(counts[-1])
    upper = int(np.searchsorted(counts, n // 2, side="right"))  # sorted value at index n // 2
    if n % 2:
        return np.uint8(upper)
    lower = int(np.searchsorted(counts, n // 2 - 1, side="right"))
    return np.uint8((lower + upper) / 2.0)


def hog_vectors(crops: np.ndarray) -> np.ndarray:
    """HOG of n HOG_CROP_PX square crops (n, side, side) (L2-Hys blocks), float64 (n, n_hog).

    Each row is ``skimage.feature.hog(crop, HOG_ORIENTATIONS, (HOG_CELL_PX,) * 2,
    (HOG_BLOCK_CELLS,) * 2, "L2-Hys")`` (tests check it; skimage sums cells in float32, so the
    two differ by ~1e-8), computed for all crops in whole-array steps: on a 32 px crop skimage
    spends half its time in a Python loop normalising one block at a time.
    """
    image = np.asarray(crops, dtype=np.float64)
    n = image.shape[0]
    g_row, g_col = np.zeros_like(image), np.zeros_like(image)
    g_row[:, 1:-1, :] = image[:, 2:, :] - image[:, :-2, :]
    g_col[:, :, 1:-1] = image[:, :, 2:] - image[:, :, :-2]
    magnitude = np.hypot(g_row, g_col)
    orientation = np.rad2deg(np.arctan2(g_row, g_col)) % 180.0
    # skimage's bin b holds orientations in [b, b + 1) * 180 / n deg
    bins = np.minimum((orientation * (HOG_ORIENTATIONS / 180.0)).astype(np.intp), HOG_ORIENTATIONS - 1)
    n_cells = image.shape[1] // HOG_CELL_PX
    side = n_cells * HOG_CELL_PX
    per_crop = n_cells * n_cells * HOG_ORIENTATIONS
    cell = (np.arange(side) // HOG_CELL_PX)
    index = ((cell[:, None] * n_cells + cell[None, :]) * HOG_ORIENTATIONS)[None] + bins[:, :side, :side]
    index += (np.arange(n) * per_crop)[:, None, None]
    hist = np.bincount(index.ravel(), magnitude[:, :side, :side].ravel(), n * per_crop)
    hist = hist.reshape(n, n_cells, n_cells, HOG_ORIENTATIONS) / HOG_CELL_PX**2
    n_blocks, b = n_cells - HOG_BLOCK_CELLS + 1, HOG_BLOCK_CELLS
    blocks = np.stack([hist[:, r:r + n_blocks, c:c + n_blocks] for r in range(b) for c in range(b)], axis=3)
    blocks = blocks.reshape(n, n_blocks, n_blocks, b, b, HOG_ORIENTATIONS)  # (crop, block r, block c, cell r, cell c, bin)
    eps2 = 1e-10  # skimage's eps = 1e-5, squared
    blocks = np.minimum(blocks / np.sqrt((blocks**2).sum(axis=(3, 4, 5), keepdims=True) + eps2), 0.2)
    blocks = blocks / np.sqrt((blocks**2).sum(axis=(3, 4, 5), keepdims=True) + eps2)
    return blocks.reshape(n, -1)


def hog_vector(crop: np.ndarray) -> np.ndarray:
    """HOG of one HOG_CROP_PX square crop (``hog_vectors`` of one)."""
    return hog_vectors(np.asarray(crop)[None])[0]


@functools.lru_cache(maxsize=4)
def _glcm_weights(levels: int) -> np.ndarray:
    """(7, levels^2) weights of the GLCM sums below, over the flattened (i, j) grid."""
    i, j = np.meshgrid(np.arange(levels, dtype=np.float64), np.arange(levels, dtype=np.float64), indexing="ij")
    d2 = (i - j) ** 2
    return np.stack([d2, 1.0 / (1.0 + d2), i, j, i * i, j * j, i * j]).reshape(7, -1)


def _glcm_prop_rows(flat: np.ndarray) -> np.ndarray:
    """(len(GLCM_PROPS), m) props of m normalised co-occurrence matrices, the columns of ``flat`` (L*L, m)."""
    levels = math.isqrt(flat.shape[0])
    contrast, homogeneity, mu_i, mu_j, ii, jj, ij = _glcm_weights(levels) @ flat
    energy = np.sqrt((flat * flat).sum(axis=0))
    sd_i = np.sqrt(np.maximum(ii - mu_i**2, 0.0))
    sd_j = np.sqrt(np.maximum(jj - mu_j**2, 0.0))
    cov = ij - mu_i * mu_j
    uniform = (sd_i < 1e-7) | (sd_j < 1e-7)  # a uniform patch: skimage defines correlation 1
    correlation = np.where(uniform, 1.0, cov / np.where(uniform, 1.0, sd_i * sd_j))
    by_name = {"contrast": contrast, "correlation": correlation, "energy": energy, "homogeneity": homogeneity}
    return np.stack([by_name[name] for name in GLCM_PROPS])


def glcm_props(p: np.ndarray) -> np.ndarray:
    """GLCM_PROPS of normalised co-occurrence matrices p (L, L, n_dist, n_angle), props-major.

    The same formulas as ``skimage.feature.graycoprops`` (tests check it) as a few
    matrix-vector products: its per-property calls cost 4x its work on 48 px crops.
    """
    return _glcm_prop_rows(p.reshape(p.shape[0] * p.shape[1], -1)).ravel()


def glcm_vectors(crops: np.ndarray, insides: np.ndarray) -> np.ndarray:
    """GLCM props (GLCM_PROPS x distances x angles) of n crops (n, s, s) over pixel pairs both inside the part."""
    levels = np.asarray(crops, dtype=np.uint8) // (256 // GLCM_LEVELS) + 1  # = gray * GLCM_LEVELS // 256 + 1
    levels[~np.asarray(insides)] = 0  # level 0 = not part of the silhouette; its pairs are dropped below
    # skimage's Cython loop per crop beats one np.bincount over all crops' pairs (cache, measured)
    p = np.stack([graycomatrix(lv, distances=list(GLCM_DISTANCES), angles=_GLCM_ANGLES_RAD,
                               levels=GLCM_LEVELS + 1, symmetric=True, normed=False) for lv in levels])
    p = p[:, 1:, 1:].astype(np.float64)
    n = len(p)
    flat = p.transpose(1, 2, 0, 3, 4).reshape(GLCM_LEVELS * GLCM_LEVELS, -1)  # columns: (crop, distance, angle)
    totals = flat.sum(axis=0)
    flat /= np.where(totals > 0, totals, 1.0)
    return _glcm_prop_rows(flat).reshape(len(GLCM_PROPS), n, -1).transpose(1, 0, 2).reshape(n, -1)


def glcm_vector(crop: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """GLCM props of one crop (``glcm_vectors`` of one)."""
    return glcm_vectors(np.asarray(crop)[None], np.asarray(inside)[None])[0]


def extras_vector(view: PartView, crop: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """[radius_px, fill ratio (area / pi r^2), mean and std of gray inside the part]."""
    area = float(np.count_nonzero(view.mask))
    # cv2 sums in float64 like np.mean/np.std (they agree to ~1e-13), in a fifth of the time
    mean, std = cv2.meanStdDev(crop, mask=inside.view(np.uint8) if inside.any() else None)
    return np.array([view.radius_px, area / (math.pi * max(view.radius_px, 1.0) ** 2),
                     float(mean[0, 0]), float(std[0, 0])])


def features_of(gray: np.ndarray, views: "list[PartView] | tuple[PartView, ...]", *, orient: bool = True
                ) -> np.ndarray:
    """The raw (unstandardised) feature vectors HOG | GLCM | extras of several parts, (n, feature_length()).

    Row k is ``part_features(gray, views[k])``; the crops are cut per part, HOG and GLCM
    props computed for all of them at once.
    """
    if not views:
        return np.zeros((0, feature_length()))
    crops = [normalised_crops(gray, view, orient=orient) for view in views]
    hog_crops, _, glcm_crops, glcm_insides = (np.stack(c) for c in zip(*crops))
    extras = np.array([extras_vector(v, c[2], c[3]) for v, c in zip(views, crops)])
    return np.hstack([hog_vectors(hog_crops), glcm_vectors(glcm_crops, glcm_insides), extras])


def part_features(gray: np.ndarray, view: PartView, *, orient: bool = True) -> np.ndarray:
    """The raw (unstandardised) feature vector of one part: HOG | GLCM | extras."""
    return features_of(gray, [view], orient=orient)[0]


def feature_length() -> int:
    """Length of the vector ``part_features`` returns."""
    cells = HOG_CROP_PX // HOG_CELL_PX - HOG_BLOCK_CELLS + 1
    n_hog = cells * cells * HOG_BLOCK_CELLS**2 * HOG_ORIENTATIONS
    return n_hog + len(GLCM_PROPS) * len(GLCM_DISTANCES) * len(GLCM_ANGLES_DEG) + 4
