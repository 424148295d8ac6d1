"""Error measures of the evaluation chapter (thesis 6.1).

The variance a component explains is the estimators' ``explained_variance_ratio_``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["e_rms", "squared_errors"]


def squared_errors(vertices, reconstructed, masses=None) -> np.ndarray:
    """Per-frame squared (mass-weighted) errors ``||y_i - y_i^proj||_M^2``, shape (frames,)."""
    d = np.asarray(vertices, dtype=float) - np.asarray(reconstructed, dtype=float)
    d2 = np.einsum("fvc,fvc->fv", d, d)
    return d2.sum(axis=1) if masses is None else d2 @ np.asarray(masses, dtype=float)


def e_rms(vertices, reconstructed, masses=None) -> float:
    """Root-mean-square error of (6.1):

        E_RMS = sqrt( Σ_i ||y_i - y_i^proj||_M^2 / (f ||1||_M^2) ),

    with ``||1||_M^2 = Σ_v m_v`` (n without mass weighting).  Frames are (frames, n, 3).
    """
    v = np.asarray(vertices)
    if v.shape != np.shape(reconstructed):
        raise ValueError(f"shapes differ: {v.shape} and {np.shape(reconstructed)}")
    if masses is not None and np.shape(masses) != (v.shape[1],):
        raise ValueError(f"masses must have shape ({v.shape[1]},), one per vertex, got {np.shape(masses)}")
    total_mass = v.shape[1] if masses is None else float(np.sum(masses))
    return float(np.sqrt(squared_errors(v, reconstructed, masses).sum() / (v.shape[0] * total_mass)))
