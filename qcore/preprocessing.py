"""Input validation and the preprocessing shared by the estimators (thesis sections 4.2.3, 4.4.1).

A mesh sequence is ``vertices`` of shape (frames, n, 3) and ``faces`` of shape (m, 3).  The
estimators remove each frame's centroid (4.21) -- the plain mean (4.22) or the centre of mass
(4.23) -- and may weight vertices by a lumped mass matrix computed on one chosen frame, the
"mass sample" of section 4.2.3.
"""

from __future__ import annotations

import numbers

import numpy as np

from .mesh_checks import MAX_COORDINATE, check_faces, check_vertices  # noqa: F401  (the estimators' checks)
from .params import InvalidParameterError

CENTERS = ("centroid", "mass", "none")
MASS_SAMPLES = ("first", "median")


def is_energy_fraction(value) -> bool:
    """``value`` is an energy fraction in (0, 1] of (4.6), the other form of ``n_components``."""
    return (isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
            and not isinstance(value, numbers.Integral) and 0.0 < float(value) <= 1.0)


def check_n_components(n_components, max_rank: int):
    """Return ("count", k) or ("energy", fraction) for the estimators' ``n_components``
    (:class:`~qcore.params.InvalidParameterError` naming it otherwise)."""
    if n_components is None:
        return "count", max_rank
    if isinstance(n_components, numbers.Integral) and not isinstance(n_components, bool):
        if not 1 <= n_components <= max_rank:
            raise InvalidParameterError("n_components", f"n_components must be between 1 and {max_rank} (the largest "
                                                        f"possible rank), got {n_components}")
        return "count", int(n_components)
    if is_energy_fraction(n_components):
        return "energy", float(n_components)
    raise InvalidParameterError("n_components", f"n_components must be a count >= 1 or an energy fraction in (0, 1], "
                                                f"got {n_components!r}")


def mass_sample_index(mass, vertices: np.ndarray, faces: np.ndarray) -> int:
    """The frame on which the mass matrix is computed: "first", "median" (median total area) or an index."""
    from .operators import median_area_frame

    if isinstance(mass, str):
        if mass == "first":
            return 0
        if mass == "median":
            return int(median_area_frame(vertices, faces))
        raise ValueError(f"mass must be None, 'first', 'median', a frame index or an (n,) array, got {mass!r}")
    if isinstance(mass, numbers.Integral) and not isinstance(mass, bool):
        f = vertices.shape[0]
        if not -f <= mass < f:
            raise ValueError(f"mass frame index {mass} is outside 0..{f - 1}")
        return int(mass) % f
    raise ValueError(f"mass must be None, 'first', 'median', a frame index or an (n,) array, got {mass!r}")


def vertex_masses(mass, vertices: np.ndarray, faces) -> np.ndarray | None:
    """Lumped vertex masses (the diagonal of M in 4.10) for the estimators' ``mass`` parameter.

    ``None`` means no weighting; an (n,) array is taken as given; otherwise the barycentric mass
    matrix of the chosen sample frame (section 4.2.3).
    """
    if mass is None or mass is False:
        return None
    n = vertices.shape[1]
    if isinstance(mass, np.ndarray) or (isinstance(mass, (list, tuple)) and len(mass) == n):
        m = np.asarray(mass, dtype=float)
        if m.shape != (n,):
            raise ValueError(f"mass array must have shape ({n},), got {m.shape}")
        if not np.isfinite(m).all() or (m <= 0).any():
            raise ValueError("mass array must be finite and positive")
        return m
    if faces is None:
        raise ValueError("mass weighting needs the faces: call fit(vertices, faces)")
    from .operators import vertex_masses as barycentric_masses

    faces = check_faces(faces, n)
    if mass is True:
        mass = "median"
    frame = mass_sample_index(mass, vertices, faces)
    m = barycentric_masses(np.asarray(vertices[frame], dtype=float), faces)
    if (m <= 0).any():
        bad = int(np.flatnonzero(m <= 0)[0])
        raise ValueError(f"vertex {bad} has zero mass in frame {frame} (unreferenced vertex or degenerate triangles)")
    return m


def centroids(vertices: np.ndarray, center: str, masses: np.ndarray | None) -> np.ndarray:
    """Per-frame centroids (frames, d): the mean of (4.22), the centre of mass of (4.23), or zeros."""
    if center not in CENTERS:
        raise ValueError(f"center must be one of {CENTERS}, got {center!r}")
    f, _, d = vertices.shape
    if center == "none":
        return np.zeros((f, d))
    if center == "mass":
        if masses is None:
            raise ValueError("center='mass' needs mass weighting (mass=...)")
        return np.einsum("v,fvd->fd", masses, vertices, dtype=float) / masses.sum()
    return vertices.mean(axis=1, dtype=float)


#: the bytes of one float64 block of centred frames over vertices (:func:`vertex_blocks`)
BLOCK_BYTES = 32 * 2**20


def vertex_blocks(n_vertices: int, n_frames: int, width: int = 3, budget_bytes: int = BLOCK_BYTES):
    """Slices over vertices so that one float64 block (frames, b, width) stays within the budget."""
    b = max(256, budget_bytes // max(1, n_frames * width * 8))
    return [slice(s, min(s + b, n_vertices)) for s in range(0, n_vertices, b)]
