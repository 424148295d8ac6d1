"""QPCA against real PCA, both by the method of snapshots (thesis Tables 6.1 and 6.2).

Prints, for horse-gallop and for a synthetic articulated sequence with n = 8431, f = 650, the
best-of-N wall time of PCA and QPCA fits with K = 20, interleaved in one run so that machine
noise hits both alike, and their ratio (target: QPCA / PCA <= 3).  Then the peak RSS of a
QPCA fit for growing n, in fresh subprocesses, against the size of the input.

    .venv/bin/python benchmarks/bench_qpca.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qcore import PCA, QPCA  # noqa: E402
from qcore.synthetic import articulated_tube_with_n_vertices  # noqa: E402

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))


def best_times(vertices, k, repeats):
    """Interleaved best-of-``repeats`` fit times of PCA and QPCA (snapshots)."""
    times = {"pca": [], "qpca": []}
    for _ in range(repeats):
        for name, cls in (("pca", PCA), ("qpca", QPCA)):
            t0 = time.perf_counter()
            cls(n_components=k, solver="snapshots").fit(vertices)
            times[name].append(time.perf_counter() - t0)
    return {name: min(t) for name, t in times.items()}


def _vm_hwm() -> int:
    """Peak resident set size of this process in bytes (VmHWM of /proc/self/status)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmHWM in /proc/self/status")


def peak_rss_child(n: int, f: int) -> None:
    rng = np.random.default_rng(0)
    base = rng.standard_normal((n, 3)).astype(np.float32)
    vertices = np.empty((f, n, 3), dtype=np.float32)
    for i in range(f):  # frame by frame, so making the input does not raise the peak
        vertices[i] = base + 0.05 * rng.standard_normal((n, 3)).astype(np.float32)
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak RSS to the current RSS
    before = _vm_hwm()
    model = QPCA(n_components=20, solver="snapshots").fit(vertices)
    peak = _vm_hwm()
    basis = model.basis_.z1.nbytes + model.basis_.z2.nbytes
    print(json.dumps({"n": n, "f": f, "input": vertices.nbytes, "basis": basis, "before": before, "peak": peak}))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        peak_rss_child(*args.child)
        return

    cases = []
    horse = DATASETS / "horse-gallop.npz"
    if horse.exists():
        with np.load(horse) as d:
            cases.append(("horse-gallop", d["vertices"]))
    else:
        print(f"(horse-gallop not found at {horse}; skipped)")
    synth, _ = articulated_tube_with_n_vertices(8431, 650, seed=0, joints=4)
    synth += 0.002 * np.random.default_rng(1).standard_normal(synth.shape)
    cases.append(("synthetic articulated tube", synth.astype(np.float32)))

    print(f"{'sequence':28s} {'n':>6s} {'f':>5s} {'PCA s':>9s} {'QPCA s':>9s} {'QPCA/PCA':>9s}")
    for name, v in cases:
        best_times(v, 20, 1)  # warm-up
        t = best_times(v, 20, args.repeats)
        print(f"{name:28s} {v.shape[1]:6d} {v.shape[0]:5d} {t['pca']:9.4f} {t['qpca']:9.4f} {t['qpca'] / t['pca']:9.2f}")

    print("\npeak RSS of QPCA(K=20).fit, float32 input, fresh process per row")
    print(f"{'n':>8s} {'f':>4s} {'input MB':>9s} {'basis MB':>9s} {'RSS before fit MB':>18s} {'peak MB':>8s} {'(peak-before-basis)/input':>26s}")
    for n, f in ((8431, 64), (100_000, 64), (400_000, 64), (1_600_000, 64)):
        out = subprocess.run([sys.executable, __file__, "--child", str(n), str(f)], capture_output=True, text=True, check=True)
        r = json.loads(out.stdout)
        mb = 2**20
        print(f"{n:8d} {f:4d} {r['input'] / mb:9.1f} {r['basis'] / mb:9.1f} {r['before'] / mb:18.1f} {r['peak'] / mb:8.1f} "
              f"{(r['peak'] - r['before'] - r['basis']) / r['input']:26.2f}")


if __name__ == "__main__":
    main()
