"""Error and variance measures of the evaluation chapters (thesis 6.1, Figures 6.3 and 6.4)."""

from __future__ import annotations

import numpy as np

__all__ = ["e_rms", "squared_errors", "explained_variance", "cumulative_explained_variance"]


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


def explained_variance(eigenvalues, total=None) -> np.ndarray:
    """Fraction of the variance per component, λ_i / Σ λ (the summand of 4.6)."""
    lam = np.clip(np.asarray(eigenvalues, dtype=float), 0.0, None)
    total = lam.sum() if total is None else float(total)
    return lam / total if total > 0 else np.zeros_like(lam)


def cumulative_explained_variance(eigenvalues, total=None) -> np.ndarray:
    """The approximation goal (4.6) for d = 1, 2, ...: Σ_{i<=d} λ_i / Σ λ."""
    return np.cumsum(explained_variance(eigenvalues, total))
