"""Fusion of FD contour distances and SVM probabilities (controller.vision.fused)."""
from __future__ import annotations

import numpy as np
import pytest

from controller.vision import fused

# classes 0, 1 share a contour; classes 2, 3 share a texture
SAME_CONTOUR = {0: 1, 1: 0}
SAME_TEXTURE = {2: 3, 3: 2}


def evidence(truth, seed=0):
    """Synthetic (fd distances, svm probabilities) with each method's blind spot built in."""
    rng = np.random.default_rng(seed)
    n, k = len(truth), 4
    d = rng.uniform(0.3, 1.0, (n, k))
    p = rng.uniform(0.0, 0.05, (n, k))
    for i, t in enumerate(truth):
        d[i, t] = rng.uniform(0.0, 0.08)
        p[i, t] = rng.uniform(0.6, 0.9)
        if t in SAME_CONTOUR:  # FD cannot tell these apart
            d[i, SAME_CONTOUR[t]] = d[i, t] + rng.normal(0, 0.01)
        if t in SAME_TEXTURE:  # the SVM is torn between these
            p[i, SAME_TEXTURE[t]] = p[i, t] * rng.uniform(0.9, 1.3)
    p /= p.sum(axis=1, keepdims=True)
    return np.abs(d), p


@pytest.fixture(scope="module")
def weights():
    truth = np.tile(np.arange(4), 50)
    d, p = evidence(truth, seed=1)
    return fused.fit_fusion(d, p, truth)


def test_fused_tells_apart_what_each_method_confuses(weights):
    truth = np.tile(np.arange(4), 40)
    d, p = evidence(truth, seed=2)
    fd_only = d.argmin(axis=1)
    svm_only = p.argmax(axis=1)
    label, score = fused.fuse(d, p, weights)
    assert np.mean(fd_only[truth < 2] == truth[truth < 2]) < 0.8  # FD blind spot
    assert np.mean(svm_only[truth >= 2] == truth[truth >= 2]) < 0.8  # SVM blind spot
    assert np.mean(label == truth) >= 0.99
    assert np.all((score >= 0) & (score <= 1))


def test_weights_have_the_expected_signs(weights):
    assert weights.w_svm > 0  # a likelier appearance raises the score
    assert weights.w_fd < 0 or weights.w_logfd < 0  # a larger contour distance lowers it


def test_unknown_object_is_rejected(weights):
    rng = np.random.default_rng(3)
    d = rng.uniform(0.5, 1.0, (5, 4))  # no contour matches
    p = np.full((5, 4), 0.25)  # the SVM has no idea
    label, score = fused.fuse(d, p, weights)
    assert np.all(label == -1)
    assert np.all(score < weights.accept)


def test_fd_rejection_is_respected(weights):
    truth = np.arange(4)
    d, p = evidence(truth, seed=4)
    label, _ = fused.fuse(d, p, weights, fd_rejected=np.array([True, False, False, False]))
    assert label[0] == -1 and list(label[1:]) == [1, 2, 3]


def test_score_is_calibrated(weights):
    truth = np.tile(np.arange(4), 100)
    d, p = evidence(truth, seed=5)
    q = fused.fused_proba(d, p, weights)
    hit = np.arange(4)[None, :] == truth[:, None]
    for lo, hi in [(0.0, 0.2), (0.8, 1.0)]:
        sel = (q >= lo) & (q < hi)
        assert lo - 0.1 <= hit[sel].mean() <= hi + 0.1


def test_weights_round_trip_through_a_dict(weights):
    assert fused.FusionWeights.from_dict(weights.to_dict()) == weights


def test_shape_mismatch_and_empty_input():
    w = fused.FusionWeights(1.0, -1.0, 0.0, 0.0, 1e-3)
    with pytest.raises(ValueError):
        fused.fuse(np.zeros((2, 3)), np.zeros((2, 4)), w)
    label, score = fused.fuse(np.zeros((0, 3)), np.zeros((0, 3)), w)
    assert label.shape == (0,) and score.shape == (0,)
