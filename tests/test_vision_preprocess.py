"""Preprocessing and segmentation: polarity, uneven light, sub-pixel centroids, flags, blank images."""
from __future__ import annotations

import numpy as np
import pytest

from controller.vision.errors import ImageError
from controller.vision.preprocess import otsu_threshold, segment
from sim_backend.scene_render import Placement, random_placements, render_scene


def _match(regions, truth):
    out = []
    for t in truth:
        d = [np.hypot(r.centroid_px[0] - t.centroid_px[0], r.centroid_px[1] - t.centroid_px[1]) for r in regions]
        out.append((regions[int(np.argmin(d))], min(d), t))
    return out


@pytest.mark.parametrize("background", ["light", "dark"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_part_is_one_region_with_a_subpixel_centroid(background, seed):
    rng = np.random.default_rng(seed)
    placements = random_placements(rng, 6, flip_probability=0.5)
    scene = render_scene(placements, background=background, light_gradient=0.15, noise_sigma=2.0, seed=seed)
    regions = segment(scene.image)
    assert len(regions) == 6
    errors = [d for _, d, _ in _match(regions, scene.truth)]
    assert np.median(errors) < 0.2 and max(errors) < 0.5
    for region, _, t in _match(regions, scene.truth):
        assert region.area_px == pytest.approx(t.area_px, rel=0.04)
        assert region.radius_px == pytest.approx(t.radius_px, abs=1.5)
        assert region.flags == ()
        assert region.mask.shape == region.coverage.shape == region.bbox[:1:-1]


def test_region_geometry_is_consistent():
    scene = render_scene([Placement("hook", (100.2, 90.7), 20.0)], (200, 200))
    (r,) = segment(scene.image)
    x0, y0, w, h = r.bbox
    full = r.full_mask((200, 200))
    assert full.sum() == r.mask.sum() and full[int(r.pixel_centroid_px[1]), :].any()
    # contour counter-clockwise on screen: negative shoelace sum in the y-down frame
    x, y = r.contour_px[:, 0], r.contour_px[:, 1]
    assert np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0
    assert x0 <= x.min() and x.max() <= x0 + w and y0 <= y.min() and y.max() <= y0 + h
    assert len(r.edge_px) > 100 and r.edge_px.dtype.kind == "i"
    # holes are filled: the part's hole lies inside the mask
    assert r.coverage.max() == 1.0 and r.mask.sum() > 0.9 * r.area_px


def test_holes_are_filled_and_each_part_is_one_region():
    scene = render_scene([Placement("plate2", (100.0, 100.0), 0.0)], (200, 200))
    (r,) = segment(scene.image)
    assert r.mask[100 - r.bbox[1], 100 - r.bbox[0]]  # the centre hole is inside the silhouette
    assert r.area_px == pytest.approx(scene.truth[0].area_px, rel=0.01)


def test_part_touching_the_border_is_flagged_not_crashed_on():
    scene = render_scene([Placement("bracket", (10.0, 100.0), 0.0), Placement("gear6", (120.0, 100.0), 0.0)],
                         (200, 200))
    regions = segment(scene.image)
    flags = {tuple(r.flags) for r in regions}
    assert ("touches_border",) in flags and () in flags


def test_a_narrow_neck_is_flagged_as_touching_parts():
    # two plates joined corner to corner by a thin bridge of material
    a = Placement("plate2", (70.0, 100.0), 0.0)
    b = Placement("plate2", (150.0, 100.0), 0.0)
    scene = render_scene([a, b], (220, 200), noise_sigma=0.0)
    img = scene.image.copy()
    img[98:102, 95:126] = 72  # a 4 px bridge between the plates
    regions = segment(img)
    assert len(regions) == 1 and "touching_parts" in regions[0].flags


def test_single_parts_are_not_flagged_as_touching():
    rng = np.random.default_rng(11)
    for _ in range(3):
        scene = render_scene(random_placements(rng, 14, (700, 700), labels=None), (700, 700), seed=3)
        assert all("touching_parts" not in r.flags for r in segment(scene.image))


def test_noise_only_and_empty_table_give_no_regions():
    assert segment(render_scene([], light_gradient=0.15, noise_sigma=2.0).image) == []
    assert segment(render_scene([], background="dark", light_gradient=0.15).image) == []


@pytest.mark.parametrize("value", [0, 255, 128])
def test_uniform_image_is_refused(value):
    with pytest.raises(ImageError, match="uniform"):
        segment(np.full((100, 100), value, np.uint8), name="blank.png")


@pytest.mark.parametrize("bad", [np.zeros((0, 0), np.uint8), np.zeros((10, 10, 3), np.uint8),
                                 np.zeros((10, 10), np.float32), "not an array"])
def test_non_gray_input_is_refused(bad):
    with pytest.raises(ImageError):
        segment(bad)


def test_otsu_threshold_splits_two_modes():
    hist = np.zeros(256)
    hist[40:50] = 100
    hist[200:210] = 50
    assert 49 <= otsu_threshold(hist) < 200


def test_strong_light_gradient_that_saturates_the_table_still_segments():
    rng = np.random.default_rng(5)
    scene = render_scene(random_placements(rng, 6), light_gradient=0.3, seed=5)  # 222 * 1.3 clips at 255
    assert (scene.image == 255).mean() > 0.05
    regions = segment(scene.image)
    assert len(regions) == 6
    for region, d, t in _match(regions, scene.truth):
        assert d < 0.5 and region.area_px == pytest.approx(t.area_px, rel=0.04)


@pytest.mark.parametrize("seed", [1, 2])
def test_precise_picks_the_regions_measured_in_full_the_rest_stay_coarse(seed):
    """segment(precise=...): the chosen regions are exactly those of a full segmentation; the others
    come from the binary mask: centroid within half a pixel of the truth, radius not below it."""
    from controller.vision.preprocess import shoelace

    rng = np.random.default_rng(seed)
    scene = render_scene(random_placements(rng, 6, flip_probability=0.5), noise_sigma=2.0, seed=seed)
    full = segment(scene.image)
    seen = []

    def precise(coarse):
        seen.append(len(coarse))
        return [i % 2 == 0 for i in range(len(coarse))]

    mixed = segment(scene.image, precise=precise)
    assert seen == [6] and len(mixed) == 6
    kept = [r for r in mixed if r.coverage.dtype == np.float32 and np.any((r.coverage > 0) & (r.coverage < 1))]
    assert len(kept) == 3  # the soft coverage has fractional edge pixels; a coarse one is 0/1
    for r in kept:
        (same,) = [f for f in full if f.bbox == r.bbox]
        assert same.centroid_px == r.centroid_px and np.array_equal(same.contour_px, r.contour_px)
    for r, d, t in _match([r for r in mixed if r not in kept], scene.truth):
        if d > 1.0:
            continue  # a truth matched to a region measured in full, not to this coarse one
        assert d < 0.5 and r.radius_px >= t.radius_px - 0.5
        assert t.area_px <= r.area_px < 1.2 * t.area_px and r.flags == ()  # edge pixels count whole
        assert shoelace(r.contour_px) < 0  # counter-clockwise on screen, like a full region's
