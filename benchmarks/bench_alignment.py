"""Held-out PCA and QPCA at equal memory, with and without ``align="rigid"``, on a moving sequence.

horse-gallop gallops in place, so the benchmark adds a global motion the way a capture of a
crossing has one: every frame is turned by its own random rotation (``--degrees``: the largest
angle about a random axis) and moved along a path (``--travel`` times the horse's size in all).
It prints k-fold held-out E_RMS (6.1) of PCA and QPCA at equal memory (a PCA component costs 3n
floats, a QPCA one 4n: 4 PCA components against 3 QPCA ones), for the original sequence, the
moving one with ``align="none"`` and the moving one with ``align="rigid"``, and the QPCA/PCA ratio
of each (below 1: QPCA reconstructs better at the same memory).

    .venv/bin/python benchmarks/bench_alignment.py [--datasets DIR] [--folds 5] [--degrees 90] [--travel 4]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from qcore.evaluation import error_curves
from qcore.methods import make_estimator
from qcore.rigid import move

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))


def moving(vertices, degrees: float, travel: float, seed: int = 0):
    """The frames turned by random rotations of at most ``degrees`` and moved along a straight path
    of ``travel`` times the first frame's bounding-box diagonal (plus a little jitter)."""
    f = len(vertices)
    rng = np.random.default_rng(seed)
    axes = rng.standard_normal((f, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.radians(degrees) * rng.uniform(-1, 1, f)
    R = Rotation.from_rotvec(axes * angles[:, None]).as_matrix()
    size = float(np.linalg.norm(np.ptp(vertices[0], axis=0)))
    c = vertices.mean(axis=1)
    t = np.linspace(0, travel * size, f)[:, None] * np.array([1.0, 0.0, 0.0]) + 0.05 * size * rng.standard_normal((f, 3))
    return move(vertices - c[:, None], R, c + t)


def held_out(method, vertices, faces, k, folds, align):
    curves = error_curves(make_estimator(method, k, {"align": align}), vertices, faces, folds=folds, seed=0)
    return np.asarray(curves["test_erms"])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--datasets", type=Path, default=DATASETS)
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--degrees", type=float, default=90.0)
    parser.add_argument("--travel", type=float, default=4.0)
    parser.add_argument("--units", type=int, nargs="+", default=[1, 2, 4, 6],
                        help="memory in units of 12n floats: 4u PCA or 3u QPCA components")
    args = parser.parse_args()
    data = np.load(args.datasets / "horse-gallop.npz")
    V, F = data["vertices"].astype(float), data["faces"]
    Vm = moving(V, args.degrees, args.travel)
    f, n = V.shape[:2]
    kmax_pca, kmax_qpca = 4 * max(args.units), 3 * max(args.units)
    print(f"horse-gallop: {f} frames, {n} vertices; motion: rotations up to {args.degrees:g} degrees, "
          f"travel {args.travel:g} x size; {args.folds}-fold held-out E_RMS")
    print(f"{'memory (floats)':>16} {'sequence':<18} {'PCA':>10} {'QPCA':>10} {'QPCA/PCA':>9}")
    cases = [("original", V, "none"), ("moving, none", Vm, "none"), ("moving, rigid", Vm, "rigid")]
    curves = {name: (held_out("pca", v, F, kmax_pca, args.folds, align), held_out("qpca", v, F, kmax_qpca, args.folds, align))
              for name, v, align in cases}
    for u in args.units:
        for name, _, _ in cases:
            p, q = curves[name]
            if 4 * u > len(p) or 3 * u > len(q):  # beyond the numerical rank of a fold
                continue
            ep, eq = p[4 * u - 1], q[3 * u - 1]
            print(f"{12 * n * u:>16} {name:<18} {ep:>10.5f} {eq:>10.5f} {eq / ep:>9.3f}")


if __name__ == "__main__":
    main()
