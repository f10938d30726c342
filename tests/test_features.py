"""HOG + GLCM features of a part crop (controller.vision.features)."""
from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from controller.vision import features as F

L_SHAPE = [(-30, -20), (30, -20), (30, -5), (-10, -5), (-10, 25), (-30, 25)]
T_SHAPE = [(-30, -20), (30, -20), (30, -8), (6, -8), (6, 25), (-6, 25), (-6, -8), (-30, -8)]


def draw_part(poly, angle_deg=0.0, flipped=False, *, stripes=True, seed=0, size=200, fg=90.0, bg=200.0):
    """A textured polygon turned CCW on screen by angle_deg (optionally mirrored) -> (gray, PartView)."""
    rng = np.random.default_rng(seed)
    p = np.asarray(poly, float) * [(-1.0 if flipped else 1.0), 1.0]
    t = math.radians(angle_deg)
    rot = np.array([[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]])
    centre = np.array([size / 2, size / 2])
    q = p @ rot.T + centre
    mask = np.zeros((size, size), np.uint8)
    cv2.fillPoly(mask, [np.round(q * 16).astype(np.int32)], 1, shift=4)
    yy, xx = np.mgrid[:size, :size].astype(float)
    u = (xx - centre[0]) * math.cos(t) - (yy - centre[1]) * math.sin(t)  # texture turns with the part
    texture = fg + 25 * np.sin(u * 1.3) if stripes else fg + rng.normal(0, 15, (size, size))
    img = np.full((size, size), bg)
    img[mask > 0] = texture[mask > 0]
    img = np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea).reshape(-1, 2).astype(float)
    m = cv2.moments(mask, True)
    c = (m["m10"] / m["m00"], m["m01"] / m["m00"])
    r = float(np.hypot(contour[:, 0] - c[0], contour[:, 1] - c[1]).max())
    return img, F.PartView(c, r, contour, mask.astype(bool))


def test_vector_has_the_documented_length_and_is_finite():
    img, view = draw_part(L_SHAPE)
    v = F.part_features(img, view)
    assert v.shape == (F.feature_length(),)
    assert np.all(np.isfinite(v))


@pytest.mark.parametrize("angle", [0.0, 37.0, 123.0, 250.0])
def test_moment_orientation_follows_the_rotation(angle):
    a0, m0 = F.moment_orientation(draw_part(L_SHAPE)[1].contour_px)
    a, m = F.moment_orientation(draw_part(L_SHAPE, angle)[1].contour_px)
    # image frame angle runs from +x to +y (clockwise on screen), the part turned CCW
    assert abs((a0 - a - angle + 180) % 360 - 180) < 2.0
    assert m == m0


def test_mirrored_part_reports_mirrored_orientation():
    _, m0 = F.moment_orientation(draw_part(L_SHAPE)[1].contour_px)
    _, m1 = F.moment_orientation(draw_part(L_SHAPE, 40.0, flipped=True)[1].contour_px)
    assert m1 != m0


def _hog_distance(a, b):
    n = len(F.hog_vector(np.zeros((F.HOG_CROP_PX, F.HOG_CROP_PX), np.uint8)))
    return float(np.linalg.norm(a[:n] - b[:n]))


@pytest.mark.parametrize("angle,flipped", [(37.0, False), (200.0, False), (75.0, True)])
def test_oriented_features_are_rotation_and_mirror_tolerant(angle, flipped):
    ref = F.part_features(*draw_part(L_SHAPE))
    turned = F.part_features(*draw_part(L_SHAPE, angle, flipped, seed=3))
    other = F.part_features(*draw_part(T_SHAPE, angle, flipped, seed=3))
    assert _hog_distance(ref, turned) < 0.6 * _hog_distance(ref, other)


def test_without_orientation_a_turned_part_looks_different():
    ref = F.part_features(*draw_part(L_SHAPE), orient=False)
    turned = F.part_features(*draw_part(L_SHAPE, 60.0, seed=3), orient=False)
    oriented = _hog_distance(F.part_features(*draw_part(L_SHAPE)),
                             F.part_features(*draw_part(L_SHAPE, 60.0, seed=3)))
    assert _hog_distance(ref, turned) > 1.5 * oriented


def test_glcm_tells_stripes_from_noise_and_ignores_the_background():
    striped = F.part_features(*draw_part(L_SHAPE, stripes=True))
    noisy = F.part_features(*draw_part(L_SHAPE, stripes=False))
    n_glcm = len(F.GLCM_PROPS) * len(F.GLCM_DISTANCES) * len(F.GLCM_ANGLES_DEG)
    n_hog = F.feature_length() - n_glcm - 4
    g_s, g_n = striped[n_hog:n_hog + n_glcm], noisy[n_hog:n_hog + n_glcm]
    # correlation (2nd prop block): high along smooth stripes, near zero for white noise
    k = len(F.GLCM_DISTANCES) * len(F.GLCM_ANGLES_DEG)
    assert g_s[k:2 * k].max() > 0.5
    assert np.abs(g_n[k:2 * k]).max() < 0.3
    light = F.part_features(*draw_part(L_SHAPE, bg=230.0))
    dark = F.part_features(*draw_part(L_SHAPE, bg=170.0))
    assert np.allclose(light[n_hog:n_hog + n_glcm], dark[n_hog:n_hog + n_glcm], atol=0.05)


def test_mask_given_as_a_box_with_origin_gives_the_same_features():
    img, view = draw_part(L_SHAPE, 20.0)
    ys, xs = np.nonzero(view.mask)
    x0, y0 = int(xs.min()) - 1, int(ys.min()) - 1
    box = view.mask[y0:ys.max() + 2, x0:xs.max() + 2]
    boxed = F.PartView(view.centroid_px, view.radius_px, view.contour_px, box, (x0, y0))
    assert np.allclose(F.part_features(img, view), F.part_features(img, boxed))


def test_a_part_at_the_image_border_still_gives_finite_features():
    img, view = draw_part(L_SHAPE, 10.0, size=200)
    shifted = F.PartView((view.centroid_px[0] - 90, view.centroid_px[1]), view.radius_px,
                         view.contour_px - [90, 0], np.roll(view.mask, -90, axis=1))
    v = F.part_features(np.roll(img, -90, axis=1), shifted)
    assert np.all(np.isfinite(v))


def test_glcm_props_match_skimage_graycoprops():
    from skimage.feature import graycomatrix, graycoprops

    img = np.random.default_rng(0).integers(0, 8, (30, 30)).astype(np.uint8)
    p = graycomatrix(img, [1, 2], [0, np.pi / 4, np.pi / 2, 3 * np.pi / 4], levels=8, symmetric=True, normed=True)
    expected = np.concatenate([graycoprops(p, prop).ravel() for prop in F.GLCM_PROPS])
    assert np.allclose(F.glcm_props(p), expected, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hog_vector_matches_skimage_hog(seed):
    from skimage.feature import hog

    rng = np.random.default_rng(seed)
    crop = cv2.GaussianBlur(rng.integers(0, 256, (F.HOG_CROP_PX, F.HOG_CROP_PX)).astype(np.uint8), (5, 5), 1.0)
    crop[:, :4] = 200  # flat margins: zero gradients, like the background around a part
    expected = hog(crop, orientations=F.HOG_ORIENTATIONS, pixels_per_cell=(F.HOG_CELL_PX, F.HOG_CELL_PX),
                   cells_per_block=(F.HOG_BLOCK_CELLS, F.HOG_BLOCK_CELLS), block_norm="L2-Hys")
    got = F.hog_vector(crop)
    assert got.shape == expected.shape
    assert np.allclose(got, expected, atol=1e-6)  # skimage sums its cells in float32


def test_features_of_several_parts_equal_each_part_alone():
    img, view = draw_part(L_SHAPE, 20.0, size=300)
    img2, view2 = draw_part(T_SHAPE, 140.0, True, stripes=False, seed=4, size=300)
    # both parts on one background (darker parts on the same light table): the T moved 90 px right
    both = np.minimum(img, np.roll(img2, 90, axis=1))
    shifted = F.PartView((view2.centroid_px[0] + 90, view2.centroid_px[1]), view2.radius_px,
                         view2.contour_px + [90, 0], np.roll(view2.mask, 90, axis=1))
    batch = F.features_of(both, [view, shifted, view])
    assert batch.shape == (3, F.feature_length())
    for row, v in zip(batch, (view, shifted, view)):
        assert np.array_equal(row, F.part_features(both, v))
    assert not np.allclose(batch[0], batch[1])
    assert F.features_of(both, []).shape == (0, F.feature_length())


def test_glcm_vector_is_skimage_graycomatrix_over_the_material():
    from skimage.feature import graycomatrix

    rng = np.random.default_rng(3)
    crop = cv2.GaussianBlur(rng.integers(0, 256, (F.GLCM_CROP_PX,) * 2).astype(np.uint8), (3, 3), 0.8)
    inside = np.zeros(crop.shape, bool)
    inside[5:40, 8:44] = True
    inside[20:25, 20:30] = False  # a hole
    levels = (crop.astype(np.uint16) * F.GLCM_LEVELS // 256).astype(np.uint8) + 1
    levels[~inside] = 0
    p = graycomatrix(levels, list(F.GLCM_DISTANCES), [math.radians(a) for a in F.GLCM_ANGLES_DEG],
                     levels=F.GLCM_LEVELS + 1, symmetric=True)[1:, 1:].astype(float)
    p /= p.sum(axis=(0, 1), keepdims=True)
    assert np.allclose(F.glcm_vector(crop, inside), F.glcm_props(p), rtol=1e-12, atol=1e-14)
    batch = F.glcm_vectors(np.stack([crop, crop[::-1]]), np.stack([inside, inside[::-1]]))
    assert np.array_equal(batch[0], F.glcm_vector(crop, inside))
    assert np.array_equal(batch[1], F.glcm_vector(crop[::-1], inside[::-1]))


def test_hog_vectors_of_several_crops_equal_one_at_a_time():
    rng = np.random.default_rng(7)
    crops = rng.integers(0, 256, (4, F.HOG_CROP_PX, F.HOG_CROP_PX)).astype(np.uint8)
    batch = F.hog_vectors(crops)
    for row, crop in zip(batch, crops):
        assert np.array_equal(row, F.hog_vector(crop))
    assert not np.allclose(batch[0], batch[1])


@pytest.mark.parametrize("n", [1, 2, 7, 300, 301])
def test_histogram_median_equals_numpy_median(n):
    rng = np.random.default_rng(n)
    image = rng.integers(0, 256, (20, 20)).astype(np.uint8)
    where = np.zeros(image.shape, bool)
    where.ravel()[rng.permutation(image.size)[:n]] = True
    assert F._median_u8(image, where) == np.uint8(np.median(image[where]))


def test_extras_mean_and_spread_are_those_of_the_part_pixels():
    img, view = draw_part(L_SHAPE, 10.0)
    _, _, crop, inside = F.normalised_crops(img, view)
    extras = F.extras_vector(view, crop, inside)
    values = crop[inside].astype(float)
    assert extras[0] == view.radius_px
    assert extras[1] == pytest.approx(view.mask.sum() / (math.pi * view.radius_px**2))
    assert extras[2:] == pytest.approx([values.mean(), values.std()], rel=1e-12)
