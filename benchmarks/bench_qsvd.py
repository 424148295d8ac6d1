"""Benchmark: Householder QSVD (Algorithm 2, section 3.4) next to the complex-adjoint fast path.

Prints, for an n x n quaternion Hermitian matrix (default n = 400; a covariance X X* / f like
the ones QPCA decomposes), the best and median wall time of ``qsvd_householder`` and ``qsvd``
over a few repeats measured side by side (alternating, after a warm-up), their ratio, and the
accuracy of each: relative reconstruction error, orthogonality of U and V, and the agreement of
the singular values with each other.  For context it also times the bare LAPACK calls on the
2n x 2n complex adjoint (``zgesdd``, and ``zheevd`` on its Gram matrix, the alternative the fast
path does not use).

    .venv/bin/python benchmarks/bench_qsvd.py [--n 400] [--repeats 5] [--seed 0] [--threads T]

Not a test: it asserts nothing.  Timings on a shared machine are noisy; the best-of figure is
the one to compare.  ``--threads`` sets the BLAS thread count (OPENBLAS/OMP/MKL_NUM_THREADS)
before numpy is imported; by default the environment decides.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

if __name__ == "__main__":  # the BLAS thread count must be set before numpy is imported
    _threads = next((a.split("=", 1)[1] for a in sys.argv if a.startswith("--threads=")), None)
    if "--threads" in sys.argv[:-1]:
        _threads = sys.argv[sys.argv.index("--threads") + 1]
    if _threads:
        for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ[_var] = _threads

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from qcore.qsvd import qsvd, qsvd_householder  # noqa: E402
from qcore.quaternion import QArray, complex_adjoint, identity  # noqa: E402


def accuracy(Y: QArray, U: QArray, s: np.ndarray, Vh: QArray) -> dict:
    R = U @ np.diag(s) @ Vh - Y
    rel = np.sqrt(R.norm2().sum() / Y.norm2().sum())
    r = len(s)
    ortho_u = np.max(np.abs((U.H @ U - identity(r)).to_array()))
    ortho_v = np.max(np.abs((Vh @ Vh.H - identity(r)).to_array()))
    return {"recon": rel, "ortho_u": ortho_u, "ortho_v": ortho_v}


def timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - t0, out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--n", type=int, default=400, help="matrix order (default 400)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs of each method (default 5)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None, help="BLAS threads (default: environment)")
    args = parser.parse_args()
    n = args.n

    rng = np.random.default_rng(args.seed)
    X = QArray.from_array(rng.standard_normal((n, 2 * n, 4)))
    Y = X @ X.H / (2 * n)  # quaternion Hermitian positive definite
    herm = np.max(np.abs((Y - Y.H).to_array()))

    qsvd_householder(Y[:40, :40])  # warm-up (imports, BLAS/LAPACK thread start)
    qsvd(Y[:40, :40])
    times = {"householder": [], "fast": []}
    outs = {}
    for _ in range(args.repeats):
        for name, fn in (("householder", qsvd_householder), ("fast", qsvd)):
            t, outs[name] = timed(fn, Y)
            times[name].append(t)
    C = complex_adjoint(Y)
    lapack = {"zgesdd": [], "zheevd": []}
    for _ in range(args.repeats):
        lapack["zgesdd"].append(timed(scipy.linalg.svd, C, False)[0])
        lapack["zheevd"].append(timed(scipy.linalg.eigh, C.conj().T @ C)[0])

    print(f"QSVD of a {n} x {n} quaternion Hermitian matrix Y = X X*/{2 * n} "
          f"(X {n} x {2 * n} Gaussian quaternions; max|Y - Y*| = {herm:.1e}), {args.repeats} repeats, "
          f"BLAS threads: {os.environ.get('OPENBLAS_NUM_THREADS', 'default')}")
    print()
    print(f"{'method':40s} {'best [s]':>9s} {'median [s]':>11s} {'rel. recon':>11s} "
          f"{'max|U*U-I|':>11s} {'max|V*V-I|':>11s}")
    labels = {"householder": "qsvd_householder (Alg. 1 + 2)", "fast": "qsvd (complex adjoint + LAPACK)"}
    for name in ("householder", "fast"):
        acc = accuracy(Y, *outs[name])
        print(f"{labels[name]:40s} {min(times[name]):9.3f} {np.median(times[name]):11.3f} "
              f"{acc['recon']:11.1e} {acc['ortho_u']:11.1e} {acc['ortho_v']:11.1e}")
    ratio = min(times["householder"]) / min(times["fast"])
    print()
    print(f"ratio householder / fast (best times): {ratio:.2f}")
    s_h, s_f = outs["householder"][1], outs["fast"][1]
    print(f"max |s_householder - s_fast| / s_max: {np.max(np.abs(s_h - s_f)) / s_f[0]:.1e}")
    print(f"bare LAPACK on the {2 * n} x {2 * n} adjoint (best): zgesdd {min(lapack['zgesdd']):.3f} s, "
          f"zheevd of its Gram {min(lapack['zheevd']):.3f} s")


if __name__ == "__main__":
    main()
