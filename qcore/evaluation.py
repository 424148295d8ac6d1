"""Cross-validated error curves (thesis section 6.2.1, Figures 6.1, 6.2, 6.5 and 6.6).

For K = 1..K_max the frames are projected on the first K components and E_RMS (6.1) is
measured on the training frames and, with k-fold cross-validation, on the held-out frames,
averaged over the folds.  Memory is the number of floats that store K components: 3n per
real component, 4n per quaternion component (section 6.2.1).

Two paths compute the same curves:

* :func:`refit_error_curves` fits every fold and reconstructs every frame at every K -- the
  reference, and the only path of the sparse methods;
* :func:`gram_error_curves` (pca and qpca on x, y, z frames) needs nothing but the Gram matrix of
  all frames, which the fit already made.  The Gram matrix of a fold's training frames is a
  block of it (4.7, 4.13; the mean frame of the fold, if subtracted, is removed in Gram space),
  a held-out frame's weights on the fold's basis ``u_k = Y_T v_k / sqrt(λ_k)`` (4.9, 4.15) are
  ``w_k = v_k* G_Th / sqrt(λ_k)`` (4.17), and its squared error is
  ``||y_h||² - Σ_k |w_k|²`` (orthonormal components).  A quaternion reconstruction keeps only
  the vector part of ``U W`` (section 4.3), which removes ``|Re(U W)|²`` from that error; with
  ``U W = Y_T β``, ``β = Σ_k c_k w_k``, the real part is linear in the frames' coordinates and its
  squared norm a quadratic form in the weights with a 4K x 4K matrix built from the 3f x 3f
  coordinate Gram matrix (:meth:`qcore.pca.QPCA._gram`).  Cost: O(folds f³) and no pass over
  the vertices, against folds fits plus K reconstructions of every frame.

Every fold weights vertices with the masses of the whole sequence (the mass matrix belongs to
the mesh; a fold's own "median" frame would give each fold a different metric).
"""

from __future__ import annotations

import numbers

import numpy as np
from sklearn.base import clone

from .metrics import e_rms
from .params import InvalidParameterError
from .quaternion import QArray

__all__ = ["kfold_splits", "error_curve", "error_curves", "refit_error_curves", "gram_error_curves",
           "fold_of_frame", "supports_gram_curves"]


def kfold_splits(n_frames: int, folds: int, seed=0):
    """Shuffled k-fold splits of frame indices: a list of (train, test) index arrays."""
    if not isinstance(folds, numbers.Integral) or isinstance(folds, bool):
        raise InvalidParameterError("folds", f"folds must be a whole number, got {folds!r}")
    folds = int(folds)
    if not 2 <= folds <= n_frames:
        raise InvalidParameterError("folds", f"folds must be between 2 and the number of frames ({n_frames}), got {folds}")
    order = np.random.default_rng(seed).permutation(n_frames)
    parts = np.array_split(order, folds)
    return [(np.sort(np.concatenate(parts[:i] + parts[i + 1 :])), np.sort(parts[i])) for i in range(folds)]


def error_curve(model, vertices, masses="model") -> np.ndarray:
    """E_RMS (6.1) of ``vertices`` projected on the first 1..K components of a fitted ``model``.

    Uses the model's own projection: orthogonal (4.17/4.19) for PCA and QPCA, least squares
    (5.24-5.28) for the sparse methods.  ``masses``: "model" uses the model's vertex masses when
    it is mass-weighted (else plain E_RMS), None forces plain E_RMS, an (n,) array weights the
    error explicitly.  For general quaternion frames (frames, n, 4), which QPCA accepts, the error
    is that of their vector part (x, y, z): a reconstruction returns positions, its real parts
    dropped (section 4.3).
    """
    v = np.asarray(vertices, dtype=float)
    m = getattr(model, "masses_", None) if isinstance(masses, str) and masses == "model" else masses
    if m is None and hasattr(model, "squared_errors_by_rank"):  # the sparse methods: from K x K matrices
        return np.sqrt(model.squared_errors_by_rank(v) / (v.shape[0] * v.shape[1]))
    positions = v[..., -3:]
    return np.array([e_rms(positions, rec, m) for rec in model.reconstructions_by_rank(v)])


def _pad(curve: np.ndarray, length: int) -> np.ndarray:
    """Extend a curve cut short by a rank-limited fit with its last value."""
    return curve if len(curve) >= length else np.concatenate([curve, np.full(length - len(curve), curve[-1])])


def fold_of_frame(n_frames: int, folds: int, seed=0) -> list:
    """The fold (0-based) in which each frame is held out by :func:`kfold_splits`."""
    out = np.empty(n_frames, dtype=int)
    for i, (_, test) in enumerate(kfold_splits(n_frames, folds, seed)):
        out[test] = i
    return out.tolist()


def _fixed_masses(estimator, vertices, faces):
    """``estimator`` with the masses of the whole sequence (None when it weights nothing)."""
    if getattr(estimator, "mass", None) is None or not hasattr(estimator, "centred_gram"):
        return estimator
    from .preprocessing import vertex_masses

    return clone(estimator).set_params(mass=vertex_masses(estimator.mass, np.asarray(vertices), faces))


def memory_floats(model) -> list[int]:
    """Numbers stored by the first 1, 2, ..., K components of a fitted ``model``: k n d for a dense
    basis (pca/qpca, d = 3 or 4 floats per vertex); for a sparse one (the SPLOCS family) only its
    vertex rows that are not zero, each d values and one vertex index, as its sparse storage
    (``basis.glb``'s sparse accessors) holds them."""
    d = model.floats_per_vertex
    components = getattr(model, "components_", None)
    if not hasattr(model, "squared_errors_by_rank") or components is None:  # dense
        return [int(k * model.n_vertices_ * d) for k in range(1, model.n_components_ + 1)]
    rows = np.any(np.asarray(components) != 0, axis=-1).sum(axis=1)  # nonzero vertex rows per component
    return np.cumsum(rows * (d + 1)).astype(int).tolist()


def _result(train, test, folds, n_frames, seed, floats_per_vertex, n_vertices) -> dict:
    ks = np.arange(1, len(train) + 1)
    return {
        "components": ks.tolist(),
        "train_erms": np.asarray(train).tolist(),
        "test_erms": None if test is None else np.asarray(test).tolist(),
        "folds": None if folds is None else int(folds),
        "fold_of_frame": None if folds is None else fold_of_frame(n_frames, folds, seed),
        "memory_floats": (ks * floats_per_vertex * n_vertices).tolist(),
    }


def refit_error_curves(estimator, vertices, faces=None, folds=None, seed=0, masses="model", progress=None) -> dict:
    """Training and (with ``folds``) test E_RMS against the number of components and memory,
    by fitting every fold and reconstructing its frames: the reference path.

    Returns the ``error_curves`` object of ``result.json``: ``components`` [1..K],
    ``train_erms``, ``test_erms`` (None without folds), ``folds``, ``fold_of_frame`` (the fold
    holding each frame out, None without folds), ``memory_floats`` (floats of K dense
    components; a job replaces it by :func:`memory_floats` of its fitted model, which counts a
    sparse basis's storage).  ``progress(stage, fraction, fold)`` is called before each fit.
    Every fold of a sparse method subtracts the rest shape of the whole sequence
    (``with_rest_shape_of``): the first frame, or the frame of the given index, even where
    that frame is one of the fold's held-out frames (a model keeps its rest shape, the glTF
    base, whatever frames it encodes); every fold of pca/qpca weights by the whole sequence's masses.
    """
    v = np.asarray(vertices)
    report = progress or (lambda stage, fraction, iteration=None: None)
    if folds is None:
        report("evaluation", 0.0, None)
        model = clone(estimator).fit(v, faces)
        train, test = error_curve(model, v, masses), None
    else:
        models, trains, tests = [], [], []
        splits = kfold_splits(v.shape[0], folds, seed)
        if hasattr(estimator, "with_rest_shape_of"):
            estimator = estimator.with_rest_shape_of(v)
        estimator = _fixed_masses(estimator, v, faces)
        for i, (tr, te) in enumerate(splits):
            report("evaluation", i / folds, i)
            try:
                model = clone(estimator).fit(v[tr], faces)
            except ValueError as exc:  # say which fold: e.g. one whose only training frame is the rest shape
                raise ValueError(f"fold {i + 1} of {folds} trains on frames {_frames_text(tr)}: {exc}; "
                                 f"use fewer folds or more frames") from None
            models.append(model)
            trains.append(error_curve(model, v[tr], masses))
            tests.append(error_curve(model, v[te], masses))
        k = max(m.n_components_ for m in models)
        train = np.mean([_pad(c, k) for c in trains], axis=0)
        test = np.mean([_pad(c, k) for c in tests], axis=0)
    return _result(train, test, folds, v.shape[0], seed, estimator.floats_per_vertex, v.shape[1])


def _frames_text(indices) -> str:
    """Frame indices for a message: all of a few, the first ones of many."""
    indices = [int(i) for i in indices]
    return ", ".join(map(str, indices)) if len(indices) <= 6 else ", ".join(map(str, indices[:5])) + ", ..."


def supports_gram_curves(estimator, vertices) -> bool:
    """Whether :func:`gram_error_curves` applies: pca or qpca on (frames, n, 3) frames."""
    from .pca_base import _ShapePCA

    return isinstance(estimator, _ShapePCA) and np.ndim(vertices) == 3 and np.shape(vertices)[-1] == 3


def error_curves(estimator, vertices, faces=None, folds=None, seed=0, masses="model", progress=None,
                 model=None) -> dict:
    """The ``error_curves`` of ``result.json`` (see :func:`refit_error_curves`): from the Gram
    matrix (:func:`gram_error_curves`) for pca/qpca, by refitting every fold otherwise.
    ``model``: the estimator already fitted on all ``vertices``, whose Gram matrix is reused."""
    if supports_gram_curves(estimator, vertices) and (isinstance(masses, str) and masses == "model"):
        return gram_error_curves(estimator, vertices, faces, folds, seed, model=model)
    return refit_error_curves(estimator, vertices, faces, folds, seed, masses, progress)


# --------------------------------------------------------------------------------------------
# the Gram-matrix path


def _coordinate_rows(d: int, f: int, frames) -> np.ndarray:
    """The rows of a (d f x d f) coordinate Gram matrix that belong to ``frames``, coordinate-major."""
    return (np.arange(d)[:, None] * f + np.asarray(frames)[None]).ravel()


class _FoldGram:
    """The Gram matrix ``gram`` (d f x d f, coordinate-major) of frames centred by the mean of
    one fold's ``train`` frames (when ``subtract_mean``): block (a, b) is
    ``<y_a - μ, y_b - μ> = G_ab - mean_t G_at - mean_t G_tb + mean_ts G_ts``, each block taken from
    ``gram`` in one copy, its mean terms from the d columns ``G P`` (P averages the training
    frames of each coordinate) and the symmetry of G."""

    def __init__(self, gram: np.ndarray, f: int, train, subtract_mean: bool):
        self.gram, self.f, self.d = gram, f, gram.shape[0] // f
        self.means = None
        if subtract_mean:
            P = np.zeros((self.d * f, self.d))
            for e in range(self.d):
                P[e * f + np.asarray(train), e] = 1.0 / len(train)
            self.means = gram @ P  # (d f, d): mean over the training frames t of G[., (e, t)]
            self.both = P.T @ self.means  # (d, d): mean over t, s of G[(c, t), (e, s)]

    def block(self, rows, cols) -> np.ndarray:
        """The centred block (d a x d b) of frames ``rows`` against frames ``cols``."""
        d, a, b = self.d, len(rows), len(cols)
        ri, ci = _coordinate_rows(d, self.f, rows), _coordinate_rows(d, self.f, cols)
        out = self.gram[np.ix_(ri, ci)]
        if self.means is not None:  # in place on the (c, a, e, b) view, the mean terms broadcast
            view = out.reshape(d, a, d, b)
            view -= self.means[ri].reshape(d, a, d)[..., None]  # mean_t G[(c, a), (e, t)]
            view -= self.means[ci].reshape(d, b, d).transpose(2, 0, 1)[:, None]  # = mean_t G[(e, b), (c, t)]
            view += self.both[:, None, :, None]
        return out

    def trace(self, frames) -> float:
        """``Σ_h ||y_h - μ||²_M`` over ``frames``: the trace of their centred block, without the block."""
        d = self.d
        ri = _coordinate_rows(d, self.f, frames)
        total = float(self.gram[ri, ri].sum())
        if self.means is not None:
            re = np.repeat(np.arange(d), len(frames))
            total += float(-2.0 * self.means[ri, re].sum() + len(frames) * np.trace(self.both))
        return total


def _quaternion_product_matrix(C: QArray) -> np.ndarray:
    """L with ``vec(c w)_d = Σ_q L[d, q] w_q`` for every entry c of ``C`` (m, K): shape (3, m, K, 4)."""
    c0, c1, c2, c3 = C.w, C.x, C.y, C.z
    return np.stack([np.stack([c1, c0, -c3, c2], -1),
                     np.stack([c2, c3, c0, -c1], -1),
                     np.stack([c3, -c2, c1, c0], -1)])


def _real_part_form(Ctt, C: QArray) -> np.ndarray:
    """The quadratic form ``N`` (k, 4, k, 4) of :func:`_real_part_norms`: ``N = Aᵀ C_TT A``, ``A``
    (3m x 4k) from ``c`` (:func:`_quaternion_product_matrix`); one per fold, for its training and
    held-out frames alike."""
    m, k = C.shape
    A = _quaternion_product_matrix(C).reshape(3 * m, 4 * k)
    return (A.T @ (Ctt @ A)).reshape(k, 4, k, 4)


def _real_part_norms(N: np.ndarray, W: QArray) -> np.ndarray:
    """``|Re(Σ_{k<=K} u_k w_k)|²_M`` (summed over the frames of ``W``) for K = 1..k: the part of a
    quaternion reconstruction's error that dropping the real part removes (section 4.3).

    With ``u_k = Y_T c_k`` the real part at vertex v is ``-Σ_{t,d} y_tvd vec(β_t)_d``,
    ``β = Σ_k c_k w_k``, so its squared M-norm is ``bᵀ C_TT b`` with ``b = A ω``: the form
    ``N = Aᵀ C_TT A`` of :func:`_real_part_form`, ``ω`` the 4k parts of the weights.
    """
    k = N.shape[0]
    omega = W.T.to_array().reshape(-1, 4 * k)  # (frames, 4k)
    # Σ_h ωᵀ N ω over the frames h = Σ_{jqlr} N_jqlr (Σ_h ω_hjq ω_hlr): one (4k x 4k) product of the weights
    P = (N * (omega.T @ omega).reshape(k, 4, k, 4)).sum(axis=(1, 3))
    return np.diagonal(P.cumsum(axis=0).cumsum(axis=1)).copy()


def _fold_sums(estimator, gram, f, n_vertices, train, test, subtract_mean, start=None):
    """Squared-error sums (M-norm) of one fold's training frames and (``test`` not None) held-out
    frames for K = 1..k, from the Gram matrix ``gram`` (d f x d f) of the ``f`` frames alone; k is what a fit of the
    training frames keeps (:meth:`qcore.pca_base._ShapePCA._kept`)."""
    from . import preprocessing as pre
    from .pca import QPCA, quaternion_gram_block

    quaternion = isinstance(estimator, QPCA)
    m = len(train)
    centred = _FoldGram(gram, f, train, subtract_mean)
    Ctt = centred.block(train, train)  # (d m, d m)
    d = centred.d
    G = quaternion_gram_block(Ctt.reshape(d, m, d, m)) if quaternion else Ctt
    total = estimator._trace(G)
    mode, value = pre.check_n_components(estimator.n_components, estimator._max_rank(m, n_vertices))
    lam, V = estimator._eig(G, estimator._max_rank(m, n_vertices) if mode == "energy" else value, start)
    lam, k, rank = estimator._kept(lam, total, mode, value, m)
    k = min(k, rank)
    lam, V = lam[:k], V[:, :k]
    C = V / np.sqrt(lam)  # u_k = Y_T c_k (4.9, 4.15)
    train_sum = total - np.cumsum(lam)  # Σ_t ||y_t||² - Σ_k λ_k: the weights of u_k have squared norm λ_k
    if quaternion:
        N = _real_part_form(Ctt, C)
        train_sum = train_sum - _real_part_norms(N, C.H @ G)
    if test is None:
        return np.clip(train_sum, 0.0, None), None
    norms = centred.trace(test)  # Σ_h ||y_h - μ||²_M
    Cth = centred.block(train, test)
    if quaternion:
        W = C.H @ quaternion_gram_block(Cth.reshape(d, m, d, len(test)))  # w_k = c_k* Y_T* M y_h (4.17), (k, h)
        test_sum = norms - np.cumsum(W.norm2().sum(axis=1)) - _real_part_norms(N, W)
    else:
        W = C.T @ Cth
        test_sum = norms - np.cumsum(np.sum(W * W, axis=1))
    return np.clip(train_sum, 0.0, None), np.clip(test_sum, 0.0, None)


def _fold_start(model):
    """Vectors to start each fold's eigensolver from: the fit's own eigenvectors of the Gram matrix
    of all frames, as frame vectors (``W = C* G = Λ^½ V*`` of 4.17: the model's weights, up to
    scale and phase); a fold's Gram matrix is a block of that matrix, so their rows of the fold's
    training frames are near its top eigenvectors.  Only QPCA's Krylov solver uses them, and only
    when the fit's Gram matrix is the folds' (reused: no mean frame subtracted, whose centring
    would differ fold by fold and put the constant frame vector in each fold's null space)."""
    from .pca import QPCA

    if not isinstance(model, QPCA) or getattr(model, "weights_", None) is None:
        return None
    return QArray.from_array(model.weights_).conj()


def gram_error_curves(estimator, vertices, faces=None, folds=None, seed=0, model=None) -> dict:
    """:func:`refit_error_curves` of pca/qpca from the one Gram matrix of all frames (see the module
    docstring): the same curves, without refitting a fold or reconstructing a frame.

    ``model``: ``estimator`` fitted on ``vertices`` (with ``faces``); its Gram matrix
    (:attr:`gram_`) and masses are reused when it was fitted by snapshots without subtracting
    the mean frame, else the Gram matrix is made once here.
    """
    v = np.asarray(vertices)
    f, n = v.shape[:2]
    reuse = (model is not None and getattr(model, "gram_", None) is not None and not model.subtract_mean
             and isinstance(model.gram_, np.ndarray))
    if reuse:
        gram, masses = model.gram_, model.masses_
    else:
        gram, masses = estimator.centred_gram(v, faces)
    scale = float(f and (n if masses is None else np.sum(masses)))
    if folds is None:
        train, _ = _fold_sums(estimator, gram, f, n, np.arange(f), None, estimator.subtract_mean)
        return _result(np.sqrt(train / (f * scale)), None, None, f, seed, estimator.floats_per_vertex, n)
    trains, tests = [], []
    start = _fold_start(model) if reuse else None  # the model's eigenvectors are of this Gram matrix
    for tr, te in kfold_splits(f, folds, seed):
        a, b = _fold_sums(estimator, gram, f, n, tr, te, estimator.subtract_mean, None if start is None else start[tr])
        trains.append(np.sqrt(a / (len(tr) * scale)))
        tests.append(np.sqrt(b / (len(te) * scale)))
    k = max(len(c) for c in trains)
    train = np.mean([_pad(c, k) for c in trains], axis=0)
    test = np.mean([_pad(c, k) for c in tests], axis=0)
    return _result(train, test, folds, f, seed, estimator.floats_per_vertex, n)
