"""Helpers shared by the service tests (tests/api, test_integration, test_embedded)."""

from __future__ import annotations

import io
import json
import os
import signal
import socket
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np

REPO = Path(__file__).resolve().parents[1]
TERMINAL = ("succeeded", "failed", "cancelled")


def small_sequence(seed: int = 0, frames: int = 16, n: int = 30):
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((n, 3))
    vertices = (base + 0.2 * rng.standard_normal((frames, n, 3))).astype(np.float32)
    faces = np.array([[i, i + 1, i + 2] for i in range(n - 2)], dtype=np.int64)
    return vertices, faces


def npz_bytes(vertices, faces, **extra) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, vertices=vertices, faces=faces, **extra)
    return buf.getvalue()


def heavy_sequence(n: int, frames: int, seed: int = 1):
    """A larger articulated sequence (float32) whose cross-validated QPCA takes seconds."""
    from qcore.synthetic import articulated_tube_with_n_vertices

    v, f = articulated_tube_with_n_vertices(n, frames, seed=seed)
    return v.astype(np.float32), f


def zip_bytes(members: dict, compression=zipfile.ZIP_DEFLATED) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=compression) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def obj_text(vertices, faces) -> bytes:
    lines = [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in np.asarray(vertices, dtype=float)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces)]
    return ("\n".join(lines) + "\n").encode()


def glb_bytes(vertices, faces) -> bytes:
    """A GLB whose base POSITION is frame 0 and whose morph targets are the other frames' displacements."""
    import pygltflib

    v = np.asarray(vertices, dtype="<f4")
    blob = bytearray()
    views, accessors = [], []

    def add(array, kind, ctype, minmax=False):
        while len(blob) % 4:
            blob.append(0)
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=array.nbytes))
        blob.extend(array.tobytes())
        acc = pygltflib.Accessor(bufferView=len(views) - 1, componentType=ctype, count=len(array) if kind != "SCALAR" else array.size,
                                 type=kind)
        if minmax:
            acc.min, acc.max = array.min(axis=0).tolist(), array.max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    position = add(v[0], "VEC3", pygltflib.FLOAT, minmax=True)
    targets = [pygltflib.Attributes(POSITION=add((v[k] - v[0]).astype("<f4"), "VEC3", pygltflib.FLOAT, minmax=True))
               for k in range(1, len(v))]
    indices = add(np.asarray(faces, dtype="<u4").ravel(), "SCALAR", pygltflib.UNSIGNED_INT)
    prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=position), indices=indices, targets=targets)
    mesh = pygltflib.Mesh(primitives=[prim], weights=[0.0] * len(targets))
    gltf = pygltflib.GLTF2(scene=0, scenes=[pygltflib.Scene(nodes=[0])], nodes=[pygltflib.Node(mesh=0)], meshes=[mesh],
                           accessors=accessors, bufferViews=views, buffers=[pygltflib.Buffer(byteLength=len(blob))])
    gltf.set_binary_blob(bytes(blob))
    return b"".join(gltf.save_to_bytes())


def without_timings(result: dict) -> dict:
    return {k: v for k, v in result.items() if k != "timings"}


def decompose_locally(tmp: Path, data: bytes, filename: str, args: list[str]) -> tuple[dict, bytes]:
    """Run `qshape decompose` on ``data`` and return (result.json, weights.npy bytes)."""
    from service.cli import main

    src = tmp / filename
    src.write_bytes(data)
    out = tmp / f"decompose-{time.monotonic_ns()}"
    assert main(["decompose", str(src), *args, "--out", str(out), "--quiet"]) == 0
    return json.loads((out / "result.json").read_text()), (out / "weights.npy").read_bytes()


def mid_job(job: dict) -> bool:
    """A job well inside its run: past the fit, before its artifacts are written (the evaluation,
    or the rate-distortion table, which takes longest; progress writes are throttled, so a short
    stage may never be seen)."""
    return job["state"] == "running" and job["progress"]["stage"] in ("evaluation", "rate_distortion")


def wait_for_job(get, job_id: str, states=TERMINAL, timeout: float = 60.0, interval: float = 0.05, where=None) -> dict:
    """Poll ``get(url) -> response`` until the job is in ``states`` (or ``where(job)`` holds)."""
    deadline = time.monotonic() + timeout
    job = None
    while time.monotonic() < deadline:
        job = get(f"/v1/jobs/{job_id}").json()
        if (where(job) if where else job["state"] in states):
            return job
        time.sleep(interval)
    raise AssertionError(f"job {job_id} not in {states} after {timeout}s: {job}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def clean_env(**extra) -> dict:
    """The environment without any QSHAPE_* variable (a fresh machine), plus ``extra``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("QSHAPE_")}
    env["PYTHONPATH"] = str(REPO)
    env.setdefault("OPENBLAS_NUM_THREADS", "1")  # steadier job times on a small, shared machine
    env.update({k: str(v) for k, v in extra.items()})
    return env


def qshape_command(*args) -> list[str]:
    return [sys.executable, "-m", "service.cli", *args]


def wait_http(url: str, timeout: float = 30.0, proc=None) -> None:
    import httpx

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"server exited with {proc.returncode}")
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise AssertionError(f"{url} did not answer in {timeout}s")


class Server:
    """`qshape serve --data-dir DIR --port P` in a subprocess (its own session), as a user starts it."""

    def __init__(self, data_dir: Path, *extra: str, env: dict | None = None, cwd: Path = REPO):
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = data_dir.parent / f"serve-{self.port}.log"
        self.env = env or clean_env()
        cmd = qshape_command("serve", "--data-dir", str(data_dir), "--port", str(self.port), *extra)
        with open(self.log, "wb") as fh:
            self.proc = subprocess.Popen(cmd, env=self.env, stdout=fh, stderr=subprocess.STDOUT, cwd=cwd, start_new_session=True)
        self.http = httpx.Client(base_url=self.url, timeout=30)

    def wait(self):
        wait_http(self.url + "/readyz", proc=self.proc)
        return self

    def get(self, url, **kw):
        return self.http.get(url, **kw)

    def stop(self, sig=signal.SIGTERM, timeout=30) -> float:
        t0 = time.monotonic()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)
            self.proc.wait(timeout=timeout)
        self.http.close()
        return time.monotonic() - t0

    def text(self) -> str:
        return self.log.read_text(errors="replace")


def local_client(app):
    """A TestClient that talks to ``app`` as a program on the same machine does: to 127.0.0.1,
    from 127.0.0.1 (the request guard and /metrics look at both)."""
    from fastapi.testclient import TestClient

    return TestClient(app, base_url="http://127.0.0.1", client=("127.0.0.1", 50000))


class Stack:
    """Settings shared by the in-process API and the worker subprocesses, and those workers."""

    def __init__(self, env: dict, data_dir: Path):
        from service.settings import Settings

        self.env, self.data_dir = env, data_dir
        self.settings = Settings.from_env(env)
        self.workers: list[subprocess.Popen] = []
        self.logs: list[Path] = []

    def start_worker(self, via: str = "qshape") -> subprocess.Popen:
        log = self.data_dir / f"worker-{len(self.logs)}.log"
        if via == "qshape":
            cmd = [sys.executable, "-m", "service.cli", "worker", "--concurrency", "1"]
        else:  # Celery's own command line on the module app
            cmd = [sys.executable, "-m", "celery", "-A", "worker.celery_app", "worker", "--queues", self.settings.queue,
                   "--concurrency", "1", "--without-gossip", "--without-mingle", "--hostname", f"celery-{len(self.logs)}@%h"]
        fh = open(log, "wb")
        proc = subprocess.Popen(cmd, env=self.env, stdout=fh, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        fh.close()
        self.workers.append(proc)
        self.logs.append(log)
        deadline = time.monotonic() + 30
        while b" ready." not in log.read_bytes():
            if proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError(f"worker did not start: {log.read_text()[-3000:]}")
            time.sleep(0.1)
        return proc

    def kill(self, proc: subprocess.Popen, sig=signal.SIGKILL) -> None:
        """Signal the worker's whole process group (the Celery parent and its pool children)."""
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            pass
        proc.wait(timeout=30)

    def stop_all(self) -> None:
        for proc in self.workers:
            if proc.poll() is None:
                self.kill(proc, signal.SIGTERM)

    def events(self, name: str, job_id: str) -> list[dict]:
        out = []
        for log in self.logs:
            for line in log.read_text(errors="replace").splitlines():
                if line.startswith("{"):
                    try:
                        rec = json.loads(line)
                    except ValueError:
                        continue
                    if rec.get("message") == name and rec.get("job_id") == job_id:
                        out.append(rec)
        return out

    def client(self, **overrides):
        settings = self.settings.model_copy(update=overrides) if overrides else self.settings
        from service.app import create_app

        return local_client(create_app(settings))
