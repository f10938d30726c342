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
GLCM_LEVELS = 16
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
            background = np.uint8(np.median(crop[outside]))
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


def hog_vector(crop: np.ndarray) -> np.ndarray:
    """HOG of a HOG_CROP_PX square crop (L2-Hys blocks), float64.

    The same vector as ``skimage.feature.hog(crop, HOG_ORIENTATIONS, (HOG_CELL_PX,) * 2,
    (HOG_BLOCK_CELLS,) * 2, "L2-Hys")`` (tests check it; skimage sums cells in float32, so the
    two differ by ~1e-8) in whole-array steps: on a 32 px crop skimage spends half its time
    in a Python loop normalising one block at a time.
    """
    image = crop.astype(np.float64)
    g_row, g_col = np.zeros_like(image), np.zeros_like(image)
    g_row[1:-1, :] = image[2:, :] - image[:-2, :]
    g_col[:, 1:-1] = image[:, 2:] - image[:, :-2]
    magnitude = np.hypot(g_row, g_col)
    orientation = np.rad2deg(np.arctan2(g_row, g_col)) % 180.0
    # skimage's bin b holds orientations in [b, b + 1) * 180 / n deg
    bins = np.minimum((orientation * (HOG_ORIENTATIONS / 180.0)).astype(np.intp), HOG_ORIENTATIONS - 1)
    n_cells = crop.shape[0] // HOG_CELL_PX
    side = n_cells * HOG_CELL_PX
    cell = (np.arange(side) // HOG_CELL_PX)
    index = (cell[:, None] * n_cells + cell[None, :]) * HOG_ORIENTATIONS + bins[:side, :side]
    hist = np.bincount(index.ravel(), magnitude[:side, :side].ravel(), n_cells * n_cells * HOG_ORIENTATIONS)
    hist = hist.reshape(n_cells, n_cells, HOG_ORIENTATIONS) / HOG_CELL_PX**2
    n_blocks, b = n_cells - HOG_BLOCK_CELLS + 1, HOG_BLOCK_CELLS
    blocks = np.stack([hist[r:r + n_blocks, c:c + n_blocks] for r in range(b) for c in range(b)], axis=2)
    blocks = blocks.reshape(n_blocks, n_blocks, b, b, HOG_ORIENTATIONS)  # (block r, block c, cell r, cell c, bin)
    eps2 = 1e-10  # skimage's eps = 1e-5, squared
    blocks = np.minimum(blocks / np.sqrt((blocks**2).sum(axis=(2, 3, 4), keepdims=True) + eps2), 0.2)
    blocks = blocks / np.sqrt((blocks**2).sum(axis=(2, 3, 4), keepdims=True) + eps2)
    return blocks.ravel()


@functools.lru_cache(maxsize=4)
def _glcm_weights(levels: int) -> np.ndarray:
    """(7, levels^2) weights of the GLCM sums below, over the flattened (i, j) grid."""
    i, j = np.meshgrid(np.arange(levels, dtype=np.float64), np.arange(levels, dtype=np.float64), indexing="ij")
    d2 = (i - j) ** 2
    return np.stack([d2, 1.0 / (1.0 + d2), i, j, i * i, j * j, i * j]).reshape(7, -1)


def glcm_props(p: np.ndarray) -> np.ndarray:
    """GLCM_PROPS of normalised co-occurrence matrices p (L, L, n_dist, n_angle), props-major.

    The same formulas as ``skimage.feature.graycoprops`` (tests check it) as a few
    matrix-vector products: its per-property calls cost 4x its work on 48 px crops.
    """
    flat = p.reshape(p.shape[0] * p.shape[1], -1)
    contrast, homogeneity, mu_i, mu_j, ii, jj, ij = _glcm_weights(p.shape[0]) @ flat
    energy = np.sqrt((flat * flat).sum(axis=0))
    sd_i = np.sqrt(np.maximum(ii - mu_i**2, 0.0))
    sd_j = np.sqrt(np.maximum(jj - mu_j**2, 0.0))
    cov = ij - mu_i * mu_j
    uniform = (sd_i < 1e-7) | (sd_j < 1e-7)  # a uniform patch: skimage defines correlation 1
    correlation = np.where(uniform, 1.0, cov / np.where(uniform, 1.0, sd_i * sd_j))
    by_name = {"contrast": contrast, "correlation": correlation, "energy": energy, "homogeneity": homogeneity}
    return np.concatenate([by_name[name] for name in GLCM_PROPS])


def glcm_vector(crop: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """GLCM props (GLCM_PROPS x distances x angles) over pixel pairs both inside the part."""
    levels = (crop.astype(np.uint16) * GLCM_LEVELS // 256).astype(np.uint8) + 1
    levels[~inside] = 0  # level 0 = not part of the silhouette; its pairs are dropped below
    p = graycomatrix(levels, distances=list(GLCM_DISTANCES), angles=_GLCM_ANGLES_RAD,
                     levels=GLCM_LEVELS + 1, symmetric=True, normed=False)[1:, 1:].astype(np.float64)
    totals = p.sum(axis=(0, 1), keepdims=True)
    p /= np.where(totals > 0, totals, 1.0)
    return glcm_props(p)


def extras_vector(view: PartView, crop: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """[radius_px, fill ratio (area / pi r^2), mean and std of gray inside the part]."""
    area = float(view.mask.sum())
    values = crop[inside] if inside.any() else crop.ravel()
    return np.array([view.radius_px, area / (math.pi * max(view.radius_px, 1.0) ** 2),
                     float(values.mean()), float(values.std())])


def part_features(gray: np.ndarray, view: PartView, *, orient: bool = True) -> np.ndarray:
    """The raw (unstandardised) feature vector of one part: HOG | GLCM | extras."""
    hog_crop, _, glcm_crop, glcm_inside = normalised_crops(gray, view, orient=orient)
    return np.concatenate([hog_vector(hog_crop), glcm_vector(glcm_crop, glcm_inside),
                           extras_vector(view, glcm_crop, glcm_inside)])


def feature_length() -> int:
    """Length of the vector ``part_features`` returns."""
    cells = HOG_CROP_PX // HOG_CELL_PX - HOG_BLOCK_CELLS + 1
    n_hog = cells * cells * HOG_BLOCK_CELLS**2 * HOG_ORIENTATIONS
    return n_hog + len(GLCM_PROPS) * len(GLCM_DISTANCES) * len(GLCM_ANGLES_DEG) + 4
