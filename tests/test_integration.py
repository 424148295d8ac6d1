"""Integration: the API with a real Redis broker and real `celery` worker subprocesses.

The whole module runs twice, with the records in SQLite and in a throwaway PostgreSQL database.
It covers upload -> job -> poll -> download for qpca (artifacts equal to `qshape decompose`'s),
duplicate deliveries, a worker killed with SIGKILL in the middle of a job (the job is delivered
again and finishes exactly once), a job accepted while the broker was down (published later by
the reaper), a restart of the API with every record intact, and tenant isolation.

Needs Redis (``$QSHAPE_TEST_REDIS_URL``, default redis://127.0.0.1:6379/13; keys under a random prefix) and
PostgreSQL (``$QSHAPE_TEST_POSTGRES_URL``); skips without them, except under CI=true.
"""

from __future__ import annotations

import secrets
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from service_helpers import (
    REPO, Stack, clean_env, decompose_locally, heavy_sequence, mid_job, npz_bytes, small_sequence, wait_for_job, without_timings,
)

LEASE = 2.0


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def stack(request, tmp_path_factory, redis_url):
    import redis

    data_dir = tmp_path_factory.mktemp(f"stack-{request.param}")
    prefix = f"qshape-test-{secrets.token_hex(4)}:"  # every broker key of this run: other runs may share the Redis
    env = clean_env(
        QSHAPE_DATA_DIR=data_dir, QSHAPE_BROKER_URL=redis_url, QSHAPE_BROKER_KEY_PREFIX=prefix,
        QSHAPE_LEASE_SECONDS=LEASE, QSHAPE_VISIBILITY_TIMEOUT=3, QSHAPE_PROGRESS_INTERVAL=0, QSHAPE_LOG_LEVEL="INFO",
        QSHAPE_LOG_FORMAT="json",
    )
    if request.param == "postgresql":
        env["QSHAPE_DATABASE_URL"] = request.getfixturevalue("throwaway_postgres")()
    st = Stack(env, data_dir)
    st.start_worker()
    yield st
    st.stop_all()
    r = redis.Redis.from_url(redis_url)
    for key in r.scan_iter(match=f"{prefix}*"):
        r.delete(key)


def test_upload_job_poll_download_qpca(stack, tmp_path):
    seq = small_sequence(3)
    data = npz_bytes(*seq)
    with stack.client() as c:
        assert c.get("/readyz").json() == {"status": "ready", "mode": "distributed",
                                           "checks": {"database": "ok", "broker": "ok", "store": "ok"}}
        d = c.post("/v1/datasets", files={"file": ("seq.npz", data)}).json()
        r = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 5, "folds": 4})
        assert r.status_code == 202
        job = wait_for_job(c.get, r.json()["id"], timeout=60)
        assert job["state"] == "succeeded", job
        result = c.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()
        weights = c.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content
    local, local_weights = decompose_locally(tmp_path, data, "seq.npz", ["--method", "qpca", "-k", "5", "--folds", "4"])
    assert without_timings(result) == without_timings(local) and weights == local_weights
    assert len(stack.events("job_finished", job["id"])) == 1


def test_duplicate_deliveries_run_a_job_once(stack):
    second = stack.start_worker()
    try:
        v, f = heavy_sequence(3000, 40)
        with stack.client() as c:
            d = c.post("/v1/datasets", files={"file": ("mid.npz", npz_bytes(v, f))}).json()
            job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 6, "folds": 8}).json()
            runtime = c.app.state.services.runtime
            assert runtime.dispatch(job["id"]) and runtime.dispatch(job["id"])  # as if redelivered twice
            done = wait_for_job(c.get, job["id"], timeout=60)
        assert done["state"] == "succeeded" and done["attempts"] == 1
        # the two extra messages (and any redelivery of a message held past the visibility timeout),
        # which a worker may take after the job has finished
        deadline = time.monotonic() + 20
        while len(stack.events("job_skipped", job["id"])) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.5)
        assert len(stack.events("job_started", job["id"])) == 1
        assert len(stack.events("job_finished", job["id"])) == 1
        skipped = stack.events("job_skipped", job["id"])
        # (a delivery whose job runs or ran takes the next queued job; there is none here)
        reasons = ("no job is queued",)
        assert len(skipped) >= 2 and all(s["reason"] in reasons for s in skipped), [s["reason"] for s in skipped]
    finally:
        stack.kill(second, signal.SIGTERM)


def test_worker_killed_mid_job_is_redelivered_and_finishes_once(stack):
    v, f = heavy_sequence(4000, 40)
    with stack.client() as c:
        d = c.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 8, "folds": 12}).json()
        wait_for_job(c.get, job["id"], where=mid_job, timeout=60, interval=0.02)
        victims = [w for w in stack.workers if w.poll() is None]
        for w in victims:
            stack.kill(w)  # SIGKILL: no warm shutdown, no ack, no chance to clean up
        mid = c.get(f"/v1/jobs/{job['id']}").json()
        assert mid["state"] == "running" and mid["attempts"] == 1
        stack.start_worker(via="celery")  # a fresh worker, started with Celery's own command line
        done = wait_for_job(c.get, job["id"], timeout=90, interval=0.2)
    assert done["state"] == "succeeded", done
    assert done["attempts"] == 2
    started = stack.events("job_started", job["id"])
    assert [s["attempt"] for s in started] == [1, 2]
    assert len(stack.events("job_finished", job["id"])) == 1
    published = sorted(p.name for p in (stack.settings.resolved_store_dir / "jobs" / job["id"]).iterdir())
    assert published == ["a2"]
    assert not [p for p in (stack.settings.resolved_store_dir / "tmp").iterdir() if job["id"] in p.name and "a2" in p.name]


def test_job_accepted_while_the_broker_is_down_runs_later(stack):
    seq = small_sequence(4)
    with stack.client(broker_url="redis://127.0.0.1:1/0") as down:
        assert down.get("/readyz").status_code == 503
        d = down.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(*seq))}).json()
        r = down.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3})
        assert r.status_code == 202 and r.json()["state"] == "queued"
    with stack.client() as c:  # nothing was published: the workers' reaper publishes it
        done = wait_for_job(c.get, r.json()["id"], timeout=60, interval=0.2)
    assert done["state"] == "succeeded"
    assert len(stack.events("job_redispatched", done["id"])) == 1


def test_api_restart_keeps_every_record(stack):
    seq = small_sequence(5)
    with stack.client() as c:
        d = c.post("/v1/datasets", files={"file": ("keep.npz", npz_bytes(*seq))}).json()
        ok = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 3}).json()
        still = c.post("/v1/datasets", files={"file": ("still.npz", npz_bytes(np.repeat(seq[0][:1], 4, axis=0), seq[1]))})
        # frames that do not move: a job that fails in the worker, as only the data can tell
        bad = c.post("/v1/jobs", json={"dataset_id": still.json()["id"], "method": "splocs", "n_components": 2}).json()
        wait_for_job(c.get, ok["id"]), wait_for_job(c.get, bad["id"])
        before = {"datasets": c.get("/v1/datasets").json(), "jobs": c.get("/v1/jobs").json(),
                  "result": c.get(f"/v1/jobs/{ok['id']}/artifacts/result.json").content}
    with stack.client() as c:
        after = {"datasets": c.get("/v1/datasets").json(), "jobs": c.get("/v1/jobs").json(),
                 "result": c.get(f"/v1/jobs/{ok['id']}/artifacts/result.json").content}
        assert c.get(f"/v1/jobs/{bad['id']}").json()["state"] == "failed"
    assert after == before


def test_tenant_isolation(stack):
    keys = {}
    for tenant in ("alice", "bob"):
        proc = subprocess.run([sys.executable, "-m", "service.cli", "keys", "create", "--tenant", tenant], env=stack.env,
                              capture_output=True, text=True, check=True, cwd=REPO)
        keys[tenant] = {"Authorization": f"Bearer {proc.stdout.strip()}"}
    with stack.client() as c:
        a, b = keys["alice"], keys["bob"]
        assert c.get("/v1/datasets").status_code == 401
        d = c.post("/v1/datasets", files={"file": ("a.npz", npz_bytes(*small_sequence(6)))}, headers=a).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "qpca", "n_components": 2}, headers=a).json()
        assert wait_for_job(lambda url: c.get(url, headers=a), job["id"])["state"] == "succeeded"
        for url in (f"/v1/datasets/{d['id']}", f"/v1/jobs/{job['id']}", f"/v1/jobs/{job['id']}/artifacts/result.json"):
            assert c.get(url, headers=b).status_code == 404
            assert c.get(url, headers=a).status_code == 200
        assert c.post(f"/v1/jobs/{job['id']}/cancel", headers=b).status_code == 404
        assert c.get("/v1/jobs", headers=b).json()["items"] == [] and c.get("/v1/datasets", headers=b).json()["items"] == []
        assert [j["id"] for j in c.get("/v1/jobs", headers=a).json()["items"]] == [job["id"]]


def test_queued_jobs_survive_a_broker_that_lost_its_messages(stack, redis_url):
    """Redis restarted without persistence: every broker key of this stack is gone, and with them
    the queued jobs' messages. The next worker's reaper sees the queue empty and publishes them
    again within seconds (one lease), not after redispatch_seconds (600 s)."""
    import redis

    stack.stop_all()  # no worker takes the message before it is lost
    seq = small_sequence(5)
    key = subprocess.run([sys.executable, "-m", "service.cli", "keys", "create", "--tenant", "carol"], env=stack.env,
                         capture_output=True, text=True, check=True, cwd=REPO).stdout.strip()
    auth = {"Authorization": f"Bearer {key}"}  # keys may exist already (tenant isolation): use one
    with stack.client() as c:
        d = c.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(*seq))}, headers=auth).json()
        job = c.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3}, headers=auth).json()
        r = redis.Redis.from_url(redis_url)
        lost = [key for key in r.scan_iter(match=f"{stack.settings.broker_key_prefix}*")]
        assert lost  # the message (and the queue's binding) were there
        for key in lost:
            r.delete(key)
        t0 = time.monotonic()
        stack.start_worker()
        done = wait_for_job(lambda url: c.get(url, headers=auth), job["id"], timeout=60, interval=0.2)
    assert done["state"] == "succeeded" and time.monotonic() - t0 < 30, done
    assert len(stack.events("job_redispatched", job["id"])) >= 1
