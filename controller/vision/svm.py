"""SVM appearance classifier (paper §2.3): training, the model file, prediction.

The model is ``StandardScaler -> SVC(RBF)`` with C and gamma chosen by a
cross-validated grid search, trained on 90 % of the samples and tested on the
other 10 % (the paper's 9:1 split); its probabilities are calibrated by
temperature scaling (``CalibratedClassifierCV``) so the SVM score and the fused
score are probabilities.

Model file: a skops archive (never a bare pickle; loading refuses any type not
in ``TRUSTED_TYPES``) holding the pipeline and a JSON header with the library's
content hash, the feature version, the scikit-learn version, the classes and
the fusion weights. A file that does not match the library or the code raises
``StaleModelError``; a truncated or foreign file raises ``ModelError`` (both
``UserError``: one line, exit 2).
"""
from __future__ import annotations

import json
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from controller.errors import UserError
from controller.vision.features import FEATURE_VERSION

MODEL_FORMAT = "deltacell-svm/1"
#: The library's cached model: ``<library>/.svm-model.skops`` (gitignored); see ``cached_model_path``.
CACHE_NAME = ".svm-model.skops"

#: Every type a model file may contain beyond skops' defaults; anything else is refused.
TRUSTED_TYPES = [
    "sklearn.pipeline.Pipeline",
    "sklearn.preprocessing._data.StandardScaler",
    "sklearn.svm._classes.SVC",
    "sklearn.calibration.CalibratedClassifierCV",
    "sklearn.calibration._CalibratedClassifier",
    "sklearn.calibration._TemperatureScaling",
    "sklearn.linear_model._logistic.LogisticRegression",
]

C_GRID = (1.0, 10.0, 100.0)
GAMMA_FACTORS = (0.25, 1.0, 4.0)  # times 1 / n_features (sklearn's "scale" on standardised data)


class ModelError(UserError):
    """A model file cannot be read (missing, truncated, corrupted, not a deltacell model)."""


class StaleModelError(ModelError):
    """A readable model that was made for another library, feature version or scikit-learn."""


@dataclass(frozen=True)
class ModelInfo:
    """What a model was trained on and how well it did (stored as JSON in the model file)."""

    library_hash: str
    classes: tuple[str, ...]
    C: float
    gamma: float
    heldout_accuracy: float
    n_train: int
    n_test: int
    seed: int
    source: str  # "synthesised" or the dataset folder
    orient: bool = True  # crops turned to the region's moment orientation
    feature_version: str = FEATURE_VERSION
    sklearn_version: str = field(default_factory=lambda: _sklearn_version())
    fusion: dict[str, float] | None = None  # weights of controller.vision.fused

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> "ModelInfo":
        data = json.loads(text)
        data["classes"] = tuple(data["classes"])
        return cls(**data)


@dataclass(frozen=True)
class SvmModel:
    """A trained pipeline and its header. ``classes`` order is the column order of log_proba."""

    pipeline: Any
    info: ModelInfo

    @property
    def classes(self) -> tuple[str, ...]:
        return self.info.classes

    def proba(self, features: np.ndarray) -> np.ndarray:
        """Calibrated class probabilities, shape (n, len(classes))."""
        x = np.atleast_2d(np.asarray(features, dtype=np.float64))
        if len(x) == 0:
            return np.zeros((0, len(self.classes)))
        p = self.pipeline.predict_proba(x)
        order = [list(self.pipeline.classes_).index(c) for c in self.classes]
        return p[:, order]

    def predict(self, features: np.ndarray) -> tuple[list[str], np.ndarray]:
        """(labels, calibrated probability of each label)."""
        p = self.proba(features)
        best = p.argmax(axis=1) if len(p) else np.zeros(0, dtype=int)
        return [self.classes[i] for i in best], p[np.arange(len(p)), best]


def _sklearn_version() -> str:
    import sklearn

    return sklearn.__version__


def make_pipeline(C: float, gamma: float, *, calibrated: bool, seed: int = 0) -> Any:
    """StandardScaler -> RBF SVC, optionally with temperature-scaled probabilities."""
    from sklearn.calibration import CalibratedClassifierCV
    from sklearn.pipeline import Pipeline
    from sklearn.preprocessing import StandardScaler
    from sklearn.svm import SVC

    svc = SVC(kernel="rbf", C=C, gamma=gamma, random_state=seed)
    # cv=3: stratified folds without shuffling (deterministic; keeps the model file's type list small)
    head = CalibratedClassifierCV(svc, method="temperature", ensemble=False, cv=3) if calibrated else svc
    return Pipeline([("scale", StandardScaler()), ("svm", head)])


def search_hyperparameters(x: np.ndarray, y: np.ndarray, *, seed: int = 0, n_jobs: int = 1
                           ) -> tuple[float, float, float]:
    """(C, gamma, mean CV accuracy) from a 3-fold stratified grid search over C_GRID x GAMMA_FACTORS."""
    from sklearn.model_selection import GridSearchCV, StratifiedKFold

    base_gamma = 1.0 / x.shape[1]
    grid = {"svm__C": list(C_GRID), "svm__gamma": [f * base_gamma for f in GAMMA_FACTORS]}
    search = GridSearchCV(make_pipeline(1.0, base_gamma, calibrated=False, seed=seed), grid,
                          cv=StratifiedKFold(3, shuffle=True, random_state=seed), n_jobs=n_jobs,
                          refit=False)
    search.fit(x, y)
    best = search.best_params_
    return float(best["svm__C"]), float(best["svm__gamma"]), float(search.best_score_)


def check_training_set(y: Sequence[str]) -> None:
    """Refuse a training set that cannot make a classifier (UserError)."""
    labels, counts = np.unique(np.asarray(y), return_counts=True)
    if len(labels) < 2:
        raise UserError(f"training set has {len(labels)} class(es) "
                        f"({', '.join(map(str, labels)) or 'none'}); at least 2 are needed")
    few = [str(lab) for lab, n in zip(labels, counts) if n < 3]
    if few:
        raise UserError(f"training set: class(es) {', '.join(few)} have fewer than 3 samples")


def split_9_1(y: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (train, test) of a stratified 9:1 split."""
    from sklearn.model_selection import train_test_split

    idx = np.arange(len(y))
    n_classes = len(np.unique(y))
    test_size = max(0.1, n_classes / len(y))  # at least one test sample per class
    train, test = train_test_split(idx, test_size=test_size, stratify=y, random_state=seed)
    return np.sort(train), np.sort(test)


def train_model(x: np.ndarray, y: Sequence[str], *, library_hash: str, seed: int = 0,
                source: str = "synthesised", orient: bool = True, C: float | None = None,
                gamma: float | None = None, classes: Sequence[str] | None = None,
                n_jobs: int = 1, fusion: Callable[[np.ndarray, np.ndarray, np.ndarray], dict] | None = None,
                progress: Callable[[str], None] | None = None) -> SvmModel:
    """Search C/gamma (unless given), fit on the 9 part, test on the 1 part.

    ``fusion(train_idx, test_idx, model)`` may return fusion weights to store in the header
    (controller.vision.fused fits them). ``classes`` fixes the column order (default: sorted).
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y).astype(str)
    check_training_set(y)
    train, test = split_9_1(y, seed)
    say = progress or (lambda _msg: None)
    if C is None or gamma is None:
        say("grid search C, gamma")
        C, gamma, _cv = search_hyperparameters(x[train], y[train], seed=seed, n_jobs=n_jobs)
    say(f"fit SVM (C={C:g}, gamma={gamma:.3g})")
    pipeline = make_pipeline(C, gamma, calibrated=True, seed=seed).fit(x[train], y[train])
    accuracy = float(np.mean(pipeline.predict(x[test]) == y[test]))
    info = ModelInfo(library_hash=library_hash,
                     classes=tuple(classes) if classes is not None else tuple(sorted(set(y))),
                     C=float(C), gamma=float(gamma), heldout_accuracy=accuracy,
                     n_train=len(train), n_test=len(test), seed=seed, source=source, orient=orient)
    model = SvmModel(pipeline, info)
    if fusion is not None:
        say("fit fusion weights")
        model = SvmModel(pipeline, _replace(info, fusion=fusion(train, test, model)))
    return model


def _replace(info: ModelInfo, **changes: Any) -> ModelInfo:
    from dataclasses import replace

    return replace(info, **changes)


def save_model(model: SvmModel, path: Path) -> None:
    """Write the model file atomically (a skops archive)."""
    import skops.io as sio

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    sio.dump({"format": MODEL_FORMAT, "info": model.info.to_json(), "pipeline": model.pipeline}, tmp)
    tmp.replace(path)


def load_model(path: Path, *, library_hash: str | None = None) -> SvmModel:
    """Read a model file without executing code from it; check it fits this library and code.

    Raises ModelError (unreadable / not a model) or StaleModelError (mismatch), naming the file.
    """
    import skops.io as sio

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ModelError(f"{path}: no such model file") from None
    except OSError as exc:
        raise ModelError(f"{path}: cannot read model: {exc.strerror or exc}") from None
    try:
        untrusted = [t for t in sio.get_untrusted_types(data=data) if t not in TRUSTED_TYPES]
        if untrusted:
            raise ModelError(f"{path}: model file contains untrusted type {untrusted[0]}; refused")
        content = sio.loads(data, trusted=TRUSTED_TYPES)
        if not isinstance(content, dict) or content.get("format") != MODEL_FORMAT:
            raise ModelError(f"{path}: not a deltacell SVM model file")
        info = ModelInfo.from_json(content["info"])
        pipeline = content["pipeline"]
    except ModelError:
        raise
    except zipfile.BadZipFile:
        raise ModelError(f"{path}: model file is truncated or corrupted (not a skops archive)") from None
    except Exception as exc:  # skops/zip/json raise many types for damaged archives
        raise ModelError(f"{path}: model file is corrupted ({type(exc).__name__})") from None
    if info.feature_version != FEATURE_VERSION:
        raise StaleModelError(f"{path}: model uses feature version {info.feature_version}, "
                              f"this deltacell uses {FEATURE_VERSION}; retrain it with `deltacell train`")
    if info.sklearn_version != _sklearn_version():
        raise StaleModelError(f"{path}: model was made with scikit-learn {info.sklearn_version}, "
                              f"this is {_sklearn_version()}; retrain it with `deltacell train`")
    if library_hash is not None and info.library_hash != library_hash:
        raise StaleModelError(f"{path}: model was trained for another part library "
                              f"(hash {info.library_hash[:12]}, this library {library_hash[:12]}); "
                              f"retrain it with `deltacell train`")
    if not hasattr(pipeline, "predict_proba") or set(info.classes) - set(map(str, pipeline.classes_)):
        raise ModelError(f"{path}: model file is inconsistent (its classes do not match its header)")
    return SvmModel(pipeline, info)


def cached_model_path(library_dir: Path) -> Path:
    """Where a library keeps its own trained model: ``<library>/.svm-model.skops``."""
    return Path(library_dir) / CACHE_NAME
