"""The `qshape` command line.

``qshape decompose INPUT --method METHOD (-k K | --energy F) --out DIR`` runs exactly what a job
runs, without a server (DESIGN.md, "The local CLI").
"""

from __future__ import annotations

import argparse
import json
import sys

from qcore.io import MeshSequenceError, load_sequence
from qcore.methods import METHODS

__all__ = ["main", "build_parser"]


def _mass_value(text: str):
    if text in ("first", "median"):
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--mass takes 'first', 'median' or a frame index, got {text!r}") from None


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--energy takes a fraction in (0, 1], got {text!r}") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"--energy takes a fraction in (0, 1], got {text!r}")
    return value


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="qshape", description="Quaternion shape spaces for mesh sequences.")
    sub = parser.add_subparsers(dest="command", required=True)

    dec = sub.add_parser("decompose", help="decompose a mesh sequence locally and write result.json, weights.npy")
    dec.add_argument("input", help="mesh sequence (.npz with 'vertices' (frames, n, 3) and 'faces' (m, 3))")
    dec.add_argument("--method", required=True, choices=sorted(METHODS), help="decomposition method")
    size = dec.add_mutually_exclusive_group(required=True)
    size.add_argument("-k", "--components", type=_positive_int, dest="n_components", help="number of components K")
    size.add_argument("--energy", type=_fraction, help="keep the fewest components explaining this variance fraction (4.6)")
    dec.add_argument("--folds", type=_positive_int, help="k-fold cross-validation for the test error curve")
    dec.add_argument("--seed", type=int, default=0, help="seed for the fold shuffling and random initializations")
    dec.add_argument("--mass", nargs="?", const="median", type=_mass_value, default=None, metavar="SAMPLE",
                     help="mass-weighted (4.10): mass matrix of the frame 'median' (default), 'first' or an index")
    dec.add_argument("--center", choices=["centroid", "mass", "none"], default="centroid", help="per-frame centring (4.21-4.23)")
    dec.add_argument("--solver", choices=["auto", "snapshots", "covariance"], default="auto", help="pca/qpca eigen solver")
    dec.add_argument("--subtract-mean", action="store_true", help="also subtract the mean frame (default: the first component carries it)")
    dec.add_argument("--out", required=True, help="output folder")
    dec.add_argument("--quiet", action="store_true", help="print nothing but errors")
    return parser


def _decompose(args) -> int:
    from worker.pipeline import DecompositionSpec, decompose

    params = {"solver": args.solver, "mass": args.mass, "center": args.center, "subtract_mean": args.subtract_mean}
    spec = DecompositionSpec(args.method, n_components=args.n_components, energy=args.energy, folds=args.folds, seed=args.seed, params=params)
    spec.estimator()  # validate parameters before reading the input
    sequence = load_sequence(args.input)
    result = decompose(sequence, spec, args.out)
    if not args.quiet:
        curves = result["error_curves"]
        summary = {
            "method": result["method"],
            "n_frames": result["n_frames"],
            "n_vertices": result["n_vertices"],
            "n_components": result["n_components"],
            "train_erms": curves["train_erms"][-1],
            "test_erms": None if curves["test_erms"] is None else curves["test_erms"][-1],
            "fit_seconds": round(result["timings"]["fit_seconds"], 4),
            "out": str(args.out),
        }
        print(json.dumps(summary))
    return 0


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        if args.command == "decompose":
            return _decompose(args)
    except (MeshSequenceError, ValueError) as exc:
        print(f"qshape: error: {exc}", file=sys.stderr)
        return 2
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    sys.exit(main())
