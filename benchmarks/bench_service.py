"""Service figures on loopback: job latency, status-poll latency under load, upload throughput.

Starts `qshape serve` (embedded: in-process worker on SQLite; and, when Redis answers, distributed:
Redis broker plus one `qshape worker`) in a temporary data dir, then measures with plain HTTP:

1. a small qpca job from POST to `succeeded`, split into queueing (created -> started) and
   computing (started -> finished), from the job's own timings; median and p90 over N jobs;
2. p50 and p99 of `GET /v1/jobs/{id}` with 50 concurrent clients while a heavier job runs;
3. the upload throughput of a 200 MB .npz and the API process's peak RSS during it (VmHWM of a
   server started fresh for it, against its RSS before the upload).

    .venv/bin/python benchmarks/bench_service.py [--jobs 20] [--upload-mb 200] [--mode embedded|distributed|both]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from qcore.synthetic import articulated_tube_with_n_vertices  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def quantile(values, q):
    return float(np.quantile(np.asarray(values), q)) if values else float("nan")


class Stack:
    """`qshape serve` (and, distributed, one `qshape worker`) as subprocesses in a fresh data dir."""

    def __init__(self, mode: str, redis_url: str | None):
        self.dir = Path(tempfile.mkdtemp(prefix=f"qshape-bench-{mode}-"))
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("QSHAPE_")}
        self.env.update(PYTHONPATH=str(REPO), QSHAPE_LOG_LEVEL="WARNING")
        if mode == "distributed":
            self.env.update(QSHAPE_BROKER_URL=redis_url, QSHAPE_BROKER_KEY_PREFIX=f"bench-{os.getpid()}:")
        cmd = [sys.executable, "-m", "service.cli"]
        logs = open(self.dir / "serve.log", "wb")
        self.procs = [subprocess.Popen([*cmd, "serve", "--data-dir", str(self.dir), "--port", str(self.port)], env=self.env,
                                       stdout=logs, stderr=subprocess.STDOUT, start_new_session=True)]
        if mode == "distributed":
            wlog = open(self.dir / "worker.log", "wb")
            self.procs.append(subprocess.Popen([*cmd, "worker", "--concurrency", "1", "--data-dir", str(self.dir)], env=self.env,
                                               stdout=wlog, stderr=subprocess.STDOUT, start_new_session=True))
        self.http = httpx.Client(base_url=self.url, timeout=120)
        deadline = time.monotonic() + 60
        while True:
            try:
                if self.http.get("/readyz").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit(f"server did not become ready; see {self.dir}/serve.log")
            time.sleep(0.1)
        if mode == "distributed":  # the worker is ready when a job runs
            self.run_job(self.upload_array(*small_sequence()), 2)

    @property
    def api_pid(self) -> int:
        return self.procs[0].pid

    def upload_array(self, vertices, faces) -> str:
        path = self.dir / f"in-{time.monotonic_ns()}.npz"
        np.savez(path, vertices=vertices, faces=faces)
        return self.upload(path)["id"]

    def upload(self, path: Path) -> dict:
        with open(path, "rb") as fh:
            r = self.http.post("/v1/datasets", files={"file": (path.name, fh)})
        r.raise_for_status()
        return r.json()

    def run_job(self, dataset_id: str, k: int, poll: float = 0.002, **extra) -> tuple[float, dict]:
        t0 = time.perf_counter()
        r = self.http.post("/v1/jobs", json={"dataset_id": dataset_id, "method": "qpca", "n_components": k, **extra})
        r.raise_for_status()
        job_id = r.json()["id"]
        while True:
            job = self.http.get(f"/v1/jobs/{job_id}").json()
            if job["state"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(poll)
        elapsed = time.perf_counter() - t0
        if job["state"] != "succeeded":
            raise SystemExit(f"job {job_id} ended {job['state']}: {job['error']}")
        return elapsed, job

    def close(self):
        self.http.close()
        for p in self.procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


def small_sequence(n: int = 1000, frames: int = 20):
    v, f = articulated_tube_with_n_vertices(n, frames, seed=3)
    return v.astype(np.float32), f


def job_latency(stack: Stack, jobs: int) -> dict:
    ds = stack.upload_array(*small_sequence())
    stack.run_job(ds, 5)  # warm-up
    totals, queued, computed = [], [], []
    for _ in range(jobs):
        elapsed, job = stack.run_job(ds, 5)
        totals.append(elapsed)
        queued.append(job["timings"]["queue_seconds"])
        computed.append(job["timings"]["run_seconds"])
    return {"total": totals, "queue": queued, "compute": computed}


async def _poll(url: str, job_id: str, clients: int, per_client: int) -> list[float]:
    """``clients`` keep-alive connections, each sending ``per_client`` sequential GETs of the job.

    A minimal HTTP/1.1 client on asyncio streams, so that on a small machine the load generator
    costs far less CPU than the server it measures (httpx costs several ms per request).
    """
    host, port = url.split("//")[1].split(":")
    request = f"GET /v1/jobs/{job_id} HTTP/1.1\r\nHost: {host}\r\nAccept: application/json\r\n\r\n".encode()
    latencies: list[float] = []

    async def one():
        reader, writer = await asyncio.open_connection(host, int(port))
        try:
            for _ in range(per_client):
                t0 = time.perf_counter()
                writer.write(request)
                head = await reader.readuntil(b"\r\n\r\n")
                status = int(head.split(b" ", 2)[1])
                length = int(next(line.split(b":", 1)[1] for line in head.split(b"\r\n") if line.lower().startswith(b"content-length:")))
                await reader.readexactly(length)
                latencies.append(time.perf_counter() - t0)
                if status != 200:
                    raise SystemExit(f"poll answered {status}")
        finally:
            writer.close()

    await asyncio.gather(*(one() for _ in range(clients)))
    return latencies


def poll_latency(stack: Stack, clients: int, per_client: int) -> dict:
    v, f = articulated_tube_with_n_vertices(8000, 60, seed=4)
    ds = stack.upload_array(v.astype(np.float32), f)
    r = stack.http.post("/v1/jobs", json={"dataset_id": ds, "method": "qpca", "n_components": 10, "folds": 30})
    job_id = r.json()["id"]
    while stack.http.get(f"/v1/jobs/{job_id}").json()["state"] != "running":
        time.sleep(0.01)
    t0 = time.perf_counter()
    latencies = asyncio.run(_poll(stack.url, job_id, clients, per_client))
    wall = time.perf_counter() - t0
    state = stack.http.get(f"/v1/jobs/{job_id}").json()["state"]
    stack.http.post(f"/v1/jobs/{job_id}/cancel")
    return {"latencies": latencies, "wall": wall, "state_during": state}


def rss_kb(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def upload_throughput(mode: str, redis_url, megabytes: int) -> dict:
    frames = 400
    n = int(megabytes * 1e6 / (frames * 3 * 4))
    v, f = articulated_tube_with_n_vertices(n, frames, seed=5)
    stack = Stack(mode, redis_url)
    try:
        path = stack.dir / "big.npz"
        np.savez(path, vertices=v.astype(np.float32), faces=f)
        del v
        size = path.stat().st_size
        before = rss_kb(stack.api_pid, "VmRSS")
        t0 = time.perf_counter()
        d = stack.upload(path)
        seconds = time.perf_counter() - t0
        peak = rss_kb(stack.api_pid, "VmHWM")
        return {"bytes": size, "seconds": seconds, "rss_before_kb": before, "peak_kb": peak, "frames": d["n_frames"],
                "vertices": d["n_vertices"]}
    finally:
        stack.close()


def report(mode: str, lat: dict, poll: dict, up: dict, clients: int) -> dict:
    ms = lambda x: round(1000 * x, 1)  # noqa: E731
    print(f"\n== {mode} mode ==")
    print(f"small qpca job (1000 vertices, 20 frames, K=5), POST -> succeeded over {len(lat['total'])} jobs:")
    for key, label in (("total", "end to end (client)"), ("queue", "queueing (created -> started)"),
                       ("compute", "computing (started -> finished)")):
        print(f"  {label:<34} median {ms(statistics.median(lat[key])):>7} ms   p90 {ms(quantile(lat[key], 0.9)):>7} ms")
    lats = poll["latencies"]
    print(f"status polls, {clients} concurrent clients, {len(lats)} requests while a job was {poll['state_during']}:")
    print(f"  p50 {ms(quantile(lats, 0.5))} ms   p99 {ms(quantile(lats, 0.99))} ms   {len(lats) / poll['wall']:.0f} requests/s")
    mb = up["bytes"] / 1e6
    print(f"upload of a {mb:.0f} MB .npz ({up['frames']} frames x {up['vertices']} vertices):")
    print(f"  {up['seconds']:.2f} s = {mb / up['seconds']:.0f} MB/s (stream to disk, validate, store)")
    print(f"  API RSS {up['rss_before_kb'] / 1024:.0f} MiB before, peak {up['peak_kb'] / 1024:.0f} MiB during"
          f" (the validated arrays are {up['frames'] * up['vertices'] * 12 / 2**20:.0f} MiB)")
    return {"mode": mode, "job_latency_s": {k: {"median": statistics.median(v), "p90": quantile(v, 0.9)} for k, v in lat.items()},
            "poll_s": {"p50": quantile(lats, 0.5), "p99": quantile(lats, 0.99), "requests": len(lats), "clients": clients},
            "upload": up}


def redis_available(url: str) -> bool:
    try:
        import redis

        redis.Redis.from_url(url, socket_connect_timeout=1).ping()
        return True
    except Exception:
        return False


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--jobs", type=int, default=20, help="small jobs for the latency figure")
    p.add_argument("--clients", type=int, default=50)
    p.add_argument("--polls", type=int, default=40, help="requests per client")
    p.add_argument("--upload-mb", type=int, default=200)
    p.add_argument("--mode", choices=["embedded", "distributed", "both"], default="both")
    p.add_argument("--redis", default="redis://127.0.0.1:6379/14")
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    modes = ["embedded", "distributed"] if args.mode == "both" else [args.mode]
    if "distributed" in modes and not redis_available(args.redis):
        print(f"Redis is not reachable at {args.redis}: distributed mode skipped")
        modes.remove("distributed")
    print(f"qshape service on loopback, {os.cpu_count()} CPUs")
    figures = []
    for mode in modes:
        stack = Stack(mode, args.redis)
        try:
            lat = job_latency(stack, args.jobs)
            poll = poll_latency(stack, args.clients, args.polls)
        finally:
            stack.close()
        up = upload_throughput(mode, args.redis, args.upload_mb)
        figures.append(report(mode, lat, poll, up, args.clients))
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
