"""Answers in seconds: the figures of the speed targets, each measured side by side in one run.

1. Cross-validation of pca/qpca (K = 20, 5 folds) from the fit's Gram matrix against refitting
   every fold: evaluation / fit seconds, and the largest relative difference of the curves.
2. A qpca job (K = 20, 5 folds, horse-gallop) POSTed to an embedded server: seconds from POST to
   ``succeeded`` against the job's own ``fit_seconds``, and where the rest went.
3. QPCA / PCA fit time at K = 20 on n = 8431 for f = 400, 800, 1600 (horse-gallop tiled and
   perturbed), best of ``--repeats`` interleaved.
4. Five QPCA fits at f = 400 while a second process keeps both cores busy, against quiet ones.
5. ``--solver covariance`` on horse-gallop: how long until it is refused, and the message; the
   peak RSS of accepted pca/qpca fits against their input.
6. (``--cold``) a worker started with an empty kernel cache: seconds until ``/readyz`` is ready,
   then the first and second sparse jobs' fit seconds.

    .venv/bin/python benchmarks/bench_speed.py [--repeats 3] [--cold]     # ~5 min; --cold adds ~3 min
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from qcore import PCA, QPCA  # noqa: E402
from qcore.evaluation import gram_error_curves, refit_error_curves  # noqa: E402
from qcore.threads import fit_threads  # noqa: E402

DATASETS = Path(os.environ.get("QSHAPE_DATASETS", REPO.parent / "shared" / "datasets"))


def load(name):
    with np.load(DATASETS / f"{name}.npz") as d:
        return d["vertices"].astype(np.float64), d["faces"].astype(np.int64)


def tiled(vertices, f, seed=0):
    """``f`` frames: the sequence repeated, each copy perturbed by 0.2 % of the bounding box."""
    rng = np.random.default_rng(seed)
    reps = -(-f // len(vertices))
    out = np.concatenate([vertices] * reps)[:f].copy()
    out += 0.002 * np.ptp(vertices.reshape(-1, 3), axis=0).max() * rng.standard_normal(out.shape)
    return out


def timed(fn):
    t0 = time.perf_counter()
    value = fn()
    return time.perf_counter() - t0, value


def relative_difference(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def cross_validation():
    print("== 1. error curves, K = 20, 5 folds: from the fit's Gram matrix against refitting each fold")
    print(f"{'dataset':14s} {'method':6s} {'fit s':>7s} {'gram s':>7s} {'refit s':>8s} {'gram/fit':>9s} "
          f"{'refit/fit':>9s} {'max rel diff':>13s}")
    for name in ("horse-gallop", "pcow"):
        v, faces = load(name)
        for cls in (PCA, QPCA):
            with fit_threads():
                est = cls(n_components=20)
                fit_s, model = timed(lambda: cls(n_components=20).fit(v, faces))
                gram_s, fast = timed(lambda: gram_error_curves(est, v, faces, folds=5, model=model))
                refit_s, slow = timed(lambda: refit_error_curves(est, v, faces, folds=5))
            diff = max(relative_difference(fast["train_erms"], slow["train_erms"]),
                       relative_difference(fast["test_erms"], slow["test_erms"]))
            print(f"{name:14s} {cls.__name__.lower():6s} {fit_s:7.3f} {gram_s:7.3f} {refit_s:8.3f} "
                  f"{gram_s / fit_s:9.2f} {refit_s / fit_s:9.1f} {diff:13.1e}")


def embedded_job():
    from service.app import create_app
    from service.settings import Settings
    from service_helpers import local_client, wait_for_job

    print("\n== 2. a qpca job (K = 20, 5 folds) on horse-gallop POSTed to an embedded server")
    data = (DATASETS / "horse-gallop.npz").read_bytes()
    with tempfile.TemporaryDirectory() as tmp, local_client(create_app(Settings(data_dir=tmp))) as client:
        ds = client.post("/v1/datasets", files={"file": ("horse-gallop.npz", io.BytesIO(data))}).json()
        for attempt in range(2):  # the second run is the steady one (imports, first plots warmed)
            t0 = time.perf_counter()
            job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "qpca", "n_components": 20,
                                                "folds": 5}).json()
            done = wait_for_job(client.get, job["id"], timeout=600, interval=0.02)
            total = time.perf_counter() - t0
            t = client.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()["timings"]
            t.update(queue_seconds=done["timings"]["queue_seconds"])
            parts = ", ".join(f"{k.replace('_seconds', '')} {v:.2f}" for k, v in t.items()
                              if k.endswith("_seconds") and not k.startswith("encode_seconds.") and v >= 0.01)
            print(f"run {attempt + 1}: {done['state']} in {total:.2f} s; fit_seconds {t['fit_seconds']:.3f}; "
                  f"total / fit = {total / t['fit_seconds']:.1f}  ({parts})")


def qpca_over_pca(repeats):
    print(f"\n== 3. QPCA / PCA fit time, K = 20, n = 8431 (horse-gallop tiled, perturbed), best of {repeats}")
    v, _ = load("horse-gallop")
    print(f"{'f':>5s} {'PCA s':>7s} {'QPCA s':>7s} {'QPCA/PCA':>9s}")
    for f in (400, 800, 1600):
        frames = tiled(v, f)
        best = {"pca": np.inf, "qpca": np.inf}
        with fit_threads():
            for _ in range(repeats):
                for name, cls in (("pca", PCA), ("qpca", QPCA)):
                    s, _ = timed(lambda: cls(n_components=20, solver="snapshots").fit(frames))
                    best[name] = min(best[name], s)
        print(f"{f:5d} {best['pca']:7.3f} {best['qpca']:7.3f} {best['qpca'] / best['pca']:9.2f}")


_BUSY = """
import numpy as np, threading, time
from threadpoolctl import threadpool_limits
a = np.random.default_rng(0).standard_normal((600, 600))
def spin():
    with threadpool_limits(1):
        while True:
            a @ a
for _ in range(2):
    threading.Thread(target=spin, daemon=True).start()
time.sleep(3600)
"""


def under_load():
    print("\n== 4. five QPCA fits at f = 400 (K = 20), quiet and with a second process keeping both cores busy")
    v, _ = load("horse-gallop")
    frames = tiled(v, 400)

    def five():
        with fit_threads():
            return [timed(lambda: QPCA(n_components=20, solver="snapshots").fit(frames))[0] for _ in range(5)]

    quiet = five()
    busy = subprocess.Popen([sys.executable, "-c", _BUSY])
    try:
        time.sleep(1.0)
        loaded = five()
    finally:
        busy.kill()
        busy.wait()
    print("quiet  s:", " ".join(f"{s:.3f}" for s in quiet))
    print("loaded s:", " ".join(f"{s:.3f}" for s in loaded))
    print(f"slowest loaded / fastest quiet = {max(loaded) / min(quiet):.2f}")


_PEAK = """
import sys, numpy as np
from pathlib import Path
sys.path.insert(0, {repo!r})
from qcore import PCA, QPCA
def hwm():
    for line in Path('/proc/self/status').read_text().splitlines():
        if line.startswith('VmHWM:'):
            return int(line.split()[1]) * 1024
with np.load({path!r}) as d:
    v = d['vertices'].astype(np.float64)
f = {f}
if f > len(v):
    rng = np.random.default_rng(0)
    reps = -(-f // len(v))
    v = np.concatenate([v] * reps)[:f] + 1e-3 * rng.standard_normal((f,) + v.shape[1:])
Path('/proc/self/clear_refs').write_text('5')
before = hwm()
{cls}(n_components=20, solver='snapshots').fit(v)
print(before, hwm(), v.nbytes)
"""


def memory():
    print("\n== 5. memory: --solver covariance on horse-gallop, and the peak RSS of accepted fits")
    t0 = time.perf_counter()
    proc = subprocess.run([str(REPO / ".venv" / "bin" / "qshape"), "decompose", str(DATASETS / "horse-gallop.npz"),
                           "--method", "pca", "-k", "20", "--solver", "covariance", "--mass", "median", "--out",
                           tempfile.mkdtemp()], capture_output=True, text=True)
    print(f"exit {proc.returncode} after {time.perf_counter() - t0:.2f} s (process start included): "
          f"{proc.stderr.strip()}")
    print(f"{'fit':14s} {'f':>5s} {'input MB':>9s} {'peak - start MB':>16s} {'(peak - start) / input':>23s} "
          f"{'f^2 x 8 B':>10s}")
    for cls in ("PCA", "QPCA"):
        for f in (48, 1600):
            out = subprocess.run([sys.executable, "-c", _PEAK.format(repo=str(REPO), path=str(DATASETS / "horse-gallop.npz"),
                                                                      f=f, cls=cls)], capture_output=True, text=True)
            if out.returncode:
                print(out.stderr[-2000:])
                continue
            before, peak, nbytes = map(int, out.stdout.split())
            print(f"{cls:14s} {f:5d} {nbytes / 1e6:9.1f} {(peak - before) / 1e6:16.1f} {(peak - before) / nbytes:23.2f} "
                  f"{f * f * 8 / 1e6:9.1f}M")


def cold_start():
    from service_helpers import free_port, wait_http

    print("\n== 6. a server started with an empty kernel cache (NUMBA_CACHE_DIR)")
    import httpx

    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, NUMBA_CACHE_DIR=str(Path(tmp) / "numba"))
        port = free_port()
        t0 = time.perf_counter()
        server = subprocess.Popen([str(REPO / ".venv" / "bin" / "qshape"), "serve", "--data-dir", str(Path(tmp) / "data"),
                                   "--port", str(port)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            base = f"http://127.0.0.1:{port}"
            wait_http(f"{base}/healthz", proc=server)
            while httpx.get(f"{base}/readyz").status_code != 200:
                time.sleep(0.5)
            print(f"/readyz ready after {time.perf_counter() - t0:.1f} s")
            data = (DATASETS / "horse-gallop.npz").read_bytes()
            ds = httpx.post(f"{base}/v1/datasets", files={"file": ("h.npz", data)}, timeout=60).json()
            fits = []
            for _ in range(2):
                job = httpx.post(f"{base}/v1/jobs", json={"dataset_id": ds["id"], "method": "splocs", "n_components": 20,
                                                          "params": {"n_iter": 5}}).json()
                while httpx.get(f"{base}/v1/jobs/{job['id']}").json()["state"] not in ("succeeded", "failed"):
                    time.sleep(0.2)
                result = httpx.get(f"{base}/v1/jobs/{job['id']}/artifacts/result.json").json()
                fits.append(result["timings"]["fit_seconds"])
            print(f"splocs K = 20, 5 iterations: first job fit {fits[0]:.2f} s, second {fits[1]:.2f} s, "
                  f"first / second = {fits[0] / fits[1]:.2f}")
        finally:
            server.terminate()
            server.wait(30)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cold", action="store_true", help="also measure a cold start (compiles the kernels, ~3 min)")
    parser.add_argument("--only", type=int, nargs="*", help="run only these sections (1-6)")
    args = parser.parse_args()
    sections = {1: cross_validation, 2: embedded_job, 3: lambda: qpca_over_pca(args.repeats), 4: under_load, 5: memory,
                6: cold_start}
    chosen = args.only or [1, 2, 3, 4, 5] + ([6] if args.cold else [])
    print(f"QSHAPE_FIT_THREADS={os.environ.get('QSHAPE_FIT_THREADS', '1 (default)')}, {os.cpu_count()} cores")
    for number in chosen:
        sections[number]()


if __name__ == "__main__":
    main()
