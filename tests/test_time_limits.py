"""Job time limits (QSHAPE_JOB_SOFT_TIME_LIMIT, QSHAPE_JOB_TIME_LIMIT): a job that runs past the soft
limit fails with "exceeded the time limit of N s", keeps no artifacts and is not run again; a
process killed at the hard limit has its job failed the same way; the Celery task carries both."""

from __future__ import annotations

import time

import pytest

from service import lifecycle
from service.db import Job, Tenant, new_id
from service.settings import Settings, SettingsError
from service_helpers import heavy_sequence, local_client, npz_bytes, small_sequence, wait_for_job


def test_the_limits_come_from_the_settings_and_the_hard_one_exceeds_the_soft_one():
    s = Settings.from_env({})
    assert (s.job_soft_time_limit, s.resolved_job_time_limit) == (3600.0, 3660.0)
    s = Settings.from_env({"QSHAPE_JOB_SOFT_TIME_LIMIT": "30", "QSHAPE_JOB_TIME_LIMIT": "45"})
    assert (s.job_soft_time_limit, s.resolved_job_time_limit) == (30.0, 45.0)
    with pytest.raises(SettingsError, match="QSHAPE_JOB_TIME_LIMIT .* must exceed QSHAPE_JOB_SOFT_TIME_LIMIT"):
        Settings.from_env({"QSHAPE_JOB_SOFT_TIME_LIMIT": "30", "QSHAPE_JOB_TIME_LIMIT": "30"})
    with pytest.raises(SettingsError, match="QSHAPE_JOB_SOFT_TIME_LIMIT"):
        Settings.from_env({"QSHAPE_JOB_SOFT_TIME_LIMIT": "0"})


def test_the_celery_task_has_the_limits_and_is_acknowledged_at_a_timeout(tmp_path):
    from worker.celery_app import JobRequest, make_celery

    app = make_celery(Settings(data_dir=tmp_path, job_soft_time_limit=20, job_time_limit=25))
    task = app.tasks["qshape.run_job"]
    assert (task.soft_time_limit, task.time_limit) == (20, 25)
    assert task.acks_late and task.reject_on_worker_lost and task.acks_on_timeout
    assert task.Request is JobRequest


def slow_decompose(sequence, spec, out, progress, name=None, figures=True):
    """A job that reports progress every 50 ms for 30 s, having written part of its artifacts."""
    out.mkdir(parents=True)
    (out / "weights.npy").write_bytes(b"partial")
    for i in range(600):
        progress("fit", i / 600, i)
        time.sleep(0.05)
    raise AssertionError("the time limit did not stop the job")


def test_a_job_past_the_soft_limit_fails_cleanly_and_is_not_run_again(tmp_path, monkeypatch):
    """Embedded mode (the solo pool, where Celery enforces no limit): the job's progress calls do."""
    import worker.tasks
    from service.app import create_app

    settings = Settings(data_dir=tmp_path, lease_seconds=1.0, progress_interval=0.0, job_soft_time_limit=5.0)
    with local_client(create_app(settings)) as client:
        svc = client.app.state.services
        ds = client.post("/v1/datasets", files={"file": ("small.npz", npz_bytes(*small_sequence(3)))}).json()
        monkeypatch.setattr(worker.tasks, "decompose", slow_decompose)
        job = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()
        done = wait_for_job(client.get, job["id"], timeout=60)
        assert done["state"] == "failed" and done["error"] == "exceeded the time limit of 5 s", done
        assert 5.0 <= done["timings"]["run_seconds"] < 10.0
        assert done["artifacts"] == [] and done["attempts"] == 1
        assert not (svc.store.root / "jobs" / job["id"]).exists()
        assert not [p for p in svc.store.tmp.iterdir() if job["id"] in p.name]  # its staging folder is gone
        time.sleep(2.5)  # a few reaper passes (every half lease): the job stays failed, never claimed again
        again = client.get(f"/v1/jobs/{job['id']}").json()
        assert (again["state"], again["attempts"], again["error"]) == ("failed", 1, done["error"])
        monkeypatch.undo()  # the worker goes on with the next job, a real one of about 1.5 s
        quick = client.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()
        finished = wait_for_job(client.get, quick["id"], timeout=60)
        assert finished["state"] == "succeeded", finished


def test_the_job_of_a_process_killed_at_the_hard_limit_fails(tmp_path):
    """What the worker's main process does when the pool kills a child at QSHAPE_JOB_TIME_LIMIT."""
    from worker.tasks import Runtime

    runtime = Runtime(Settings(data_dir=tmp_path, job_soft_time_limit=10, job_time_limit=12))
    runtime.db.upgrade()
    runtime.store.ensure()
    job_id = new_id("job")
    with runtime.db.session() as s:
        s.add(Tenant(id="t", name="t"))
        s.flush()
        s.add(Job(id=job_id, tenant_id="t", dataset_id="ds", method="pca", spec={}, state="queued", attempt=0))
        s.commit()
    claim, _ = lifecycle.claim(runtime.db, job_id, "node@host/4242", lease_seconds=30, max_attempts=3)
    staging = runtime.store.staging_dir(job_id, claim.attempt)
    staging.mkdir(parents=True)
    (staging / "weights.npy").write_bytes(b"partial")

    runtime.fail_killed("node@host/4243")  # another process: nothing to do
    assert lifecycle.state_of(runtime.db, job_id) == "running"
    runtime.fail_killed("node@host/4242")
    with runtime.db.session() as s:
        job = s.get(Job, job_id)
        assert (job.state, job.error) == ("failed", "exceeded the time limit of 12 s")
    assert not staging.exists()
    assert lifecycle.reap(runtime.db, 0.0, 3, 0.0) == []  # not published again
    runtime.db.dispose()


def test_a_prefork_worker_fails_a_job_past_the_soft_limit(tmp_path, redis_url):
    """`qshape worker` (Celery's prefork pool, where Celery's own soft limit applies too)."""
    import secrets

    import redis

    from service_helpers import Stack, clean_env

    prefix = f"qshape-test-{secrets.token_hex(4)}:"
    env = clean_env(QSHAPE_DATA_DIR=tmp_path, QSHAPE_BROKER_URL=redis_url, QSHAPE_BROKER_KEY_PREFIX=prefix,
                    QSHAPE_LEASE_SECONDS=1, QSHAPE_PROGRESS_INTERVAL=0, QSHAPE_LOG_FORMAT="json",
                    QSHAPE_JOB_SOFT_TIME_LIMIT=1, QSHAPE_JOB_TIME_LIMIT=30)
    stack = Stack(env, tmp_path)
    stack.start_worker()
    try:
        v, f = heavy_sequence(5000, 50)
        with stack.client() as c:
            heavy = c.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()
            # a few seconds: at least three times the limit
            job = c.post("/v1/jobs", json={"dataset_id": heavy["id"], "method": "splocs", "n_components": 6, "folds": 10}).json()
            done = wait_for_job(c.get, job["id"], timeout=90)
            assert done["state"] == "failed" and done["error"] == "exceeded the time limit of 1 s", done
            time.sleep(2.0)  # reaper passes: not run again
            again = c.get(f"/v1/jobs/{job['id']}").json()
            assert (again["state"], again["attempts"], done["artifacts"]) == ("failed", 1, [])
        assert len(stack.events("job_finished", job["id"])) == 1
    finally:
        stack.stop_all()
        r = redis.Redis.from_url(redis_url)
        for key in r.scan_iter(match=f"{prefix}*"):
            r.delete(key)
