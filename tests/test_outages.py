"""Outages of the database and of the broker lose no job and idle none for long.

Distributed mode with real `qshape worker` subprocesses (:class:`service_helpers.Stack`):

* PostgreSQL refuses connections for 20 s (a TCP proxy in front of it is cut: open connections
  are closed, new ones refused) while a worker runs one job and others wait in the queue.  The
  worker's claims fail, its messages go back to the queue with a backoff of at most
  ``RETRY_MAX_SECONDS``; every job starts within 30 s of the database coming back and ends once.
* Redis, started by the test without persistence, is killed with SIGKILL and started again empty:
  jobs accepted while it was down (their publish failed) and a job whose message died with it are
  published again by the reaper and start within 30 s of Redis coming back.

Needs PostgreSQL (``$QSHAPE_TEST_POSTGRES_URL``), a Redis for the stack's first phase and the
``redis-server`` program; skips without them, except under CI=true.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
import threading
import time
from datetime import datetime

from sqlalchemy.engine import make_url

from service.db import utcnow
from service_helpers import Stack, clean_env, free_port, heavy_sequence, npz_bytes, small_sequence, wait_for_job
from conftest import require

RECOVERY_SECONDS = 30.0  # every queued job starts within this long of the outage's end


class CuttableProxy:
    """A TCP proxy to ``target`` that the test can cut (refuse and drop every connection) and restore."""

    def __init__(self, target: tuple[str, int]):
        self.target, self.port = target, free_port()
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self._listener: socket.socket | None = None
        self.restore()

    def restore(self) -> None:
        listener = socket.socket()
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), daemon=True).start()

    def cut(self) -> None:
        listener, self._listener = self._listener, None
        listener.shutdown(socket.SHUT_RDWR)  # wakes accept(); the port now refuses connections
        listener.close()
        with self._lock:
            for sock in self._sockets:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                sock.close()
            self._sockets.clear()

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.target, timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                self._sockets += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for sock in (src, dst):
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


class RedisServer:
    """A ``redis-server`` of the test's own, without persistence: killed, it forgets every message."""

    def __init__(self, workdir):
        self.port, self.workdir, self.proc = free_port(), workdir, None
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.start()

    def start(self) -> None:
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no", "--dir", str(self.workdir)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while True:
            try:
                socket.create_connection(("127.0.0.1", self.port), timeout=0.5).close()
                return
            except OSError:
                if time.monotonic() > deadline:
                    raise AssertionError("redis-server did not start") from None
                time.sleep(0.05)

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(timeout=10)


def _started(job: dict) -> datetime:
    return datetime.fromisoformat(job["timings"]["started_at"]).replace(tzinfo=None)


def _assert_started_soon_after(jobs: list[dict], recovered: datetime, what: str) -> None:
    after = [round((_started(j) - recovered).total_seconds(), 1) for j in jobs]
    print(f"{what}: jobs (last attempt) started {after} s after the recovery, attempts {[j['attempts'] for j in jobs]}")
    assert max(after) <= RECOVERY_SECONDS, after


def test_a_database_outage_idles_no_job(tmp_path, redis_url, throwaway_postgres):
    import secrets

    url = make_url(throwaway_postgres())
    proxy = CuttableProxy((url.host or "127.0.0.1", url.port or 5432))
    prefix = f"qshape-test-{secrets.token_hex(4)}:"
    env = clean_env(QSHAPE_DATA_DIR=tmp_path, QSHAPE_BROKER_URL=redis_url, QSHAPE_BROKER_KEY_PREFIX=prefix,
                    QSHAPE_DATABASE_URL=url.set(host="127.0.0.1", port=proxy.port).render_as_string(hide_password=False),
                    QSHAPE_LEASE_SECONDS=2, QSHAPE_VISIBILITY_TIMEOUT=3, QSHAPE_PROGRESS_INTERVAL=0,
                    QSHAPE_LOG_LEVEL="INFO", QSHAPE_LOG_FORMAT="json")
    stack = Stack(env, tmp_path)
    try:
        with stack.client() as c:
            stack.start_worker()
            v, f = heavy_sequence(3000, 40)
            heavy = c.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()["id"]
            light = c.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(1)))}).json()["id"]
            first = c.post("/v1/jobs", json={"dataset_id": heavy, "method": "qpca", "n_components": 6, "folds": 8}).json()
            waiting = [c.post("/v1/jobs", json={"dataset_id": light, "method": "pca", "n_components": 2}).json()
                       for _ in range(3)]
            wait_for_job(c.get, first["id"], where=lambda j: j["state"] == "running", timeout=60, interval=0.05)
            assert all(c.get(f"/v1/jobs/{j['id']}").json()["state"] == "queued" for j in waiting)
            proxy.cut()
            time.sleep(20)
            proxy.restore()
            recovered = utcnow()
            jobs = [wait_for_job(c.get, j["id"], timeout=90, interval=0.2) for j in [first, *waiting]]
    finally:
        stack.stop_all()
        proxy.cut()
    assert all(j["state"] == "succeeded" for j in jobs), jobs
    _assert_started_soon_after(jobs, recovered, "PostgreSQL refused connections for 20 s")
    for job in jobs:
        assert len(stack.events("job_finished", job["id"])) == 1


def test_a_broker_killed_and_restarted_empty_idles_no_job(tmp_path):
    require(shutil.which("redis-server") is not None, "redis-server is not installed (apt-get install redis-server)")
    redis = RedisServer(tmp_path)
    env = clean_env(QSHAPE_DATA_DIR=tmp_path / "data", QSHAPE_BROKER_URL=redis.url, QSHAPE_LEASE_SECONDS=2,
                    QSHAPE_VISIBILITY_TIMEOUT=3, QSHAPE_PROGRESS_INTERVAL=0, QSHAPE_LOG_LEVEL="INFO",
                    QSHAPE_LOG_FORMAT="json")
    (tmp_path / "data").mkdir()
    stack = Stack(env, tmp_path / "data")
    body = {"method": "pca", "n_components": 2}
    try:
        with stack.client() as c:
            ds = c.post("/v1/datasets", files={"file": ("s.npz", npz_bytes(*small_sequence(2)))}).json()["id"]
            # 1. a worker runs throughout; Redis dies; jobs are accepted while it is down (no message)
            stack.start_worker()
            redis.kill()
            during = [c.post("/v1/jobs", json={**body, "dataset_id": ds}) for _ in range(2)]
            assert all(r.status_code == 202 and r.json()["state"] == "queued" for r in during)
            time.sleep(5)
            redis.start()
            recovered = utcnow()
            jobs = [wait_for_job(c.get, r.json()["id"], timeout=60, interval=0.2) for r in during]
            assert all(j["state"] == "succeeded" for j in jobs), jobs
            _assert_started_soon_after(jobs, recovered, "Redis killed for 5 s, jobs accepted meanwhile")
            # 2. no worker; a job's message is in Redis when Redis dies; Redis and a worker come back
            stack.stop_all()
            lost = c.post("/v1/jobs", json={**body, "dataset_id": ds}).json()
            redis.kill()
            redis.start()
            recovered = utcnow()
            stack.start_worker()
            job = wait_for_job(c.get, lost["id"], timeout=60, interval=0.2)
            assert job["state"] == "succeeded", job
            _assert_started_soon_after([job], recovered, "Redis killed and restarted empty, message lost")
    finally:
        stack.stop_all()
        redis.kill()
    for each in [*jobs, job]:
        assert len(stack.events("job_finished", each["id"])) == 1
