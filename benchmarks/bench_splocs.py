"""SPLOCS and its relatives on horse-gallop with K = 50 (thesis Tables 7.1-7.3).

The configuration of the public reference implementation of SPLOCS: λ = 2, d_min = 0.1,
d_max = 0.7, ρ = 10, 10 outer and 10 ADMM iterations, rest shape the first frame, frames scaled
into the [-0.5, 0.5] box and normalized by their standard deviation.  All six methods run
interleaved, best of ``--repeats``, so machine noise hits them alike.  Prints each wall time
and final objective, QSPLOCS / SPLOCS (target <= 2) and every Laplacian or combined variant
against its plain counterpart (target <= 1.3).

    .venv/bin/python benchmarks/bench_splocs.py [--repeats 3] [-k 50]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qcore.methods import make_estimator  # noqa: E402
from qcore.metrics import e_rms  # noqa: E402

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))
CONFIG = dict(sparsity=2.0, d_min=0.1, d_max=0.7, rho=10.0, n_iter=10, n_admm_iter=10, rest_shape="first")
NAMES = ["splocs", "qsplocs", "splocs_lap", "qsplocs_lap", "splocs_combined", "qsplocs_combined"]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("-k", type=int, default=50)
    args = parser.parse_args()
    with np.load(DATASETS / "horse-gallop.npz") as d:
        vertices, faces = d["vertices"], d["faces"]
    best = {name: np.inf for name in NAMES}
    models = {}
    for _ in range(args.repeats):
        for name in NAMES:
            t0 = time.perf_counter()
            models[name] = make_estimator(name, args.k, CONFIG).fit(vertices, faces)
            best[name] = min(best[name], time.perf_counter() - t0)
    print(f"horse-gallop, n = {vertices.shape[1]}, f = {vertices.shape[0]}, K = {args.k}, best of {args.repeats}")
    print(f"{'method':18s} {'seconds':>8s} {'objective':>11s} {'data':>9s} {'sparsity':>9s} {'laplacian':>9s} {'E_RMS':>9s}")
    for name in NAMES:
        h = models[name].history_[-1]
        err = e_rms(vertices, models[name].inverse_transform(models[name].weights_))
        print(f"{name:18s} {best[name]:8.2f} {h['total']:11.5g} {h['data']:9.4g} {h['sparsity']:9.4g} {h['laplacian']:9.4g} {err:9.3g}")
    print("\nratios (same run)")
    print(f"  qsplocs / splocs                    {best['qsplocs'] / best['splocs']:.2f}   (target <= 2)")
    for prefix in ("", "q"):
        plain = f"{prefix}splocs"
        for variant in ("lap", "combined"):
            name = f"{plain}_{variant}"
            print(f"  {name + ' / ' + plain:35s} {best[name] / best[plain]:.2f}   (target <= 1.3)")


if __name__ == "__main__":
    main()
