"""The support maps of (5.5): strengths Λ from geodesic distances to each component's centre.

The distances are the heat method's (:class:`~qcore.operators.HeatGeodesics`, accurate up to
d_max with ``reach=d_max``, infinite on other connected pieces); a field is solved once per
centre vertex and fit.
"""

from __future__ import annotations

import numpy as np

from .operators import HeatGeodesics

__all__ = ["support_strengths", "DistanceFields"]


def support_strengths(distances: np.ndarray, d_min: float, d_max: float, lam: float) -> np.ndarray:
    """Λ_ij of (5.5) from geodesic distances (K, n): λ · clip((d - d_min) / (d_max - d_min), 0, 1), as a
    C-contiguous (n, K) array, the layout in which the shrink reads it (as thresholds) in every
    ADMM iteration."""
    return np.ascontiguousarray(lam * np.clip((distances.T - d_min) / (d_max - d_min), 0.0, 1.0))


class DistanceFields:
    """Geodesic distance fields from centre vertices (5.5), each solved once per fit.

    Centres rarely move between outer iterations, so a field is kept per centre vertex and
    only new centres are solved, all of them together against the precomputed factorizations.
    """

    def __init__(self, geodesics: HeatGeodesics):
        self._geodesics = geodesics
        self._rows: dict[int, np.ndarray] = {}

    def __call__(self, centres) -> np.ndarray:
        centres = [int(c) for c in np.atleast_1d(centres)]
        missing = [c for c in dict.fromkeys(centres) if c not in self._rows]
        if missing:
            self._rows.update(zip(missing, self._geodesics.distances(np.array(missing))))
        return np.stack([self._rows[c] for c in centres])
