"""Quantization of a file's base shape, vectors and weights to an error budget, and the errors it
is measured by (E_RMS of (6.1) against the model's exact frames and against the input): what
``basis.compact.glb`` and ``basis.quaternion.glb`` share (:mod:`qcore.gltf_write`,
:mod:`qcore.gltf_quaternion`); the step and bit choices themselves are :mod:`qcore.glb`'s.
"""

from __future__ import annotations

import math

import numpy as np

from . import glb as G
from .projection import shift_frames

__all__ = ["frame_errors", "input_errors", "vector_stats", "quantize_frames", "Residual"]


def _bits(peaks) -> list:
    """Bits of a signed integer whose largest magnitude is each of ``peaks`` (0 for all zeros)."""
    return [int(math.ceil(math.log2(p + 1))) + 1 if p > 0 else 0 for p in peaks]


def _squares(a, b, masses) -> float:
    """The (mass-weighted) sum of squares of ``a - b`` (frames, n, 3): one subtraction, one
    multiplication and one BLAS product, rather than a strided sum over the last axis of length 3."""
    d = np.subtract(a, b).reshape(len(a), -1)
    np.multiply(d, d, out=d)
    return float(d.sum()) if masses is None else float((d @ np.repeat(np.asarray(masses, dtype=float), 3)).sum())


def frame_errors(exact, predicted, masses) -> tuple[float, float]:
    """E_RMS (6.1) of a file's frames against the exact ones, and the largest vertex error.

    Both are written into the quantized files' JSON (``extras.qshape.quantization``), so their
    bytes depend on these exact numbers: keep the arithmetic as it is."""
    return _errors(exact - predicted, masses)[:2]


def _errors(d, masses) -> tuple[float, float, float]:
    """:func:`frame_errors` of the differences ``d`` (frames, n, 3), and their (mass-weighted) sum
    of squares ``Σ_t Σ_v m_v |d_tv|²``."""
    d2 = np.square(d).reshape(-1, 3) @ np.ones(3)  # |d_tv|²: one BLAS product, not an inner loop of 3
    d2 = d2.reshape(d.shape[:2])
    raw = d2.sum() if masses is None else float((d2 @ masses).sum())
    total = raw if masses is None else raw / float(np.mean(masses))
    return float(np.sqrt(total / d2.size)), float(np.sqrt(d2.max())), float(raw)


class Residual:
    """The model's residual ``R = reference - exact`` (frames, n, 3) of one K, for the files'
    errors against the input by inner products: ``|R + d|² = |R|² + 2 <R, d> + |d|²`` (mass-
    weighted), with ``d = exact - predicted`` the file's own error, already measured."""

    def __init__(self, reference, exact, masses):
        R = np.subtract(reference, exact).reshape(len(exact), -1)
        self.weighted = R if masses is None else R * np.repeat(np.asarray(masses, dtype=float), 3)[None]
        self.squares = float(np.dot(R.ravel(), self.weighted.ravel()))
        self.exact = exact
        self.denominator = len(exact) * (exact.shape[1] if masses is None else float(np.sum(masses)))

    def input_e_rms(self, d, d_squares: float) -> float:
        """E_RMS (6.1) of ``exact - d`` against the reference; ``d_squares``: ``d``'s weighted sum of squares."""
        total = self.squares + 2.0 * float(np.dot(self.weighted.ravel(), d.ravel())) + d_squares
        return float(np.sqrt(max(total, 0.0) / self.denominator))


def input_errors(reference, predicted, masses) -> float:
    """E_RMS (6.1) of a file's frames against the input ``reference`` (as :func:`qcore.metrics.e_rms`)."""
    total = _squares(reference, predicted, masses)
    f, n = reference.shape[:2]
    return float(np.sqrt(total / (f * (n if masses is None else float(np.sum(masses))))))


def vector_stats(vectors: np.ndarray) -> dict:
    """What quantizing the stored ``vectors`` (M, n, d) needs of each, whatever the budget: its
    largest |coordinate| (``amp``), mean square (``mean_squares``) and per-coordinate min/max
    (``lo``, ``hi``, for the accessors' bounds).  Rows are independent, so the statistics of the
    first M' vectors are the first M' rows."""
    M = len(vectors)
    flat = vectors.reshape(M, -1)
    lo, hi = G.bounds_of(vectors) if M else (np.zeros((0, vectors.shape[-1])),) * 2
    return {"amp": np.abs(flat).max(axis=1) if M else np.zeros(0),
            "mean_squares": np.einsum("mi,mi->m", flat, flat) / max(flat.shape[1], 1), "lo": lo, "hi": hi}


def _prefix(stats: dict | None, M: int) -> dict | None:
    return None if stats is None else {k: v[:M] for k, v in stats.items()}


def quantize_frames(base, vectors, anim, exact, translations, masses, budget, reconstruct, compress, fold_steps=True,
                    reference=None, stats=None, residual: Residual | None = None):
    """Quantize a base shape and the stored ``vectors`` (M, n, d) to ``budget``; see :mod:`qcore.glb`.

    ``anim`` (f, M) or (f, M, 4): each vector's real or quaternion weight per frame, in input
    units; ``reconstruct(anim_local, q)`` gives the local (node-space) displacement of every frame
    from the vectors ``q`` and their local weights.  ``fold_steps``: the weights carry each
    vector's step (a morph target holds integers); else ``q`` comes as ``q * steps / step`` and
    the weights stay in input units (the quaternion file's ``scales``).  The weights are
    EXPONENTIAL-filtered when ``compress`` (the four parts of a quaternion weight sharing one
    exponent).  ``within_budget`` says whether the measured error met the budget (16-bit
    integers cannot hold an almost exact model); ``input_e_rms`` the error against ``reference``.  Returns a dict:
    offset and step of the base (the mesh node's translation and scale), ``base_q``, ``q``,
    ``steps`` (input units per integer, per vector), ``anim_local`` (float32 as a reader decodes
    them), ``weight_bits``, ``e_rms`` and ``max_error`` of the file's frames against ``exact``;
    ``base_q`` and ``q`` are whole numbers held as floats, ``bits`` their signed widths.
    Measured, not estimated: when the first steps exceed the budget they are refined once more.
    ``stats``: :func:`vector_stats` of ``vectors`` when the caller has them; with it ``lo_q`` and
    ``hi_q`` are the per-vector bounds of ``q`` (rounding is monotonic, so ``min rint(x / d) =
    rint(min x / d)``).  ``residual``: the :class:`Residual` of ``reference`` and ``exact``, to
    measure the input error from inner products.
    """
    M = len(vectors)
    lo, hi = base.min(axis=0), base.max(axis=0)
    offset = (lo + hi) / 2
    half = float(((hi - lo) / 2).max())
    if stats is None:
        flat_vectors = vectors.reshape(M, -1)
        amp = np.abs(flat_vectors).max(axis=1) if M else np.zeros(0)
        mean_squares = np.einsum("mi,mi->m", flat_vectors, flat_vectors) / max(flat_vectors.shape[1], 1)
    else:
        amp, mean_squares = stats["amp"], stats["mean_squares"]
    parts = anim.reshape(len(anim), M, -1)
    rms = np.sqrt(np.mean(np.sum(parts ** 2, axis=-1), axis=0)) if M else np.zeros(0)  # RMS of |w| per vector
    width = parts.shape[-1]
    signal = float(np.sqrt(np.sum(rms ** 2 * mean_squares * vectors.shape[-1]))) if M else 0.0
    target = None if budget is None else 0.97 * budget  # the noise model is good to a few per cent
    for _ in range(4):
        steps = G.choose_steps(half, amp, rms, target)
        s = steps.base
        base_q = np.rint((base - offset) / s)
        q = np.divide(vectors, steps.vectors[:, None, None])
        np.rint(q, out=q)  # integers, kept as floats for the GEMM
        bits = G.weight_bits(signal / s, None if budget is None else target / s)
        ratio = steps.vectors / s
        w_acc = parts * ratio[None, :, None] if fold_steps else parts
        _, w_dec = (G.exp_filter(w_acc.reshape(-1, width), bits, "Separate" if width == 1 else "SharedVector")
                    if compress and bits < 23 and w_acc.size else (None, G.to_float32(w_acc)))
        w_dec = w_dec.reshape(anim.shape)
        predicted = reconstruct(w_dec.astype(float), q if fold_steps else q * ratio[:, None, None])
        predicted += base_q[None]  # in place: the frames are the largest arrays here
        predicted *= s
        if translations is None:
            predicted += offset[None, None]
        else:
            shift_frames(predicted, offset[None] + translations)
        d = np.subtract(exact, predicted, out=predicted)  # the frames are not needed again, their errors are
        err, worst, d_squares = _errors(d, masses)
        if budget is None or err <= budget or err == 0:
            break
        target = target * 0.95 * budget / err
    out = {"offset": offset, "step": s, "base_q": base_q, "q": q, "integer": True,
           "steps": steps.vectors, "anim_local": w_dec, "bits": _bits(np.rint(amp / steps.vectors)),
           "weight_bits": bits, "e_rms": err, "within_budget": budget is None or err <= budget, "max_error": worst,
           "input_e_rms": None if reference is None else (
               residual or Residual(reference, exact, masses)).input_e_rms(d, d_squares)}
    if stats is not None:
        d = steps.vectors[:, None]
        out["lo_q"], out["hi_q"] = np.rint(stats["lo"] / d), np.rint(stats["hi"] / d)
    return out
