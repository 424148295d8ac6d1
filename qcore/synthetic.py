"""Small synthetic mesh sequences with known structure, for tests and benchmarks.

Every generator returns ``(vertices, faces)`` with ``vertices`` of shape ``(frames, n, 3)``
(float64) and ``faces`` of shape ``(m, 3)`` (int64, consistently oriented), shared by all frames.
Random generators take ``seed`` (an int, ``None`` or a ``numpy.random.Generator``) and are
deterministic for a given int seed.

* :func:`grid` and :func:`tube` - static meshes (one frame): a flat triangulated rectangle and an
  open or capped cylinder along x.
* :func:`articulated_tube` - a finger/arm: a capped tube bent at a few joints with smooth
  linear-blend-skinning weights and random per-frame joint angles.
  :func:`articulated_tube_with_n_vertices` gives exactly ``n`` vertices (e.g. 8431).
* :func:`rigid_copies` - uniformly random rotations plus translations of one frame (section 6.3).
* :func:`two_sided_strip` - a strip along x in [-1, 1] whose halves x < 0 and x > 0 deform
  independently, for the irregular-triangulation experiment of section 6.4 (refine one side with
  :func:`qcore.operators.refine_half`).
* :func:`planted_deformations` - a grid with planted smooth bumps of disjoint support, each with its
  own random weight per frame, plus the ground-truth support masks (for the sparse methods).
"""

from __future__ import annotations

import math

import numpy as np

from .quaternion import QArray
from .rigid import rotation_matrices

__all__ = [
    "grid",
    "tube",
    "articulated_tube",
    "articulated_tube_with_n_vertices",
    "rigid_copies",
    "two_sided_strip",
    "planted_deformations",
    "random_rotations",
]


def _rng(seed) -> np.random.Generator:
    return seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)


def _positive_int(value, name: str, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


# ----------------------------------------------------------------------------------------------
# static meshes
# ----------------------------------------------------------------------------------------------


def _grid_mesh(nx, ny, x_range, y_range, alternate):
    x = np.linspace(*x_range, nx + 1)
    y = np.linspace(*y_range, ny + 1)
    X, Y = np.meshgrid(x, y, indexing="ij")
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], axis=1)
    idx = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    if alternate:  # diagonals alternate in a checkerboard: no preferred direction
        flip = ((np.arange(nx)[:, None] + np.arange(ny)[None, :]) % 2 == 1).ravel()[:, None]
    else:
        flip = np.zeros((nx * ny, 1), dtype=bool)
    t1 = np.where(flip, np.stack([a, b, d], 1), np.stack([a, b, c], 1))
    t2 = np.where(flip, np.stack([b, c, d], 1), np.stack([a, c, d], 1))
    return V, np.concatenate([t1, t2]).astype(np.int64)


def grid(nx: int = 20, ny: int = 20, x_range=(-1.0, 1.0), y_range=(-1.0, 1.0), alternate: bool = True):
    """Flat triangulated rectangle in the plane z = 0: ``(nx + 1) * (ny + 1)`` vertices.

    Vertex ``(i, j)`` (i along x) has index ``i * (ny + 1) + j``; each cell is cut into two
    counter-clockwise triangles (normals +z), with checkerboard-alternating diagonals if
    ``alternate``.  Returns ``(vertices (1, n, 3), faces (2 nx ny, 3))``.
    """
    nx, ny = _positive_int(nx, "nx"), _positive_int(ny, "ny")
    V, F = _grid_mesh(nx, ny, tuple(map(float, x_range)), tuple(map(float, y_range)), alternate)
    return V[None], F


def _zipper(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Triangulate the band between two rings (same winding, both starting at angle 0).

    Ring B is the one further along +x; triangles are oriented like the tube's quads (outward).
    """
    a, b = len(A), len(B)
    steps = np.concatenate([(np.arange(a) + 1) / a, (np.arange(b) + 1) / b])
    kind = np.concatenate([np.zeros(a, int), np.ones(b, int)])
    order = np.lexsort((kind, steps))
    kind = kind[order]
    i = np.cumsum(kind == 0) - (kind == 0)
    j = np.cumsum(kind == 1) - (kind == 1)
    tri_a = np.stack([A[i % a], A[(i + 1) % a], B[j % b]], 1)
    tri_b = np.stack([A[i % a], B[(j + 1) % b], B[j % b]], 1)
    return np.where((kind == 0)[:, None], tri_a, tri_b)


def _tube_mesh(n_around, n_along, radius, length, caps, cap_ring=0):
    """Rings along x in [-length/2, length/2]; optional poles (and a partial ring at the +x cap)."""
    theta = 2 * np.pi * np.arange(n_around) / n_around
    x = np.linspace(-length / 2, length / 2, n_along)
    V = np.stack(
        [np.repeat(x, n_around), np.tile(radius * np.cos(theta), n_along), np.tile(radius * np.sin(theta), n_along)],
        axis=1,
    )
    ring = np.arange(n_along * n_around).reshape(n_along, n_around)
    a = ring[:-1].ravel()
    b = np.roll(ring, -1, axis=1)[:-1].ravel()
    c = ring[1:].ravel()
    d = np.roll(ring, -1, axis=1)[1:].ravel()
    faces = [np.stack([a, b, c], 1), np.stack([b, d, c], 1)]
    if caps:
        verts = [V]
        nv = len(V)
        last = ring[-1]
        if cap_ring:
            phi = 2 * np.pi * np.arange(cap_ring) / cap_ring
            s = math.sqrt(0.5)
            verts.append(
                np.stack([np.full(cap_ring, length / 2 + s * radius), s * radius * np.cos(phi), s * radius * np.sin(phi)], 1)
            )
            extra = nv + np.arange(cap_ring)
            faces.append(_zipper(last, extra))
            last, nv = extra, nv + cap_ring
        verts.append(np.array([[-length / 2 - radius, 0.0, 0.0], [length / 2 + radius, 0.0, 0.0]]))
        p0, p1 = nv, nv + 1
        r0 = ring[0]
        faces.append(np.stack([np.full(n_around, p0), np.roll(r0, -1), r0], 1))
        faces.append(np.stack([last, np.roll(last, -1), np.full(len(last), p1)], 1))
        V = np.concatenate(verts)
    return V, np.concatenate(faces).astype(np.int64)


def tube(n_around: int = 16, n_along: int = 20, radius: float = 0.5, length: float = 4.0, caps: bool = False):
    """Cylinder along the x axis, ``x`` in ``[-length/2, length/2]``, outward-oriented faces.

    ``n_along`` rings of ``n_around`` vertices (ring ``i`` vertex ``j`` has index
    ``i * n_around + j``).  ``caps=False``: an open tube (two boundary loops).  ``caps=True``: a
    closed genus-0 surface, each end closed by a fan to a pole one radius beyond the end ring
    (vertices ``n_around * n_along`` and ``+1``).  Returns ``(vertices (1, n, 3), faces)``.
    """
    n_around = _positive_int(n_around, "n_around", 3)
    n_along = _positive_int(n_along, "n_along", 2)
    if not (radius > 0 and length > 0):
        raise ValueError(f"radius and length must be positive, got radius={radius}, length={length}")
    V, F = _tube_mesh(n_around, n_along, float(radius), float(length), bool(caps))
    return V[None], F


# ----------------------------------------------------------------------------------------------
# rotations
# ----------------------------------------------------------------------------------------------


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices of unit quaternions given as a (..., 4) array (w, x, y, z)."""
    return rotation_matrices(QArray.from_array(q))


def random_rotations(count: int, seed=None) -> np.ndarray:
    """``count`` uniformly distributed (Haar) rotation matrices, ``(count, 3, 3)``.

    Normalized 4-D Gaussians are uniform on the unit quaternions, hence on SO(3).
    """
    q = _rng(seed).standard_normal((int(count), 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return _quat_to_matrix(q)


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about fixed unit ``axis`` (3,) by ``angle`` (...,) -> (..., 3, 3)."""
    h = 0.5 * np.asarray(angle)[..., None]
    q = np.concatenate([np.cos(h), np.sin(h) * axis], axis=-1)
    return _quat_to_matrix(q)


# ----------------------------------------------------------------------------------------------
# articulated tube
# ----------------------------------------------------------------------------------------------


def _articulate(V0, frames, joints, length, max_angle, blend, rng):
    """Linear blend skinning of a chain of ``joints + 1`` bones along x, random angles per frame."""
    x = V0[:, 0]
    jx = -length / 2 + length * np.arange(1, joints + 1) / (joints + 1)
    half = blend * length / (joints + 1)
    # partition of unity from smooth steps: w_0 = 1 - s_1, w_k = s_k - s_{k+1}, w_J = s_J, with
    # s_k the C2 "smootherstep" from 0 to 1 over [x_k - half, x_k + half] (exactly 0/1 outside)
    t = np.clip((x[:, None] - jx[None, :]) / (2 * half) + 0.5, 0.0, 1.0)
    s = t**3 * (t * (6 * t - 15) + 10)  # (n, J), non-increasing in k
    cum = np.concatenate([np.ones((len(x), 1)), s, np.zeros((len(x), 1))], axis=1)
    W = cum[:, :-1] - cum[:, 1:]  # (n, J + 1)

    # per frame and joint: bend about z then about y (two degrees of freedom)
    ang = rng.uniform(-max_angle, max_angle, size=(frames, joints, 2))
    Rloc = _axis_angle(np.array([0.0, 0.0, 1.0]), ang[..., 0]) @ _axis_angle(np.array([0.0, 1.0, 0.0]), ang[..., 1])
    P = np.stack([jx, np.zeros(joints), np.zeros(joints)], axis=1)  # joint rest positions (J, 3)

    R = np.empty((frames, joints + 1, 3, 3))
    T = np.empty((frames, joints + 1, 3))
    R[:, 0], T[:, 0] = np.eye(3), 0.0
    for k in range(1, joints + 1):  # world_k = world_{k-1} o (rotate about joint k)
        Rk = Rloc[:, k - 1]
        tk = P[k - 1] - Rk @ P[k - 1]
        R[:, k] = R[:, k - 1] @ Rk
        T[:, k] = np.einsum("fab,fb->fa", R[:, k - 1], tk) + T[:, k - 1]
    posed = np.einsum("fkab,nb->fkna", R, V0) + T[:, :, None, :]  # (frames, J+1, n, 3)
    return np.einsum("nk,fkna->fna", W, posed)


def articulated_tube(
    frames: int,
    n_around: int = 16,
    n_along: int = 40,
    joints: int = 2,
    radius: float = 0.3,
    length: float = 4.0,
    max_angle: float | None = None,
    blend: float = 0.4,
    seed=None,
    *,
    _cap_ring: int = 0,
):
    """A capped tube along x bent at ``joints`` evenly spaced joints: a finger or an arm.

    ``joints + 1`` bones form a chain rooted at the -x end; every frame draws, per joint, two
    bend angles (about z, then y) uniformly in ``[-max_angle, max_angle]``.  Vertices follow
    linear blend skinning with smooth weights (a partition of unity of C2 smooth steps over
    ``blend * length / (joints + 1)`` either side of each joint, ``0 < blend <= 0.5``), so the
    skin bends smoothly at each joint and is exactly rigid away from the joints.
    ``max_angle=None`` picks ``min(pi/3, 2 asin(z / (7.5 radius)) / sqrt(2))`` with ``z = 2 blend
    length / (joints + 1)`` the blend zone's length.  Blending two bones turned by ``theta``
    against each other moves the skin along the axis by up to ``w' 2 sin(theta/2) radius`` per
    unit length (``w' <= 1.875 / z`` for the smooth step); this bound keeps that roughly below one
    half, so the inside of a joint is compressed (triangle areas shrink to about a third at worst
    for 1 to 6 joints) without folding over.
    ``n = n_around * n_along + 2`` vertices.  Returns ``(vertices (frames, n, 3), faces)``.
    """
    frames = _positive_int(frames, "frames")
    n_around = _positive_int(n_around, "n_around", 3)
    n_along = _positive_int(n_along, "n_along", 2)
    joints = _positive_int(joints, "joints", 0)
    if not (radius > 0 and length > 0):
        raise ValueError(f"radius and length must be positive, got radius={radius}, length={length}")
    if not 0 < blend <= 0.5:
        raise ValueError(f"blend must be in (0, 0.5] so that the joints' blend zones do not overlap, got {blend}")
    if max_angle is None:
        zone = 2 * blend * length / (joints + 1)
        max_angle = min(math.pi / 3, 2 * math.asin(min(1.0, zone / (7.5 * radius))) / math.sqrt(2))
    V0, F = _tube_mesh(n_around, n_along, float(radius), float(length), True, _cap_ring)
    if joints == 0:
        return np.repeat(V0[None], frames, axis=0), F
    return _articulate(V0, frames, joints, float(length), float(max_angle), float(blend), _rng(seed)), F


def articulated_tube_with_n_vertices(n: int, frames: int, seed=None, **kwargs):
    """:func:`articulated_tube` with exactly ``n`` vertices (``n >= 10``), e.g. n = 8431, f = 650.

    Picks ``n_around`` so that the quads are roughly square for the tube's radius and length,
    ``n_along = (n - 2) // n_around`` rings, and puts the remaining ``r = n - 2 - n_around *
    n_along`` vertices on an extra partial ring in the +x cap (if ``r`` is 1 or 2, one full ring
    moves into it: ``n_along`` drops by one and ``r`` grows by ``n_around``).
    ``kwargs`` go to :func:`articulated_tube` (``joints``, ``radius``, ``length``, ...).
    """
    n = _positive_int(n, "n", 10)
    radius = float(kwargs.get("radius", 0.3))
    length = float(kwargs.get("length", 4.0))
    for key in ("n_around", "n_along"):
        if key in kwargs:
            raise ValueError(f"{key} is chosen from n; do not pass it")
    target = max(3, round(math.sqrt(n * 2 * math.pi * radius / length)))
    for a in sorted(range(3, n), key=lambda a: (abs(a - target), a)):
        b, r = divmod(n - 2, a)
        if r in (1, 2):  # a partial ring needs >= 3 vertices: take one full ring into it
            b, r = b - 1, r + a
        if b >= 2:
            return articulated_tube(frames, n_around=a, n_along=b, seed=seed, _cap_ring=r, **kwargs)
    raise ValueError(f"cannot build a tube with exactly {n} vertices")  # pragma: no cover


# ----------------------------------------------------------------------------------------------
# rigid copies
# ----------------------------------------------------------------------------------------------


def rigid_copies(vertices0, faces, copies: int, seed=None, translation_scale: float = 1.0):
    """``copies`` uniformly randomly rotated and translated copies of one frame.

    ``vertices0`` is ``(n, 3)`` or ``(1, n, 3)``.  Each copy is ``R_k (v - c) + c + t_k`` with
    ``c`` the centroid of ``vertices0``, ``R_k`` Haar-uniform and ``t_k ~ N(0, s^2 I)`` with ``s =
    translation_scale`` times the bounding-box diagonal.  Returns ``(vertices (copies, n, 3),
    faces)``; pairwise vertex distances are preserved in every copy.
    """
    V = np.asarray(vertices0, dtype=np.float64)
    if V.ndim == 3 and V.shape[0] == 1:
        V = V[0]
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"vertices0 must have shape (n, 3) or (1, n, 3), got {np.shape(vertices0)}")
    F = np.asarray(faces)
    if F.ndim != 2 or F.shape[1] != 3 or F.size == 0 or F.min() < 0 or F.max() >= len(V):
        raise ValueError(f"faces must be a non-empty (m, 3) array indexing the {len(V)} vertices")
    copies = _positive_int(copies, "copies")
    rng = _rng(seed)
    R = random_rotations(copies, rng)
    c = V.mean(axis=0)
    scale = translation_scale * np.linalg.norm(V.max(axis=0) - V.min(axis=0))
    t = rng.standard_normal((copies, 3)) * scale
    out = np.einsum("kab,nb->kna", R, V - c) + (c + t)[:, None, :]
    return out, F.astype(np.int64)


# ----------------------------------------------------------------------------------------------
# two-sided strip (section 6.4)
# ----------------------------------------------------------------------------------------------


def two_sided_strip(
    frames: int,
    nx: int = 40,
    ny: int = 6,
    width: float = 0.3,
    bend: float = 0.6,
    twist: float = 1.0,
    seed=None,
):
    """A strip along x in [-1, 1] whose left (x < 0) and right (x > 0) halves move independently.

    Mirrors the jumping-jacks experiment of section 6.4 (two sides with comparable, independent
    motion; refine one side with ``refine_half``).  The rest strip is :func:`grid` on
    ``[-1, 1] x [-width/2, width/2]`` with ``nx`` (even) cells along x, so x = 0 is a grid line.
    For each frame and side independently, with ``u = |x|`` on that side (0 on the other):
    twist about the x axis by ``tau * u``, then bend ``z += beta * u^2`` and ``y += gamma * u^2``,
    with ``tau ~ N(0, twist^2)``, ``beta, gamma ~ N(0, bend^2)``.  The motion is C1 across x = 0.
    Returns ``(vertices (frames, n, 3), faces)``.
    """
    frames = _positive_int(frames, "frames")
    nx, ny = _positive_int(nx, "nx", 2), _positive_int(ny, "ny")
    if nx % 2:
        raise ValueError(f"nx must be even so that x = 0 is a grid line, got {nx}")
    V0, F = _grid_mesh(nx, ny, (-1.0, 1.0), (-width / 2, width / 2), True)
    rng = _rng(seed)
    tau = rng.standard_normal((frames, 2)) * twist  # column 0: left side, 1: right side
    beta = rng.standard_normal((frames, 2)) * bend
    gamma = rng.standard_normal((frames, 2)) * bend
    x, y, z = V0.T
    side = (x > 0).astype(int)
    u = np.abs(x)
    tu = tau[:, side] * u  # (frames, n)
    Y = y * np.cos(tu) - z * np.sin(tu) + gamma[:, side] * u**2
    Z = y * np.sin(tu) + z * np.cos(tu) + beta[:, side] * u**2
    X = np.broadcast_to(x, Y.shape)
    return np.stack([X, Y, Z], axis=-1), F


# ----------------------------------------------------------------------------------------------
# planted localized deformations (sparse methods)
# ----------------------------------------------------------------------------------------------


def planted_deformations(
    frames: int,
    regions: int = 3,
    nx: int = 24,
    ny: int = 24,
    support_radius: float = 0.35,
    amplitude: float = 0.2,
    direction: str = "normal",
    seed=None,
    return_weights: bool = False,
):
    """A flat grid on [-1, 1]^2 with ``regions`` planted bumps of pairwise disjoint support.

    Bump ``r`` has centre ``c_r`` (random, at least ``2 * support_radius`` from the others and
    ``support_radius`` from the border), profile ``phi_r(v) = (1 - |v - c_r|^2 / R^2)^2`` for
    ``|v - c_r| < R`` (C1, compact) and 0 elsewhere, and a direction ``d_r`` (``"normal"``: +z;
    ``"random"``: a random unit vector).  Frame 0 is the rest grid; frame ``k > 0`` is
    ``rest + amplitude * sum_r w[k, r] phi_r d_r`` with ``w[k, r] ~ U(-1, 1)``.

    Returns ``(vertices (frames, n, 3), faces, masks)`` with ``masks`` ``(regions, n)`` bool, the
    ground-truth supports ``phi_r > 0``; with ``return_weights`` also ``weights (frames, regions)``.
    """
    frames = _positive_int(frames, "frames")
    regions = _positive_int(regions, "regions")
    if direction not in ("normal", "random"):
        raise ValueError(f"direction must be 'normal' or 'random', got {direction!r}")
    R = float(support_radius)
    if not 0 < R < 1:
        raise ValueError(f"support_radius must be in (0, 1), got {support_radius}")
    rng = _rng(seed)
    V0, F = _grid_mesh(_positive_int(nx, "nx"), _positive_int(ny, "ny"), (-1.0, 1.0), (-1.0, 1.0), True)

    centers = np.zeros((0, 2))
    for _ in range(10000):
        if len(centers) == regions:
            break
        c = rng.uniform(-1 + R, 1 - R, size=2)
        if np.all(np.linalg.norm(centers - c, axis=1) >= 2 * R):
            centers = np.vstack([centers, c])
    else:
        raise ValueError(f"cannot place {regions} disjoint bumps of radius {R} in [-1, 1]^2")

    d2 = ((V0[None, :, :2] - centers[:, None, :]) ** 2).sum(-1) / R**2  # (regions, n)
    phi = np.where(d2 < 1, (1 - d2) ** 2, 0.0)
    if direction == "normal":
        dirs = np.tile([0.0, 0.0, 1.0], (regions, 1))
    else:
        dirs = rng.standard_normal((regions, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    w = rng.uniform(-1, 1, size=(frames, regions))
    w[0] = 0.0
    vertices = V0[None] + amplitude * np.einsum("fr,rn,rc->fnc", w, phi, dirs)
    masks = phi > 0
    return (vertices, F, masks, w) if return_weights else (vertices, F, masks)
