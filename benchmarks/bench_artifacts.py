"""The cost of writing a job's glTF files, and the quaternion file's size against the compact one.

For qpca (and pca) at K = 20 on horse-gallop and pcow: the seconds to encode ``basis.glb`` (float32),
``basis.compact.glb`` (quantized to 0.4 x the model's E_RMS, meshopt) and ``basis.quaternion.glb``,
each run interleaved with the others ``--repeat`` times so that a noisy machine slows all alike,
their medians and the ratio (compact + quaternion) / plain; the bytes of each file, the ratio
quaternion / compact, and the fit's own time for scale.  A script that prints figures, not a test.

    .venv/bin/python benchmarks/bench_artifacts.py [--datasets DIR] [--repeat 7] [-k 20]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np

from qcore import PCA, QPCA
from qcore.evaluation import error_curve
from qcore.rate_distortion import encode_forms
from qcore.shape_space import ShapeSpace

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))


def bench(path: Path, method: str, k: int, repeat: int) -> None:
    with np.load(path) as d:
        v, faces = d["vertices"].astype(np.float64), d["faces"]
    t0 = time.perf_counter()
    model = (QPCA if method == "qpca" else PCA)(k).fit(v)
    fit = time.perf_counter() - t0
    space = ShapeSpace.from_model(method, model, faces=faces)
    model_erms = float(error_curve(model, v)[-1])
    seconds: dict[str, list] = {}
    sizes = {}
    for _ in range(repeat):
        for name, (data, _, s) in encode_forms(space, model.weights_, model.centroids_, model_erms, vertices=v).items():
            seconds.setdefault(name, []).append(s)
            sizes[name] = len(data)
    med = {name: statistics.median(s) for name, s in seconds.items()}
    plain = med["basis.glb"]
    print(f"{path.stem} {method} K={k} (fit {fit:.3f} s, model E_RMS {model_erms:.3e}), medians of {repeat} interleaved runs:")
    for name in med:
        print(f"  {name:22s} {sizes[name]:>10,d} B  {med[name]:.3f} s  (min {min(seconds[name]):.3f}, max {max(seconds[name]):.3f})")
    others = [n for n in med if n != "basis.glb"]
    runs = [sum(seconds[n][i] for n in others) / seconds["basis.glb"][i] for i in range(repeat)]
    print(f"  ({' + '.join(others)}) / basis.glb time: {sum(med[n] for n in others) / plain:.2f}"
          f"   per run: {', '.join(f'{r:.2f}' for r in runs)}")
    if "basis.quaternion.glb" in sizes:
        print(f"  basis.quaternion.glb / basis.compact.glb bytes: "
              f"{sizes['basis.quaternion.glb'] / sizes['basis.compact.glb']:.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--datasets", type=Path, default=DATASETS)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("-k", type=int, default=20)
    args = parser.parse_args()
    for name in ("horse-gallop.npz", "pcow.npz"):
        for method in ("qpca", "pca"):
            bench(args.datasets / name, method, args.k, args.repeat)


if __name__ == "__main__":
    main()
