"""Cross-validated error curves (thesis section 6.2.1, Figures 6.1, 6.2, 6.5 and 6.6).

For K = 1..K_max the frames are projected on the first K components and E_RMS (6.1) is
measured on the training frames and, with k-fold cross-validation, on the held-out frames,
averaged over the folds.  Memory is the number of floats that store K components: 3n per
real component, 4n per quaternion component (section 6.2.1).
"""

from __future__ import annotations

import numbers

import numpy as np

from .metrics import e_rms

__all__ = ["kfold_splits", "clone", "error_curve", "error_curves"]


def clone(estimator):
    """A fresh, unfitted estimator with the same parameters."""
    return type(estimator)(**estimator.get_params())


def kfold_splits(n_frames: int, folds: int, seed=0):
    """Shuffled k-fold splits of frame indices: a list of (train, test) index arrays."""
    if not isinstance(folds, numbers.Integral) or isinstance(folds, bool):
        raise ValueError(f"folds must be a whole number, got {folds!r}")
    folds = int(folds)
    if not 2 <= folds <= n_frames:
        raise ValueError(f"folds must be between 2 and the number of frames ({n_frames}), got {folds}")
    order = np.random.default_rng(seed).permutation(n_frames)
    parts = np.array_split(order, folds)
    return [(np.sort(np.concatenate(parts[:i] + parts[i + 1 :])), np.sort(parts[i])) for i in range(folds)]


def error_curve(model, vertices, masses="model") -> np.ndarray:
    """E_RMS (6.1) of ``vertices`` projected on the first 1..K components of a fitted ``model``.

    Uses the model's own projection: orthogonal (4.17/4.19) for PCA and QPCA, least squares
    (5.24-5.28) for the sparse methods.  ``masses``: "model" uses the model's vertex masses when
    it is mass-weighted (else plain E_RMS), None forces plain E_RMS, an (n,) array weights the
    error explicitly.
    """
    v = np.asarray(vertices, dtype=float)
    m = getattr(model, "masses_", None) if isinstance(masses, str) and masses == "model" else masses
    if m is None and hasattr(model, "squared_errors_by_rank"):  # the sparse methods: from K x K matrices
        return np.sqrt(model.squared_errors_by_rank(v) / (v.shape[0] * v.shape[1]))
    return np.array([e_rms(v, rec, m) for rec in model.reconstructions_by_rank(v)])


def _pad(curve: np.ndarray, length: int) -> np.ndarray:
    """Extend a curve cut short by a rank-limited fit with its last value."""
    return curve if len(curve) >= length else np.concatenate([curve, np.full(length - len(curve), curve[-1])])


def error_curves(estimator, vertices, faces=None, folds=None, seed=0, masses="model", progress=None) -> dict:
    """Training and (with ``folds``) test E_RMS against the number of components and memory.

    Returns the ``error_curves`` object of ``result.json``: ``components`` [1..K],
    ``train_erms``, ``test_erms`` (None without folds), ``folds``, ``memory_floats`` (floats
    of K dense components).  ``progress(stage, fraction, fold)`` is called before each fit.
    Every fold of a sparse method subtracts the rest shape of the whole sequence
    (``with_rest_shape_of``): the first frame, or the frame of the given index, even where
    that frame is one of the fold's held-out frames (a model keeps its rest shape, the glTF
    base, whatever frames it encodes).
    """
    v = np.asarray(vertices)
    report = progress or (lambda stage, fraction, iteration=None: None)
    if folds is None:
        report("evaluation", 0.0, None)
        model = clone(estimator).fit(v, faces)
        k = model.n_components_
        train, test = error_curve(model, v, masses), None
    else:
        models, trains, tests = [], [], []
        splits = kfold_splits(v.shape[0], folds, seed)
        if hasattr(estimator, "with_rest_shape_of"):
            estimator = estimator.with_rest_shape_of(v)
        for i, (tr, te) in enumerate(splits):
            report("evaluation", i / folds, i)
            model = clone(estimator).fit(v[tr], faces)
            models.append(model)
            trains.append(error_curve(model, v[tr], masses))
            tests.append(error_curve(model, v[te], masses))
        k = max(m.n_components_ for m in models)
        train = np.mean([_pad(c, k) for c in trains], axis=0)
        test = np.mean([_pad(c, k) for c in tests], axis=0)
    ks = np.arange(1, k + 1)
    return {
        "components": ks.tolist(),
        "train_erms": train.tolist(),
        "test_erms": None if test is None else test.tolist(),
        "folds": None if folds is None else int(folds),
        "memory_floats": (ks * estimator.floats_per_vertex * v.shape[1]).tolist(),
    }
