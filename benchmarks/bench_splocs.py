"""SPLOCS and its relatives on horse-gallop with K = 50 (thesis Tables 7.1-7.3).

The configuration of the public reference implementation of SPLOCS: its λ = 2 and ρ = 10, which
are λ = 4 and ρ = 20 in qshape's convention (the reference halves the data term, see
``SPLOCS``'s ``sparsity``), d_min = 0.1, d_max = 0.7, 10 outer and 10 ADMM iterations, rest shape
the first frame, frames scaled into the [-0.5, 0.5] box and normalized by their standard
deviation.  All six methods run
interleaved, best of ``--repeats``, so machine noise hits them alike, after one short untimed
fit of each (:func:`warm_up`, so no timing includes numba's compilation).  Prints each wall
time and final objective, QSPLOCS / SPLOCS (target <= 2) and every Laplacian or combined
variant against its plain counterpart (target <= 1.3): the ratio of the best times, and the
median and range of the ratios within one repeat.

``--solver`` times only the Laplacian step (5.18), ρ (λ1 L + ρ I)^-1 X with 3K and 4K columns,
with :class:`~qcore.kernels.cholesky.SparseCholesky` (in double precision, and in the single precision
the step uses) against SciPy's SuperLU solve of the same factor
(and CHOLMOD through ``cholespy`` when that is installed), interleaved, median of 15: the solve
alone, and the whole step of an iteration (X = U + V_D, the solve, V_D = X - D, D - V_D).

``--precision`` fits the six methods in double precision throughout and with their single-precision
parts (the default: the U-step, and the Laplacian step's substitution of 5.18), interleaved, best
of ``--repeats``: the wall times and the final objectives and E_RMS of both.

``--budget`` sets what the 1.3x target leaves for the Laplacian work against what that work
costs: the Laplacian steps (5.18) and the recorded Laplacian energy (most of it inside the pass
that makes the next U-step's argument), inside each variant's fit and at their isolated minimum
on the fit's own matrix.

``--backends`` fits the six methods on horse-gallop and on pcow with the compiled backend and with
the reference one (``QSHAPE_KERNELS``, :mod:`qcore.sparse_backend`), interleaved, best of
``--repeats``: each one's final objective, E_RMS and wall time, and the relative differences of
the objective and E_RMS (target <= 1e-5).

``--reference`` runs, side by side in one process, the re-implementation of the public SPLOCS
reference in ``benchmarks/splocs_reference.py`` (λ = 2, ρ = 10, twice), qshape's ``SPLOCS`` at the
equivalent settings (λ = 4, ρ = 20, ``nonnegative_weights=True``) and ``QSPLOCS`` at the same
settings (issue 25), and scores every solution with one objective computed here from the returned
components and weights: ||X - W C||² + λ Σ_k Σ_i Λ_ik ||c_k,i|| with the reference's λ = 2, in the
normalized units, Λ from the reference's own heat geodesics around each returned component's
vertex of largest displacement.  Cold: the first fit in a fresh process (a subprocess, numba's
compilation or cache load included); warm: the best of three later fits in this process (the
reference: its first and second run here, with its BLAS on one thread unless ``--reference-blas``
says otherwise).

    .venv/bin/python benchmarks/bench_splocs.py [--repeats 3] [-k 50] [--solver | --budget | --precision | --backends | --reference]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from qcore.methods import make_estimator  # noqa: E402
from qcore.metrics import e_rms  # noqa: E402

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", Path(__file__).resolve().parents[2] / "shared" / "datasets"))
# the reference's λ = 2, ρ = 10 in qshape's convention (no ½ on the data term): λ = 4, ρ = 20
CONFIG = dict(sparsity=4.0, d_min=0.1, d_max=0.7, rho=20.0, n_iter=10, n_admm_iter=10, rest_shape="first")
NAMES = ["splocs", "qsplocs", "splocs_lap", "qsplocs_lap", "splocs_combined", "qsplocs_combined"]


def _fit_laplacian(vertices, faces):
    """The cotangent Laplacian a fit builds (on the first frame, centred and scaled into the box)
    and its default weight λ1 = n / 250."""
    from qcore.operators import cotangent_laplacian

    rest = vertices[0].astype(float)
    rest = (rest - (rest.min(0) + rest.max(0)) / 2) / float((vertices.max(1) - vertices.min(1)).max())
    return cotangent_laplacian(rest, faces), rest.shape[0] / 250


def bench_solver(vertices, faces, k: int):
    """The Laplacian step's solve on the fit's own matrix, each solver side by side."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as sla

    from qcore.kernels.cholesky import SparseCholesky

    L, weight = _fit_laplacian(vertices, faces)
    n = L.shape[0]
    A = sp.csc_matrix(weight * L + CONFIG["rho"] * sp.identity(n))
    ours = {"float64": SparseCholesky(A), "float32": SparseCholesky(A, dtype=np.float32)}  # the step's: float32
    superlu = sla.splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})
    outputs = {}  # one output buffer per solver and shape, as in a fit: fresh pages would be timed too

    def buffer(name, B):
        if outputs.get(name) is None or outputs[name].shape != B.shape:
            outputs[name] = np.empty_like(B)
        return outputs[name]

    solvers = {f"ours {dtype}": (lambda f, dtype: lambda B: f.solve(B, out=buffer(dtype, B)))(factor, dtype)
               for dtype, factor in ours.items()}
    solvers["SuperLU.solve"] = superlu.solve
    try:
        from cholespy import CholeskySolverD, MatrixType

        coo = A.tocoo()
        chol = CholeskySolverD(n, coo.row.astype(np.int32), coo.col.astype(np.int32), coo.data, MatrixType.COO)

        def cholmod(B):
            x = buffer("cholmod", B)
            chol.solve(np.ascontiguousarray(B), x)
            return x

        solvers["CHOLMOD (cholespy)"] = cholmod
    except ImportError:
        pass
    print(f"Laplacian step on horse-gallop, n = {n}, factor nnz {ours['float64'].nnz}; median ms of 15, interleaved")
    for cols in (3 * k, 4 * k):
        B = np.random.default_rng(0).standard_normal((n, cols))
        ref = solvers["SuperLU.solve"](B)
        times = {name: [] for name in solvers}
        for _ in range(15):
            for name, solve in solvers.items():
                t0 = time.perf_counter()
                x = solve(B)
                times[name].append(time.perf_counter() - t0)
                assert np.abs(x - ref).max() <= (1e-5 if "float32" in name else 1e-10) * np.abs(ref).max()
        line = "  ".join(f"{name} {np.median(t) * 1e3:6.1f}" for name, t in times.items())
        print(f"  {cols:4d} columns, solve: {line}")
        # the whole step of an ADMM iteration: X = U + V, D = ρ A^-1 X, V = X - D, and D - V
        U, V = B, np.random.default_rng(1).standard_normal((n, cols))
        D = CONFIG["rho"] * solvers["SuperLU.solve"](U)
        steps = {}
        for dtype, factor in ours.items():
            P, dual = np.empty_like(U), factor.dual_variable(cols)
            factor.admm_step(U, dual, P, scale=CONFIG["rho"])  # V = 0: P = D - (U - D)
            assert np.abs(P - (2 * D - U)).max() <= (1e-5 if dtype == "float32" else 1e-9) * np.abs(D).max()
            steps[f"admm_step {dtype}"] = (lambda f, P, dual: lambda: f.admm_step(U, dual, P, scale=CONFIG["rho"]))(
                factor, P, dual)
        for name, solve in solvers.items():
            if not name.startswith("ours"):
                steps[f"{name} + numpy"] = (lambda solve: lambda: _numpy_step(solve, U, V, CONFIG["rho"]))(solve)
        times = {name: [] for name in steps}
        for _ in range(15):
            for name, step in steps.items():
                t0 = time.perf_counter()
                step()
                times[name].append(time.perf_counter() - t0)
        line = "  ".join(f"{name} {np.median(t) * 1e3:6.1f}" for name, t in times.items())
        print(f"  {cols:4d} columns, step:  {line}")


@contextlib.contextmanager
def _timed(cls, *methods):
    """Seconds spent in ``cls``'s ``methods`` while the block runs, by method name."""
    spent = dict.fromkeys(methods, 0.0)
    originals = {m: getattr(cls, m) for m in methods}

    def timer(name):
        def call(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return originals[name](*args, **kwargs)
            finally:
                spent[name] += time.perf_counter() - t0
        return call

    for m in methods:
        setattr(cls, m, timer(m))
    try:
        yield spent
    finally:
        for m, f in originals.items():
            setattr(cls, m, f)


def bench_budget(vertices, faces, k: int, repeats: int):
    """The Laplacian work each variant adds to its plain counterpart, against the 1.3x allowance.

    A Laplacian or combined fit makes ``n_iter x (n_admm_iter - 1)`` Laplacian steps (5.18; the
    last iteration of a run needs none) and records the Laplacian energy ``n_iter x n_admm_iter``
    times (and at the initialization and the end), work its plain counterpart does not do: all but
    the last energy of an ADMM run come from the pass that makes the next U-step's argument
    (``combine_and_energy``), which costs more than the plain fit's pass without the energy
    (``qcore.kernels.admm.combine``), the others from a pass of their own.  One run prints 0.3 x the plain fit's best time (what the target leaves for it),
    the time that work took inside each variant's best fit (the steps, the energies on their own,
    and the passes with the energy less as many plain passes at their isolated minimum), and its
    isolated minimum (best of 30, on the fit's own matrix, single-threaded BLAS as in a fit)
    times the counts: the least it costs with these kernels.
    """
    from threadpoolctl import threadpool_limits

    from qcore.kernels import admm as admm_kernels
    from qcore.kernels.laplacian import LaplacianSolver

    names = ["splocs", "splocs_lap", "splocs_combined", "qsplocs", "qsplocs_lap", "qsplocs_combined"]
    methods = ("step", "energy", "combine_and_energy")
    best = {}
    for _ in range(repeats):
        for name in names:
            with _timed(LaplacianSolver, *methods) as spent:
                t0 = time.perf_counter()
                make_estimator(name, k, CONFIG).fit(vertices, faces)
                seconds = time.perf_counter() - t0
            if name not in best or seconds < best[name][0]:
                best[name] = (seconds, dict(spent))
    steps = passes = CONFIG["n_iter"] * (CONFIG["n_admm_iter"] - 1)
    energies = CONFIG["n_iter"] + 2  # the last record of each ADMM run, the initialization's and the final one
    L, weight = _fit_laplacian(vertices, faces)
    n = L.shape[0]
    solver = LaplacianSolver(L, weight, CONFIG["rho"])
    floor = {}
    with threadpool_limits(limits=1, user_api="blas"):
        for cols in (3 * k, 4 * k):
            rng = np.random.default_rng(0)
            U, out = rng.standard_normal((n, cols)).astype(np.float32), np.empty((n, cols), dtype=np.float32)
            G, P, T = (rng.standard_normal((n, cols)).astype(np.float32) for _ in range(3))
            E, VE = rng.standard_normal((n, cols)), rng.standard_normal((n, cols))
            solver.reset(cols)
            times = {"step": [], "energy": [], "pass": [], "plain pass": []}
            for _ in range(30):
                for name, work in (("step", lambda: solver.step(U, out)), ("energy", lambda: solver.energy(E)),
                                   ("pass", lambda: solver.combine_and_energy(G, P, E, VE, T)),
                                   ("plain pass", lambda: admm_kernels.combine(G, E, VE, P, out=T))):
                    t0 = time.perf_counter()
                    work()
                    times[name].append(time.perf_counter() - t0)
            floor[cols] = {name: min(t) for name, t in times.items()}
    print(f"horse-gallop, n = {n}, K = {k}, best of {repeats}; per fit {steps} Laplacian steps, {passes} energies "
          f"in the next U-step's pass and {energies} on their own")
    print(f"{'variant':18s} {'fit s':>6s} {'plain s':>8s} {'allowed':>8s} {'in fit':>7s} {'step':>6s} {'energy':>7s} "
          f"{'minimum':>8s}   (ms: step, energy, pass with the energy, plain pass)")
    for prefix, cols in (("", 3 * k), ("q", 4 * k)):
        plain = best[f"{prefix}splocs"][0]
        f = floor[cols]
        extra = max(f["pass"] - f["plain pass"], 0.0)
        minimum = steps * f["step"] + energies * f["energy"] + passes * extra
        for variant in ("lap", "combined"):
            seconds, spent = best[f"{prefix}splocs_{variant}"]
            energy = spent["energy"] + max(spent["combine_and_energy"] - passes * f["plain pass"], 0.0)
            print(f"{prefix + 'splocs_' + variant:18s} {seconds:6.2f} {plain:8.2f} {0.3 * plain:8.3f} "
                  f"{spent['step'] + energy:7.3f} {spent['step']:6.3f} {energy:7.3f} {minimum:8.3f}   "
                  f"({f['step'] * 1e3:.2f}, {f['energy'] * 1e3:.2f}, {f['pass'] * 1e3:.2f}, {f['plain pass'] * 1e3:.2f})")
    print("allowed: 0.3 x plain, what <= 1.3x leaves for all the Laplacian work; in fit: the steps and")
    print("energies inside the variant's best fit; minimum: their isolated minima times their counts")


def bench_precision(vertices, faces, k: int, repeats: int):
    """The six fits in double precision throughout and with their single-precision parts (the
    U-step, ``qcore.kernels.backend.U_STEP_DTYPE``, and the Laplacian step's substitution), side by side."""
    import qcore.splocs
    from qcore.kernels.backend import CompiledBackend

    default = qcore.splocs.active_backend
    times, results = {}, {}
    try:
        for _ in range(repeats):
            for dtype in (np.float64, np.float32):
                backend = CompiledBackend(u_step_dtype=dtype, laplacian_dtype=dtype)
                qcore.splocs.active_backend = lambda: backend
                for name in NAMES:
                    t0 = time.perf_counter()
                    model = make_estimator(name, k, CONFIG).fit(vertices, faces)
                    times.setdefault((name, dtype), []).append(time.perf_counter() - t0)
                    results[name, dtype] = (model.history_[-1]["total"],
                                            e_rms(vertices, model.inverse_transform(model.weights_)))
    finally:
        qcore.splocs.active_backend = default
    print(f"horse-gallop, K = {k}, best of {repeats}: the U-step and the Laplacian step in double and in "
          f"single precision")
    print(f"{'method':18s} {'double s':>9s} {'single s':>9s} {'ratio':>6s} {'objective, double':>18s} "
          f"{'single':>13s} {'rel. diff':>9s} {'E_RMS, double':>14s} {'single':>10s}")
    for name in NAMES:
        (a, ea), (b, eb) = results[name, np.float64], results[name, np.float32]
        double, single = min(times[name, np.float64]), min(times[name, np.float32])
        print(f"{name:18s} {double:9.2f} {single:9.2f} {single / double:6.2f} {a:18.9g} {b:13.9g} "
              f"{abs(b / a - 1):9.1e} {ea:14.6g} {eb:10.6g}")
    for precision in (np.float64, np.float32):
        ratio = min(times["qsplocs", precision]) / min(times["splocs", precision])
        print(f"qsplocs / splocs in {np.dtype(precision).name}: {ratio:.2f}")


def bench_backends(k: int, repeats: int):
    """The six fits on horse-gallop and pcow with the compiled and the reference backend, side by side."""
    from qcore import sparse_backend

    previous = os.environ.get(sparse_backend.ENV_VAR)
    rows = []
    try:
        for dataset in ("horse-gallop", "pcow"):
            with np.load(DATASETS / f"{dataset}.npz") as d:
                vertices, faces = d["vertices"], d["faces"]
            times, results = {}, {}
            for _ in range(repeats):
                for name in NAMES:
                    for kernels in ("compiled", "reference"):
                        os.environ[sparse_backend.ENV_VAR] = kernels
                        t0 = time.perf_counter()
                        model = make_estimator(name, k, CONFIG).fit(vertices, faces)
                        times.setdefault((name, kernels), []).append(time.perf_counter() - t0)
                        results[name, kernels] = (model.history_[-1]["total"],
                                                  e_rms(vertices, model.inverse_transform(model.weights_)))
            rows.append((dataset, vertices.shape, times, results))
    finally:
        if previous is None:
            os.environ.pop(sparse_backend.ENV_VAR, None)
        else:
            os.environ[sparse_backend.ENV_VAR] = previous
    worst = 0.0
    for dataset, shape, times, results in rows:
        print(f"{dataset}, n = {shape[1]}, f = {shape[0]}, K = {k}, best of {repeats}: compiled and reference backends")
        print(f"{'method':18s} {'objective, compiled':>20s} {'reference':>16s} {'rel. diff':>9s} "
              f"{'E_RMS, compiled':>16s} {'reference':>12s} {'rel. diff':>9s} {'compiled s':>10s} {'reference s':>11s}")
        for name in NAMES:
            (a, ea), (b, eb) = results[name, "compiled"], results[name, "reference"]
            da, de = abs(b / a - 1), abs(eb / ea - 1)
            worst = max(worst, da)
            print(f"{name:18s} {a:20.10g} {b:16.10g} {da:9.1e} {ea:16.8g} {eb:12.8g} {de:9.1e} "
                  f"{min(times[name, 'compiled']):10.2f} {min(times[name, 'reference']):11.2f}")
    print(f"largest relative difference of the final objectives: {worst:.1e} (target <= 1e-5)")


# issue 25: the reference's published figures on horse-gallop (λ = 2, ρ = 10 in its convention)
PUBLISHED = {"data": 2177.5, "norms": 891.5, "objective": 3960.6, "nonzero": 0.098, "rel": 0.041}
REFERENCE_SETTINGS = {"sparsity": 2.0, "rho": 10.0, "d_min": 0.1, "d_max": 0.7, "n_iter": 10, "n_admm_iter": 10}
REFERENCE_METHODS = {"splocs": {**CONFIG, "nonnegative_weights": True}, "qsplocs": dict(CONFIG)}


def _cold_fit(name: str, k: int) -> float:
    """Seconds of the first fit of ``name`` in a fresh process (numba's compilation or cache load included)."""
    import subprocess

    out = subprocess.run([sys.executable, __file__, "--cold", name, "-k", str(k)], check=True,
                         capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def _score(vertices, X, box, sigma, geodesics, components, frames):
    """The issue's figures of one solution: ``components`` (K, n, d) in normalized units and the
    reconstructed ``frames`` (f, n, 3) in input units."""
    from splocs_reference import support_map

    lam = REFERENCE_SETTINGS["sparsity"]
    recon = (frames - vertices[0].astype(float)) * box / sigma
    data = float(((X - recon) ** 2).sum())
    norms = np.sqrt((components**2).sum(axis=2))  # (K, n): the l1/l2 groups (the quaternion modulus)
    Lam = support_map(geodesics(norms.argmax(axis=1)), REFERENCE_SETTINGS["d_min"], REFERENCE_SETTINGS["d_max"])
    weighted = float((Lam * norms).sum())
    v = vertices.astype(float)
    rel = float(np.linalg.norm(v - frames) / np.linalg.norm(v - v[0]))
    return {"data": data, "norms": weighted, "objective": data + lam * weighted,
            "nonzero": float((norms > 0).mean()), "rel": rel}


def bench_reference(vertices, faces, k: int, blas: int | None = 1):
    """Issue 25's table: the re-implemented reference, SPLOCS and QSPLOCS side by side; the
    reference's BLAS limited to ``blas`` threads (None: the library's default), as qshape's fits
    limit theirs to one (on a busy machine, two BLAS threads made the reference 1.5-3 x slower)."""
    from threadpoolctl import threadpool_limits

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from splocs_reference import normalize, splocs_reference

    cold = {name: _cold_fit(name, k) for name in REFERENCE_METHODS}
    X, _, box, sigma = normalize(vertices)
    runs, times, models = [], {name: [] for name in REFERENCE_METHODS}, {}
    for repeat in range(4):  # the reference twice, qshape's fits four times, interleaved
        if repeat < 2:
            with threadpool_limits(limits=blas, user_api="blas"):
                runs.append(splocs_reference(vertices, faces, K=k, **REFERENCE_SETTINGS))
        for name, params in REFERENCE_METHODS.items():
            t0 = time.perf_counter()
            models[name] = make_estimator(name, k, params).fit(vertices, faces)
            times[name].append(time.perf_counter() - t0)
    ref = runs[-1]
    geodesics = ref["geodesics"]
    rows = {}
    ref_frames = vertices[0].astype(float) + np.tensordot(ref["weights"], ref["components"], (1, 0)) * sigma / box
    rows["reference"] = {**_score(vertices, X, box, sigma, geodesics, ref["components"], ref_frames),
                         "minw": float(ref["weights"].min()), "cold": runs[0]["seconds"], "warm": runs[1]["seconds"]}
    for name, model in models.items():
        frames = model.inverse_transform(model.weights_)
        C = np.asarray(model.components_, dtype=float) * box / sigma
        minw = float(model.weights_.min()) if name == "splocs" else float("nan")
        rows[name] = {**_score(vertices, X, box, sigma, geodesics, C, frames), "minw": minw, "cold": cold[name],
                      "warm": min(times[name][1:])}
    print(f"horse-gallop, n = {vertices.shape[1]}, f = {vertices.shape[0]}, K = {k}, d_min 0.1, d_max 0.7, "
          f"10 outer x 10 ADMM iterations; objective = data + 2 x weighted norms (normalized units, Λ from the "
          f"reference's geodesics); reference BLAS threads: {blas or 'default'}")
    labels = {"reference": "reference (λ=2, ρ=10)", "splocs": "SPLOCS (λ=4, ρ=20, w>=0)", "qsplocs": "QSPLOCS (λ=4, ρ=20)"}
    print(f"{'':26s} {'data':>9s} {'Σ Λ‖c‖':>8s} {'objective':>9s} {'non-zero':>8s} {'‖V-R‖/‖V-V0‖':>13s} "
          f"{'min w':>6s} {'cold s':>7s} {'warm s':>7s}")
    p = PUBLISHED
    print(f"{'published reference':26s} {p['data']:9.1f} {p['norms']:8.1f} {p['objective']:9.1f} "
          f"{p['nonzero'] * 100:7.1f}% {p['rel']:13.4f} {'>= 0':>6s} {'':>7s} {'':>7s}")
    for name, r in rows.items():
        minw = "-" if np.isnan(r["minw"]) else f"{r['minw']:.3g}"
        print(f"{labels[name]:26s} {r['data']:9.1f} {r['norms']:8.1f} {r['objective']:9.1f} {r['nonzero'] * 100:7.2f}% "
              f"{r['rel']:13.4f} {minw:>6s} {r['cold']:7.2f} {r['warm']:7.2f}")
    last = ref["history"][-1]
    print("warm fits (s): " + "; ".join(f"{name} " + ", ".join(f"{t:.2f}" for t in times[name][1:]) for name in times))
    print(f"the reference's own last printed objective (Λ of its last support-map update): {last['total']:.1f} "
          f"= {last['data']:.1f} + {last['sparsity']:.1f}")

    def check(label, value, ok):
        print(f"  {'✓' if ok else '✗'} {label:62s} {value}")

    r, s, q = rows["reference"], rows["splocs"], rows["qsplocs"]
    print("re-implemented reference against the published figures (relative difference):")
    for key in ("data", "norms", "objective", "nonzero", "rel"):
        print(f"    {key:10s} {r[key]:10.4g} vs {p[key]:8.4g}  {r[key] / p[key] - 1:+.2%}")
    print("targets (issue 25):")
    check("SPLOCS non-zero within 2 points of 9.8 %", f"{s['nonzero'] * 100:.2f} %", abs(s["nonzero"] - p["nonzero"]) <= 0.02)
    check("SPLOCS relative error within 10 % of 0.041 (either side)", f"{s['rel']:.4f} ({s['rel'] / p['rel']:.3f} x)",
          abs(s["rel"] / p["rel"] - 1) <= 0.10)
    check("SPLOCS relative error <= 1.1 x 0.041 (lower is better)", f"{s['rel'] / p['rel']:.3f} x",
          s["rel"] <= 1.1 * p["rel"])
    check("SPLOCS objective <= 1.02 x published 3960.6", f"{s['objective']:.1f} ({s['objective'] / p['objective']:.3f} x)",
          s["objective"] <= 1.02 * p["objective"])
    check("SPLOCS objective <= 1.02 x this reference's", f"{s['objective'] / r['objective']:.3f} x",
          s["objective"] <= 1.02 * r["objective"])
    check("SPLOCS weights all >= 0", f"min {s['minw']:.3g}", s["minw"] >= 0)
    for mode in ("cold", "warm"):
        check(f"SPLOCS >= 10 x faster than the reference, {mode}", f"{r[mode] / s[mode]:.1f} x", r[mode] >= 10 * s[mode])
    check("QSPLOCS error <= SPLOCS error", f"{q['rel']:.4f} vs {s['rel']:.4f}", q["rel"] <= s["rel"])
    check("QSPLOCS non-zero <= 1.1 x SPLOCS's", f"{q['nonzero'] / s['nonzero']:.3f} x", q["nonzero"] <= 1.1 * s["nonzero"])
    for mode in ("cold", "warm"):
        check(f"QSPLOCS time <= 1.5 x SPLOCS's, {mode}", f"{q[mode] / s[mode]:.2f} x", q[mode] <= 1.5 * s[mode])


def warm_up(vertices, faces, k: int):
    """One short fit of each method on the same data (one outer, two ADMM iterations), untimed:
    the first call of a compiled kernel with new argument types compiles it (or loads it from
    numba's disk cache), which the timed fits must not include."""
    short = dict(CONFIG, n_iter=1, n_admm_iter=2)
    for name in NAMES:
        make_estimator(name, k, short).fit(vertices, faces)


def _numpy_step(solve, U, V, rho):
    X = U + V
    D = rho * solve(X)
    np.subtract(X, D, out=V)
    return D - V


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("-k", type=int, default=50)
    parser.add_argument("--solver", action="store_true", help="time only the Laplacian step's solve")
    parser.add_argument("--budget", action="store_true", help="the Laplacian work against the 1.3x allowance")
    parser.add_argument("--precision", action="store_true", help="the fits in double against their single precision")
    parser.add_argument("--backends", action="store_true",
                        help="the compiled against the reference backend on horse-gallop and pcow")
    parser.add_argument("--reference", action="store_true",
                        help="side by side with the re-implemented SPLOCS reference (issue 25)")
    parser.add_argument("--reference-blas", type=int, default=1,
                        help="BLAS threads of the reference's runs (0: the library's default)")
    parser.add_argument("--cold", choices=sorted(REFERENCE_METHODS), help=argparse.SUPPRESS)  # one cold fit
    args = parser.parse_args()
    with np.load(DATASETS / "horse-gallop.npz") as d:
        vertices, faces = d["vertices"], d["faces"]
    if args.cold:
        t0 = time.perf_counter()
        make_estimator(args.cold, args.k, REFERENCE_METHODS[args.cold]).fit(vertices, faces)
        print(f"{time.perf_counter() - t0!r}")
        return
    if args.backends:
        warm_up(vertices, faces, args.k)
        bench_backends(args.k, args.repeats)
        return
    if args.reference:
        bench_reference(vertices, faces, args.k, args.reference_blas or None)
        return
    if args.solver:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="blas"):  # as in a fit: idle BLAS threads spin
            bench_solver(vertices, faces, args.k)
        return
    warm_up(vertices, faces, args.k)
    if args.budget:
        bench_budget(vertices, faces, args.k, args.repeats)
        return
    if args.precision:
        bench_precision(vertices, faces, args.k, args.repeats)
        return
    times = {name: [] for name in NAMES}
    models = {}
    for _ in range(args.repeats):
        for name in NAMES:
            t0 = time.perf_counter()
            models[name] = make_estimator(name, args.k, CONFIG).fit(vertices, faces)
            times[name].append(time.perf_counter() - t0)
    best = {name: min(t) for name, t in times.items()}
    print(f"horse-gallop, n = {vertices.shape[1]}, f = {vertices.shape[0]}, K = {args.k}, best of {args.repeats}")
    print(f"{'method':18s} {'seconds':>8s} {'objective':>11s} {'data':>9s} {'sparsity':>9s} {'laplacian':>9s} {'E_RMS':>9s}")
    for name in NAMES:
        h = models[name].history_[-1]
        err = e_rms(vertices, models[name].inverse_transform(models[name].weights_))
        print(f"{name:18s} {best[name]:8.2f} {h['total']:11.5g} {h['data']:9.4g} {h['sparsity']:9.4g} {h['laplacian']:9.4g} {err:9.3g}")
    print("\nratios (same run): of the best times; then the median and range over the repeats of the ratio")
    print("within one repeat, whose six fits ran one after another")
    pairs = [("qsplocs", "splocs", 2.0)] + [(f"{p}splocs_{v}", f"{p}splocs", 1.3) for p in ("", "q") for v in ("lap", "combined")]
    for name, plain, target in pairs:
        within = np.array(times[name]) / np.array(times[plain])
        print(f"  {name + ' / ' + plain:35s} {best[name] / best[plain]:.2f}   (target <= {target:g})   "
              f"per repeat {np.median(within):.2f} ({within.min():.2f}-{within.max():.2f})")


if __name__ == "__main__":
    main()
