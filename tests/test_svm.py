"""SVM model: training, the 9:1 split, the model file and its refusals (controller.vision.svm)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import skops.io as sio

from controller.errors import UserError
from controller.vision import svm


def blobs(n_per_class=20, classes=("a", "b", "c"), dim=6, seed=0):
    """Well-separated Gaussian clusters: (x, y)."""
    centres = np.random.default_rng(1234).normal(0, 5, (len(classes), dim))  # same clusters for every seed
    rng = np.random.default_rng(seed)
    x = np.concatenate([c + rng.normal(0, 1, (n_per_class, dim)) for c in centres])
    y = np.repeat(np.asarray(classes), n_per_class)
    return x, y


@pytest.fixture(scope="module")
def model():
    x, y = blobs()
    return svm.train_model(x, y, library_hash="lib-1", seed=3, C=10.0, gamma=0.1)


def test_trained_model_classifies_held_out_samples(model):
    x, y = blobs(seed=1)  # fresh samples of the same clusters
    labels, score = model.predict(x)
    assert np.mean(np.asarray(labels) == y) > 0.95
    assert model.info.heldout_accuracy > 0.9
    assert np.all((score > 0) & (score <= 1))


def test_split_is_9_to_1_and_stratified():
    y = np.repeat(["a", "b", "c", "d"], 30)
    train, test = svm.split_9_1(y, seed=0)
    assert len(test) == 12 and len(train) == 108
    assert set(train).isdisjoint(test)
    assert sorted(np.unique(y[test], return_counts=True)[1]) == [3, 3, 3, 3]


def test_probabilities_sum_to_one_in_the_class_order(model):
    x, _ = blobs(n_per_class=2, seed=4)
    p = model.proba(x)
    assert p.shape == (6, 3)
    assert np.allclose(p.sum(axis=1), 1.0)
    assert list(np.asarray(model.classes)[p.argmax(axis=1)]) == ["a", "a", "b", "b", "c", "c"]


def test_grid_search_picks_values_from_the_grid():
    x, y = blobs(n_per_class=12)
    c, gamma, cv = svm.search_hyperparameters(x, y, seed=0)
    assert c in svm.C_GRID
    assert any(np.isclose(gamma, f / x.shape[1]) for f in svm.GAMMA_FACTORS)
    assert 0.9 < cv <= 1.0


def test_training_is_deterministic_for_a_seed():
    x, y = blobs()
    a = svm.train_model(x, y, library_hash="h", seed=5, C=10.0, gamma=0.1)
    b = svm.train_model(x, y, library_hash="h", seed=5, C=10.0, gamma=0.1)
    assert np.array_equal(a.proba(x), b.proba(x))


def test_single_class_or_tiny_class_is_refused():
    x, _ = blobs()
    with pytest.raises(UserError, match="1 class"):
        svm.train_model(x, ["a"] * len(x), library_hash="h", C=1.0, gamma=0.1)
    y = np.array(["a"] * (len(x) - 2) + ["b", "b"])
    with pytest.raises(UserError, match="fewer than 5"):
        svm.train_model(x, y, library_hash="h", C=1.0, gamma=0.1)


def test_model_file_round_trip(model, tmp_path):
    path = tmp_path / "m.skops"
    svm.save_model(model, path)
    loaded = svm.load_model(path, library_hash="lib-1")
    x, _ = blobs(seed=2)
    assert loaded.info == model.info
    assert np.allclose(loaded.proba(x), model.proba(x))


def test_model_for_another_library_is_refused(model, tmp_path):
    path = tmp_path / "m.skops"
    svm.save_model(model, path)
    with pytest.raises(svm.StaleModelError, match="another part library"):
        svm.load_model(path, library_hash="lib-2")


@pytest.mark.parametrize("field,value,match", [("feature_version", "hog-glcm-0", "feature version"),
                                                ("sklearn_version", "0.1", "scikit-learn")])
def test_model_from_other_code_is_refused(model, tmp_path, field, value, match):
    path = tmp_path / "m.skops"
    svm.save_model(svm.SvmModel(model.pipeline, dataclasses.replace(model.info, **{field: value})), path)
    with pytest.raises(svm.StaleModelError, match=match):
        svm.load_model(path)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty"])
def test_damaged_model_file_is_a_one_line_error(model, tmp_path, damage):
    path = tmp_path / "m.skops"
    svm.save_model(model, path)
    data = path.read_bytes()
    path.write_bytes({"truncate": data[: len(data) // 2], "garbage": b"\x00junk" * 100, "empty": b""}[damage])
    with pytest.raises(svm.ModelError) as err:
        svm.load_model(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_missing_model_file(tmp_path):
    with pytest.raises(svm.ModelError, match="no such model file"):
        svm.load_model(tmp_path / "none.skops")


def test_foreign_skops_file_is_refused(tmp_path):
    from sklearn.tree import DecisionTreeClassifier

    x, y = blobs()
    path = tmp_path / "tree.skops"
    sio.dump({"format": svm.MODEL_FORMAT, "info": "{}", "pipeline": DecisionTreeClassifier().fit(x, y)}, path)
    with pytest.raises(svm.ModelError, match="untrusted type"):
        svm.load_model(path)
    sio.dump({"something": 1}, path)
    with pytest.raises(svm.ModelError, match="not a deltacell SVM model"):
        svm.load_model(path)


def test_fast_path_gives_the_pipeline_probabilities(model):
    assert model.fast is not None
    x, _ = blobs(n_per_class=5, seed=7)
    x = np.vstack([x, x + np.random.default_rng(0).normal(0, 3, x.shape)])  # also between the clusters
    assert np.allclose(model.fast.predict_proba(x), model.pipeline.predict_proba(x), atol=1e-12)


def test_fast_path_declines_a_pipeline_it_does_not_know():
    x, y = blobs()
    plain = svm.make_pipeline(10.0, 0.1, calibrated=False).fit(x, y)
    assert svm.FastRbf.from_pipeline(plain) is None
