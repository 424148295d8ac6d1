"""A plain NumPy/SciPy re-implementation of the SPLOCS reference algorithm, for benchmarks only.

This is **not** the authors' file.  It is written from the published description --
T. Neumann, K. Varanasi, S. Wenger, M. Wacker, M. Magnor, C. Theobalt, "Sparse Localized
Deformation Components", ACM TOG 32(6) (SIGGRAPH Asia 2013), and chapter 5 of the thesis in
``shared/seed`` -- with the conventions issue 25 lists for the authors' public Python code, so
that ``benchmarks/bench_splocs.py --reference`` has something to run side by side with qshape
when that code is not at hand.  It imports nothing from ``qcore``.

The algorithm, in the reference's convention (its λ = 2, ρ = 10 are qshape's λ = 4, ρ = 20):

* preprocessing: the caller's frames are scaled into the [-0.5, 0.5] box (see
  :func:`normalize`), the rest shape is the first frame, X = frames - rest divided by the
  standard deviation of all its entries;
* geodesic distances on the rest shape by the heat method (Crane et al. 2013) with
  t = 10 h², h the mean edge length, Neumann boundary condition only;
* support map of a component around vertex j: s_i = clip((d_ij - d_min) / (d_max - d_min), 0, 1),
  the strengths Λ_k = λ s (thesis eq. 5.5);
* greedy initialization, K times: the vertex j of largest residual energy Σ_t ||r_tj||²; its
  weights from the first singular pair of the residual's f x 3 block at j (σ v), of the two signs
  the one whose projection onto {w >= 0, max w = 1} is longer, projected; the component
  c = (Σ_t w_t r_t) (1 - s) / ||w||², restricted by the support map around j; the residual
  loses w c;
* outer iterations, ``n_iter`` times:
    1. weights by one block-coordinate sweep over the components: for component k (skipped,
       with its weights set to 0, when ||c_k||² <= 1e-8) the closed-form least-squares column
       of the residual with c_k added back, projected onto w >= 0 and divided by its maximum
       (so that max w = 1), then the residual updated;
    2. support maps from each component's vertex of largest displacement, Λ = λ s;
    3. components by ``n_admm_iter`` ADMM iterations on ½||X - W C||² + Σ_k,i Λ_ki ||c_ki||:
       Z = C (the last components), C = (WᵀW + ρI)⁻¹ (Wᵀ X + ρ (Z - U)),
       Z = prox_{Λ/ρ}(C + U) (the l1/l2 group shrink per vertex), U = U + C - Z; the scaled dual
       U starts at 0 before the first outer iteration and is kept across outer iterations;
       the components are Z after the last iteration;
    4. the residual X - W C and the objective as the reference prints it,
       ||X - W C||² + Σ Λ ||c|| (no ½ on the data term);
* the result: the last components and the last block-coordinate weights (no final least
  squares), scaled back to the input units.

Choices made here where the description leaves room (or where the authors' code is not
followed line by line):

* the box: the frames are centred on the rest shape's box and divided by the largest extent of
  any one frame (every frame centred on itself fits in [-0.5, 0.5], thesis section 5.6, as
  qshape does); how the authors' external preprocessing scaled a sequence is not known here.
  The normalized displacements do not depend on the scale, only the geodesic distances do;
* the cotangent Laplacian is the usual one (½ Σ cot of the opposite angles per edge), the mass
  matrix lumped (a third of each incident triangle's area); the heat step solves
  (M + t L) u = δ_j, the Poisson step L φ = -div X with L + 1e-10 I (L is singular: the constant
  drops out in φ - min φ); both matrices are factorized once (SuperLU);
* the per-triangle quantities of the gradient and the divergence (cotangents, edge vectors,
  areas) are computed once, not per distance field, and each outer iteration solves the K
  distance fields in one call (all right-hand sides together); the algorithm and its arithmetic
  per field are unchanged, but this makes this implementation faster, not slower, than a
  field-by-field one, which only makes a "faster than the reference" comparison harder;
* the weights' least-squares step divides by ||c_k||² (the closed form of a rank-one column fit);
  a component whose projected weights are all zero keeps its zero weights.
"""

from __future__ import annotations

import time

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as sla

__all__ = ["HeatGeodesicsReference", "normalize", "splocs_reference", "support_map"]


def normalize(vertices: np.ndarray):
    """Frames (f, n, 3) -> (X, rest_box, box, sigma): the rest shape (first frame) scaled into the
    [-0.5, 0.5] box, and X = (frames - rest) * box / sigma, sigma the standard deviation of
    (frames - rest) * box over all entries."""
    v = np.asarray(vertices, dtype=float)
    rest = v[0]
    extent = float((v.max(axis=1) - v.min(axis=1)).max())
    box = 1.0 / extent
    centre = (rest.min(axis=0) + rest.max(axis=0)) / 2
    disp = (v - rest[None]) * box
    sigma = float(disp.std())
    return disp / sigma, (rest - centre) * box, box, sigma


class HeatGeodesicsReference:
    """Geodesic distances by the heat method with t = m h² (m = 10), Neumann boundary only."""

    def __init__(self, verts: np.ndarray, tris: np.ndarray, m: float = 10.0):
        verts = np.asarray(verts, dtype=float)
        tris = np.asarray(tris, dtype=np.int64)
        n = verts.shape[0]
        self.n = n
        self.tris = tris
        p0, p1, p2 = (verts[tris[:, i]] for i in range(3))
        e01, e12, e20 = p1 - p0, p2 - p1, p0 - p2
        cross = np.cross(e01, -e20)
        double_area = np.linalg.norm(cross, axis=1)
        self.area = 0.5 * double_area
        self.unit_normal = cross / double_area[:, None]
        # the edge opposite each corner, and the cotangent of each corner's angle
        opposite = (e12, e20, e01)  # opposite corner 0, 1, 2
        cots = []
        for a, b in ((p1 - p0, p2 - p0), (p2 - p1, p0 - p1), (p0 - p2, p1 - p2)):
            cots.append((a * b).sum(axis=1) / np.linalg.norm(np.cross(a, b), axis=1))
        self.cot = np.stack(cots, axis=1)  # (m, 3): the cotangent at corner i
        self.opposite = opposite
        self.verts = verts
        h = np.mean([np.linalg.norm(e, axis=1).mean() for e in (e01, e12, e20)])
        self.t = m * h**2
        # cotangent Laplacian (positive semi-definite) and lumped mass matrix
        rows, cols, vals = [], [], []
        for c, (i, j) in enumerate(((1, 2), (2, 0), (0, 1))):  # edge (i, j) opposite corner c
            w = 0.5 * self.cot[:, c]
            rows += [tris[:, i], tris[:, j]]
            cols += [tris[:, j], tris[:, i]]
            vals += [-w, -w]
        W = sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
        L = W - sp.diags(np.asarray(W.sum(axis=1)).ravel())
        mass = np.bincount(tris.ravel(), np.repeat(self.area / 3.0, 3), minlength=n)
        # the divergence's per-corner vectors ½ (cot θ1 e1 + cot θ2 e2), e1, e2 the corner's two edges
        # and θ1, θ2 the angles opposite them, and the scatter of each corner's value to its vertex
        self._div_vectors, self._scatter = [], []
        m_tris = tris.shape[0]
        for i1, i2, i3 in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
            p1, p2, p3 = (verts[tris[:, j]] for j in (i1, i2, i3))
            self._div_vectors.append(0.5 * (self.cot[:, i3, None] * (p2 - p1) + self.cot[:, i2, None] * (p3 - p1)))
            self._scatter.append(sp.csr_matrix((np.ones(m_tris), (tris[:, i1], np.arange(m_tris))), shape=(n, m_tris)))
        self.L = L.tocsc()
        self.mass = mass
        self._heat = sla.splu((sp.diags(mass) + self.t * L).tocsc())
        self._poisson = sla.splu((L + 1e-10 * sp.identity(n)).tocsc())

    def __call__(self, sources) -> np.ndarray:
        """Distances (len(sources), n) from each source vertex, each field solved on its own
        right-hand side (all solved in one call)."""
        sources = np.atleast_1d(np.asarray(sources, dtype=np.int64))
        k = len(sources)
        delta = np.zeros((self.n, k))
        delta[sources, np.arange(k)] = 1.0
        u = self._heat.solve(delta)  # (n, k)
        tris = self.tris
        # gradient of u per triangle: 1/(2A) Σ_i u_i (N x e_i), e_i the edge opposite corner i
        grad = np.zeros((tris.shape[0], 3, k))
        for i in range(3):
            ne = np.cross(self.unit_normal, self.opposite[i])  # (m, 3)
            grad += ne[:, :, None] * u[tris[:, i]][:, None, :]
        grad /= (2.0 * self.area)[:, None, None]
        length = np.linalg.norm(grad, axis=1, keepdims=True)
        length[length == 0] = 1.0
        X = -grad / length  # (m, 3, k)
        # integrated divergence at each vertex: ½ Σ cot θ1 (e1 · X) + cot θ2 (e2 · X)
        div = np.zeros((self.n, k))
        for corner, q in zip(self._scatter, self._div_vectors):
            div += corner @ np.einsum("md,mdk->mk", q, X)
        phi = self._poisson.solve(-div)
        phi -= phi.min(axis=0, keepdims=True)
        return np.ascontiguousarray(phi.T)


def support_map(distances: np.ndarray, d_min: float, d_max: float) -> np.ndarray:
    """s = clip((d - d_min) / (d_max - d_min), 0, 1): 0 near the centre, 1 beyond d_max (5.5)."""
    return (np.clip(distances, d_min, d_max) - d_min) / (d_max - d_min)


def _project_weight(w: np.ndarray) -> np.ndarray:
    w = np.maximum(w, 0.0)
    peak = w.max()
    return w / peak if peak > 0 else w


def _prox_l1l2(Lambda: np.ndarray, x: np.ndarray, beta: float) -> np.ndarray:
    norms = np.sqrt((x**2).sum(axis=-1))
    with np.errstate(divide="ignore", invalid="ignore"):
        shrink = np.maximum(0.0, 1.0 - beta * Lambda / norms)
    shrink[norms == 0] = 0.0
    return x * shrink[..., None]


def splocs_reference(vertices, faces, K=50, sparsity=2.0, d_min=0.1, d_max=0.7, rho=10.0, n_iter=10,
                     n_admm_iter=10, verbose=False) -> dict:
    """Run the reference algorithm; return a dict with ``components`` (K, n, 3) and ``weights``
    (f, K) in normalized units, the normalization (``box``, ``sigma``, ``rest``), the geodesics
    object, the last ``Lambda`` (K, n), the printed objective of each outer iteration
    (``history``) and the ``seconds`` of the whole run."""
    t0 = time.perf_counter()
    X, rest_box, box, sigma = normalize(vertices)
    F, N, _ = X.shape
    geodesics = HeatGeodesicsReference(rest_box, faces)

    R = X.copy()
    C = np.zeros((K, N, 3))
    W = np.zeros((F, K))
    energy = (R**2).sum(axis=(0, 2))
    for k in range(K):
        idx = int(np.argmax(energy))
        u, sv, _ = la.svd(R[:, idx, :], full_matrices=False)  # the (F, 3) block of the vertex
        wk = sv[0] * u[:, 0]  # the weights over the frames of its first singular pair
        pos, neg = _project_weight(wk), _project_weight(-wk)
        wk = pos if np.linalg.norm(pos) > np.linalg.norm(neg) else neg
        s = 1.0 - support_map(geodesics([idx])[0], d_min, d_max)
        ww = float(wk @ wk)
        ck = np.tensordot(wk, R, (0, 0)) * s[:, None] / ww if ww > 0 else np.zeros((N, 3))
        C[k], W[:, k] = ck, wk
        R -= wk[:, None, None] * ck[None]
        energy = (R**2).sum(axis=(0, 2))

    Lambda = np.empty((K, N))
    U = np.zeros((K, N, 3))  # the scaled dual, kept across outer iterations
    history = []
    Xflat = X.reshape(F, -1)
    for it in range(n_iter):
        Rflat = R.reshape(F, -1)
        for k in range(K):
            ck = C[k].ravel()
            cc = float(ck @ ck)
            if cc <= 1e-8:
                Rflat += np.outer(W[:, k], ck)
                W[:, k] = 0.0
                continue
            Rflat += np.outer(W[:, k], ck)
            W[:, k] = _project_weight(Rflat @ ck / cc)
            Rflat -= np.outer(W[:, k], ck)
        centres = (C**2).sum(axis=2).argmax(axis=1)
        Lambda = sparsity * support_map(geodesics(centres), d_min, d_max)
        Z = C.copy()
        G = W.T @ W
        c = W.T @ Xflat
        factor = la.cho_factor(G + rho * np.eye(K))
        for _ in range(n_admm_iter):
            C = la.cho_solve(factor, c + rho * (Z - U).reshape(K, -1)).reshape(K, N, 3)
            Z = _prox_l1l2(Lambda, C + U, 1.0 / rho)
            U = U + C - Z
        C = Z
        R = X - np.tensordot(W, C, (1, 0))
        data = float((R**2).sum())
        norms = float((Lambda * np.sqrt((C**2).sum(axis=2))).sum())
        history.append({"data": data, "sparsity": norms, "total": data + norms})
        if verbose:
            print(f"iteration {it:03d}, E={data + norms:f}")
    return {"components": C, "weights": W, "box": box, "sigma": sigma, "rest": np.asarray(vertices[0], float),
            "geodesics": geodesics, "Lambda": Lambda, "history": history, "seconds": time.perf_counter() - t0}
