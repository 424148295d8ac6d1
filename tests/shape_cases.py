"""Tiny fitted models of all eight methods, shared by the shape-space, glTF and plot tests.

pca/qpca fit a small articulated tube (82 vertices, 12 frames, K = 4); the sparse methods a
grid with three planted bumps (121 vertices, 12 frames, K = 3, two outer iterations).  Fitting
all eight takes well under a second; the results are cached per process.
"""

from __future__ import annotations

import functools

import numpy as np

from qcore.methods import METHODS, SPARSE_METHODS, make_estimator
from qcore.synthetic import articulated_tube, planted_deformations

ALL_METHODS = tuple(METHODS)
SPARSE_PARAMS = {"n_iter": 2, "n_admm_iter": 5, "random_state": 0}


@functools.lru_cache(maxsize=None)
def tube():
    v, f = articulated_tube(12, n_around=8, n_along=10, seed=0)
    return v, f


@functools.lru_cache(maxsize=None)
def bumps():
    v, f, _ = planted_deformations(12, regions=3, nx=10, ny=10, support_radius=0.3, direction="random", seed=0)
    return v, f


def data(method: str):
    """(vertices, faces) the method is fitted on."""
    return bumps() if method in SPARSE_METHODS else tube()


@functools.lru_cache(maxsize=None)
def fitted(method: str):
    """(model, vertices, faces) for ``method``; the model must not be modified by callers."""
    v, f = data(method)
    if method in SPARSE_METHODS:
        model = make_estimator(method, 3, dict(SPARSE_PARAMS)).fit(v, f)
    else:
        model = make_estimator(method, 4).fit(v, f)
    return model, v, f


def reference(method: str):
    """The training weights, centroids (pca/qpca, else None) and ``inverse_transform`` of the training frames."""
    model, v, f = fitted(method)
    if method in SPARSE_METHODS:
        return model.weights_, None, model.inverse_transform(model.weights_)
    return model.weights_, model.centroids_, model.inverse_transform(model.weights_, model.centroids_)


def max_abs(a, b) -> float:
    return float(np.abs(np.asarray(a, float) - np.asarray(b, float)).max())
