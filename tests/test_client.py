"""The `qshape` client commands against a running embedded server, as a user runs them.

The server is `qshape serve --data-dir TMP --port P` in a subprocess (no QSHAPE_* variable but
its own), and every command is a `qshape ...` subprocess with ``QSHAPE_SERVER`` set: upload,
submit with --wait (the progress bar), status, download of every artifact, encode (the training
frames give the job's own weights and last train_erms), decode (frames -> encode -> decode ->
frames within the reported E_RMS, as .npz and .glb), the same locally on the downloaded
model.npz, readable 4xx errors (exit 2) and retries with backoff against a port where nothing
listens (exit 1, in bounded time); then the listings `qshape datasets` and `qshape jobs` (every
page, the filters), `qshape cancel` and `qshape delete`, and their errors.
"""

from __future__ import annotations

import io
import json
import re
import signal
import subprocess
import time

import numpy as np
import pytest

from qcore.gltf_read import read_basis_frames
from qcore.metrics import e_rms
from qcore.shape_space import ShapeSpace
from service.client import ClientError, ProgressBar, QShapeClient
from service_helpers import REPO, Server, clean_env, free_port, heavy_sequence, npz_bytes, qshape_command, small_sequence

PROGRESS_LINE = re.compile(r"^\[[#.]{30}\] +\d+\.\d% (queued|running|succeeded|failed|cancelled) +\S+")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("client")
    s = Server(root / "data", env=clean_env(QSHAPE_PROGRESS_INTERVAL=0)).wait()
    yield s
    s.stop(signal.SIGKILL)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The training sequence, new frames of the same mesh, and frames of another mesh."""
    d = tmp_path_factory.mktemp("files")
    v, f = small_sequence(3, frames=16, n=30)
    rng = np.random.default_rng(9)
    new = (v[:5] + 0.05 * rng.standard_normal(v[:5].shape)).astype(np.float32)
    other_v, other_f = small_sequence(1, frames=4, n=31)
    paths = {"train": d / "train.npz", "new": d / "new.npz", "other": d / "other.npz"}
    paths["train"].write_bytes(npz_bytes(v, f))
    paths["new"].write_bytes(npz_bytes(new, f))
    paths["other"].write_bytes(npz_bytes(other_v, other_f))
    return {"dir": d, "v": v, "f": f, "new_v": new, **paths}


def qshape(server, *args, env_extra=None, timeout=60) -> subprocess.CompletedProcess:
    env = clean_env(QSHAPE_SERVER=server.url if server is not None else "", **(env_extra or {}))
    return subprocess.run(qshape_command(*map(str, args)), env=env, capture_output=True, text=True, timeout=timeout, cwd=REPO)


def ok(proc: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert proc.returncode == 0, f"exit {proc.returncode}\nstdout: {proc.stdout}\nstderr: {proc.stderr}"
    return proc


def summary(proc) -> dict:
    return json.loads(ok(proc).stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def job(server, files):
    """`qshape upload`, then `qshape submit --wait` of a mass-weighted qpca."""
    up = ok(qshape(server, "upload", files["train"]))
    dataset_id = up.stdout.strip()
    # no folds: with folds, result.json's train_erms is the mean over the folds' fits, not the full fit's
    sub = ok(qshape(server, "submit", dataset_id, "--method", "qpca", "-k", "4", "--mass", "first", "--center", "mass",
                    "--wait", "--interval", "0.05"))
    job_id = sub.stdout.strip()
    return {"dataset": dataset_id, "id": job_id, "upload": up, "submit": sub}


def test_upload_and_submit_wait_follow_the_job(server, job, files):
    assert re.fullmatch(r"ds_[0-9a-f]+", job["dataset"])
    assert "16 frames, 30 vertices, 28 triangles" in job["upload"].stderr
    d = server.get(f"/v1/datasets/{job['dataset']}").json()
    assert (d["n_frames"], d["n_vertices"], d["filename"]) == (16, 30, "train.npz")

    assert re.fullmatch(r"job_[0-9a-f]+", job["id"])
    lines = [line for line in job["submit"].stderr.splitlines() if line.startswith("[")]
    assert lines and all(PROGRESS_LINE.match(line) for line in lines), job["submit"].stderr
    assert lines[-1].startswith("[" + "#" * 30 + "] 100.0% succeeded")
    assert f"job {job['id']} succeeded" in job["submit"].stderr
    record = server.get(f"/v1/jobs/{job['id']}").json()
    assert record["state"] == "succeeded"
    if record["timings"]["run_seconds"] > 0.5:  # polled every 0.05 s: a job this long was seen running
        assert any(" running " in line for line in lines)  # the stages of a running job
    assert record["spec"]["params"]["mass"] == "first" and record["spec"]["params"]["center"] == "mass"


def test_progress_bar_names_stage_iteration_and_fold():
    out = io.StringIO()
    bar = ProgressBar(out)
    for state, stage, fraction, it in [("queued", "queued", 0, None), ("running", "optimize", 0.2, 3), ("running", "optimize", 0.2, 3),
                                       ("running", "evaluation", 0.6, 2), ("succeeded", "done", 1.0, None)]:
        bar({"state": state, "progress": {"stage": stage, "fraction": fraction, "iteration": it}})
    lines = out.getvalue().splitlines()
    assert len(lines) == 4  # an unchanged poll writes nothing
    assert "20.0% running   optimize (iteration 3)" in lines[1]
    assert "60.0% running   evaluation (fold 2)" in lines[2]
    assert lines[3].startswith("[" + "#" * 30 + "] 100.0% succeeded done")


def test_status_and_download_every_artifact(server, job, files):
    shown = ok(qshape(server, "status", job["id"])).stdout
    assert job["id"] in shown and "succeeded" in shown and "model.npz" in shown
    as_json = json.loads(ok(qshape(server, "status", job["id"], "--json")).stdout)
    assert as_json == server.get(f"/v1/jobs/{job['id']}").json()
    assert job["id"] in ok(qshape(server, "status")).stdout  # the latest jobs

    out = files["dir"] / "artifacts"
    got = ok(qshape(server, "download", job["id"], "--out", out))
    listing = server.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]
    names = {a["name"] for a in listing}
    assert names >= {"result.json", "weights.npy", "model.npz", "basis.glb", "basis.compact.glb"}
    assert {p.name for p in out.iterdir()} == names  # nothing else (no .part files)
    assert got.stdout.split() == [str(out / n) for n in sorted(names)]
    for name in names:
        assert (out / name).read_bytes() == server.get(f"/v1/jobs/{job['id']}/artifacts/{name}").content, name
    one = files["dir"] / "one"
    ok(qshape(server, "download", job["id"], "result.json", "--out", one))
    assert [p.name for p in one.iterdir()] == ["result.json"]


@pytest.fixture(scope="module")
def downloaded(server, job, files):
    out = files["dir"] / "job"
    ok(qshape(server, "download", job["id"], "--out", out))
    return {"dir": out, "result": json.loads((out / "result.json").read_text()), "weights": np.load(out / "weights.npy"),
            "space": ShapeSpace.load(out / "model.npz")}


def test_encode_training_frames_gives_the_jobs_weights_and_error(server, job, files, downloaded):
    w_out = files["dir"] / "train-weights.npy"
    s = summary(qshape(server, "encode", job["id"], files["train"], "--out", w_out))
    result = downloaded["result"]
    assert (s["job"], s["method"], s["n_frames"], s["n_components"], s["quaternion"]) == (job["id"], "qpca", 16, 4, True)
    np.testing.assert_allclose(np.load(w_out), downloaded["weights"], rtol=1e-6, atol=1e-6)
    assert s["e_rms"] == pytest.approx(result["error_curves"]["train_erms"][-1], rel=1e-9)
    assert s["compression_ratio"] == pytest.approx(result["compression"]["basis"]["ratio"])
    assert s["raw_bytes"] == 16 * 30 * 3 * 4 and s["out"] == [str(w_out), str(w_out.with_name("train-weights.centroids.npy"))]


def test_decode_round_trip_within_the_reported_error(server, job, files, downloaded):
    d = files["dir"]
    enc = summary(qshape(server, "encode", job["id"], files["new"], "--out", d / "new.npy"))
    assert enc["n_frames"] == 5 and enc["weights_shape"] == [5, 4, 4] and enc["e_rms"] > 0
    assert np.load(d / "new.centroids.npy").shape == (5, 3)
    dec = qshape(server, "decode", job["id"], d / "new.npy", "--out", d / "back.npz")
    s = summary(dec)
    assert "using the centroids in" in dec.stderr and s["n_frames"] == 5 and s["compression_ratio"] == enc["compression_ratio"]
    with np.load(d / "back.npz") as z:
        back, faces = z["vertices"], z["faces"]
    np.testing.assert_array_equal(faces, files["f"])
    masses = downloaded["space"].masses
    assert masses is not None  # a mass-weighted job: E_RMS is mass-weighted
    assert e_rms(files["new_v"], back, masses) == pytest.approx(enc["e_rms"], rel=1e-5)

    s = summary(qshape(server, "decode", job["id"], d / "new.npy", "--out", d / "back.glb", "--fps", "30"))
    assert s["format"] == "glb"
    np.testing.assert_allclose(read_basis_frames(d / "back.glb"), back, atol=1e-4)

    # the library: the same answer, arrays in and out
    with QShapeClient(server.url) as qs:
        got = qs.encode(job["id"], files["new_v"], files["f"])
        lib = qs.decode(job["id"], got["weights"], got["centroids"])
    assert got["e_rms_all"] == pytest.approx(enc["e_rms"]) and got["compression_ratio"] == enc["compression_ratio"]
    with np.load(io.BytesIO(lib["content"])) as z:
        np.testing.assert_allclose(z["vertices"], back, atol=1e-5)


def test_local_encode_and_decode_on_a_downloaded_model(server, job, files, downloaded):
    d, model = files["dir"], downloaded["dir"] / "model.npz"
    remote = summary(qshape(server, "encode", job["id"], files["new"]))
    local = summary(qshape(None, "encode", "--model", model, files["new"], "--out", d / "local.npz"))
    assert local["model"] == str(model)
    for key in ("n_frames", "n_components", "weights_shape", "e_rms", "compression_ratio", "raw_bytes", "compressed_bytes"):
        assert local[key] == pytest.approx(remote[key], rel=1e-12), key
    with np.load(d / "local.npz") as z:
        assert set(z.files) == {"weights", "centroids"}
    s = summary(qshape(None, "decode", "--model", model, d / "local.npz", "--out", d / "local-back.npz"))
    assert (s["n_frames"], s["n_vertices"], s["format"]) == (5, 30, "npz")
    with np.load(d / "local-back.npz") as z:
        back = z["vertices"]
    assert e_rms(files["new_v"], back, downloaded["space"].masses) == pytest.approx(local["e_rms"], rel=1e-5)
    ok(qshape(None, "decode", "--model", model, d / "local.npz", "--out", d / "local-back.glb"))
    np.testing.assert_allclose(read_basis_frames(d / "local-back.glb"), back, atol=1e-4)
    # local input errors: exit 2 with the reason
    bad = qshape(None, "encode", "--model", model, files["other"])
    assert bad.returncode == 2 and "vertex count mismatch" in bad.stderr and bad.stderr.startswith("qshape: error: ")
    bad = qshape(None, "decode", "--model", d / "missing.npz", d / "local.npz", "--out", d / "x.npz")
    assert bad.returncode == 2 and "missing.npz: no such file" in bad.stderr


def test_4xx_errors_are_readable_and_exit_2(server, job, files):
    r = qshape(server, "status", job["id"], env_extra={"QSHAPE_API_KEY": "qsk_not_a_key"})
    assert r.returncode == 2 and r.stderr.startswith("qshape: error: authorization: unknown or revoked API key"), r.stderr
    r = qshape(server, "status", job["id"], "--api-key", "qsk_not_a_key")
    assert r.returncode == 2 and "unknown or revoked API key" in r.stderr
    unknown = "job_" + "0" * 24
    r = qshape(server, "status", unknown)
    assert r.returncode == 2 and r.stderr.strip() == f"qshape: error: job {unknown} not found"
    r = qshape(server, "download", unknown)
    assert r.returncode == 2 and f"job {unknown} not found" in r.stderr
    r = qshape(server, "status", "job_0")
    assert r.returncode == 2 and "job_id: String should match pattern" in r.stderr, r.stderr
    r = qshape(server, "encode", job["id"], files["other"])
    assert r.returncode == 2 and "vertex count mismatch: the frames have 31 vertices; the job's mesh has 30" in r.stderr
    np.save(files["dir"] / "wrong.npy", np.zeros((3, 5)))
    r = qshape(server, "decode", job["id"], files["dir"] / "wrong.npy", "--out", files["dir"] / "never.npz")
    assert r.returncode == 2 and "weights: qpca weights must have shape (frames, 4, 4), got (3, 5)" in r.stderr
    assert not (files["dir"] / "never.npz").exists()
    r = qshape(server, "submit", job["dataset"], "--method", "pca", "-k", "2", "--sparsity", "1")
    assert r.returncode == 2 and "--sparsity: parameters of the sparse methods, not of pca" in r.stderr
    r = qshape(server, "submit", "ds_" + "0" * 24, "--method", "pca", "-k", "2")
    assert r.returncode == 2 and f"dataset_id: no dataset ds_{'0' * 24}" in r.stderr


def test_an_unreachable_server_is_retried_with_backoff_then_exit_1(tmp_path):
    url = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    t0 = time.monotonic()
    r = subprocess.run(qshape_command("status", "job_0", "--server", url, "--retries", "2"), env=clean_env(),
                       capture_output=True, text=True, timeout=60, cwd=REPO)
    elapsed = time.monotonic() - t0
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert lines[-1] == f"qshape: error: cannot reach {url} after 3 attempts (cannot connect: Connection refused)"
    assert [re.search(r"retrying in (\S+) s", line).group(1) for line in lines[:-1]] == ["0.5", "1"]
    assert 1.5 <= elapsed < 15
    # the environment variable is the default server; the library raises the same error
    r = subprocess.run(qshape_command("upload", tmp_path / "none.npz"), env=clean_env(QSHAPE_SERVER=url), capture_output=True,
                       text=True, timeout=60, cwd=REPO)
    assert r.returncode == 2 and "none.npz: no such file" in r.stderr
    with QShapeClient(url, retries=1, backoff=0.01) as qs, pytest.raises(ClientError) as err:
        qs.status("job_0")
    assert err.value.unreachable and err.value.exit_code == 1 and "after 2 attempts" in str(err.value)


def _mock(handler, **kw) -> QShapeClient:
    import httpx

    return QShapeClient("http://qshape.test", transport=httpx.MockTransport(handler), backoff=0.001, **kw)


def test_retry_policy_resends_only_what_is_safe():
    import httpx

    calls = []

    def flaky(request):
        calls.append(request.method)
        if len(calls) <= 2:
            raise httpx.ConnectError("Connection refused", request=request)
        return httpx.Response(200, json={"id": "job_1", "state": "queued"})

    retried = []
    with _mock(flaky, on_retry=lambda message, delay: retried.append(delay)) as qs:
        assert qs.status("job_1")["id"] == "job_1"  # connection failures: retried with doubling waits
    assert calls == ["GET"] * 3 and retried == [0.001, 0.002]

    calls.clear()

    def timeout(request):
        calls.append(request.method)
        raise httpx.ReadTimeout("timed out", request=request)

    with _mock(timeout) as qs, pytest.raises(ClientError) as err:
        qs.submit("ds_1", "pca", n_components=2)  # the server may have created the job: not sent again
    assert calls == ["POST"] and "may or may not have acted" in str(err.value) and err.value.exit_code == 1

    answers = iter([httpx.Response(503, headers={"Retry-After": "0"}, json={"detail": "the database is unavailable"}),
                    httpx.Response(202, json={"id": "job_2", "state": "queued"})])
    with _mock(lambda request: next(answers)) as qs:
        assert qs.submit("ds_1", "pca", n_components=2)["id"] == "job_2"  # 503: the server did nothing

    def refused(request):
        return httpx.Response(422, json={"detail": "n_components: must be positive", "errors": [
            {"field": "n_components", "message": "must be positive", "type": "value_error"}]})

    with _mock(refused) as qs, pytest.raises(ClientError) as err:
        qs.submit("ds_1", "pca", n_components=0)
    assert str(err.value) == "n_components: must be positive" and err.value.status == 422 and err.value.exit_code == 2
    assert err.value.errors[0]["field"] == "n_components"


# ------------------------------------------------------------------------------------------------
# datasets, jobs, cancel, delete
# ------------------------------------------------------------------------------------------------


def ids(proc) -> list[str]:
    return [line.split()[0] for line in ok(proc).stdout.splitlines()]


def api_items(server, url, **params) -> list[dict]:
    body = server.get(url, params={"limit": 1000, **params}).json()
    assert body["next_offset"] is None
    return body["items"]


def test_job_states_are_the_services():
    from service.client import STATES
    from service.db import JOB_STATES

    assert STATES == JOB_STATES


def test_datasets_lists_every_page(server, job, files):
    other = ok(qshape(server, "upload", files["other"])).stdout.strip()
    ok(qshape(server, "upload", files["new"]))
    listed = api_items(server, "/v1/datasets")
    assert len(listed) >= 3 and {job["dataset"], other} <= {d["id"] for d in listed}
    rows = ok(qshape(server, "datasets", "--page-size", "2")).stdout.splitlines()
    assert [r.split()[0] for r in rows] == [d["id"] for d in listed]  # newest first, across pages
    assert re.fullmatch(rf"{other} +4 frames +31 vertices +29 triangles  \S+Z  other\.npz", rows[1]), rows[1]  # before new.npz
    assert json.loads(ok(qshape(server, "datasets", "--json", "--page-size", "1")).stdout) == listed


def test_jobs_lists_every_page_with_the_filters(server, job, files):
    other = next(d["id"] for d in api_items(server, "/v1/datasets") if d["filename"] == "other.npz")
    pca = ok(qshape(server, "submit", other, "--method", "pca", "-k", "2", "--wait", "--quiet")).stdout.strip()
    failed = qshape(server, "submit", other, "--method", "qpca", "--target-error", "1e-12", "--wait", "--quiet")
    assert failed.returncode == 2, failed.stderr  # a target the data cannot meet fails the job
    failed = failed.stdout.strip()

    everything = [j["id"] for j in api_items(server, "/v1/jobs")]
    assert len(everything) >= 3 and everything[:2] == [failed, pca]
    rows = ok(qshape(server, "jobs", "--page-size", "1")).stdout.splitlines()
    assert [r.split()[0] for r in rows] == everything
    assert re.fullmatch(rf"{pca}  pca +K=2 +succeeded +100%  {other}", rows[1]), rows[1]
    assert ids(qshape(server, "jobs", "--limit", "2", "--offset", "1", "--page-size", "1")) == everything[1:3]
    assert ids(qshape(server, "jobs", "--state", "failed")) == [j["id"] for j in api_items(server, "/v1/jobs", state="failed")]
    assert failed in ids(qshape(server, "jobs", "--state", "failed"))
    assert ids(qshape(server, "jobs", "--dataset", other, "--state", "succeeded", "--state", "failed")) == [failed, pca]
    assert ids(qshape(server, "jobs", "--dataset", other, "--method", "pca")) == [pca]
    assert ids(qshape(server, "jobs", "--dataset", other, "--state", "running")) == []
    as_json = json.loads(ok(qshape(server, "jobs", "--dataset", other, "--json")).stdout)
    assert [(j["id"], j["state"], j["method"]) for j in as_json] == [(failed, "failed", "qpca"), (pca, "succeeded", "pca")]


def test_cancel_and_delete(server, files):
    v, f = heavy_sequence(5000, 50)
    path = files["dir"] / "heavy.npz"
    path.write_bytes(npz_bytes(v, f))
    ds = ok(qshape(server, "upload", path)).stdout.strip()
    long = ("--method", "splocs", "-k", "6", "--iterations", "1000")  # minutes: cancelled long before the end
    running = ok(qshape(server, "submit", ds, *long)).stdout.strip()
    queued = ok(qshape(server, "submit", ds, *long)).stdout.strip()  # one worker: waits behind the first

    r = qshape(server, "delete", running)
    assert r.returncode == 2 and r.stdout == "" and f"job {running} is " in r.stderr and "cancel it first" in r.stderr
    r = qshape(server, "delete", ds)
    assert r.returncode == 2 and f"dataset {ds} has queued or running jobs" in r.stderr

    c = ok(qshape(server, "cancel", queued))
    assert c.stdout.strip() == queued and f"job {queued} cancelled" in c.stderr
    c = json.loads(ok(qshape(server, "cancel", running, "--json")).stdout)
    assert (c["id"], c["state"]) == (running, "cancelled")
    assert server.get(f"/v1/jobs/{queued}").json()["state"] == "cancelled"
    r = qshape(server, "cancel", running)
    assert r.returncode == 2 and r.stderr.strip() == f"qshape: error: job {running} is already cancelled"

    d = ok(qshape(server, "delete", queued, running, ds))
    assert d.stdout.split() == [queued, running, ds] and f"deleted dataset {ds}" in d.stderr
    for job_id in (queued, running):
        assert server.get(f"/v1/jobs/{job_id}").status_code == 404
    assert ds not in ids(qshape(server, "datasets"))
    r = qshape(server, "delete", ds)
    assert r.returncode == 2 and r.stderr.strip() == f"qshape: error: dataset {ds} not found"


def test_listing_cancel_and_delete_errors(server, job):
    unknown_job, unknown_ds = "job_" + "0" * 24, "ds_" + "0" * 24
    r = qshape(server, "cancel", unknown_job)
    assert r.returncode == 2 and r.stdout == "" and r.stderr.strip() == f"qshape: error: job {unknown_job} not found"
    r = qshape(server, "delete", unknown_job)
    assert r.returncode == 2 and r.stderr.strip() == f"qshape: error: job {unknown_job} not found"
    r = qshape(server, "delete", job["id"], "nope")  # every id is checked before anything is sent
    assert r.returncode == 2 and "nope: not a job id (job_...) or a dataset id (ds_...)" in r.stderr
    assert server.get(f"/v1/jobs/{job['id']}").status_code == 200
    r = qshape(server, "delete", unknown_ds)
    assert r.returncode == 2 and r.stderr.strip() == f"qshape: error: dataset {unknown_ds} not found"
    r = qshape(server, "jobs", "--dataset", "ds_0")
    assert r.returncode == 2 and "dataset_id: String should match pattern" in r.stderr, r.stderr
    r = qshape(server, "jobs", "--state", "done")
    assert r.returncode == 2 and "invalid choice: 'done'" in r.stderr
    r = qshape(server, "datasets", env_extra={"QSHAPE_API_KEY": "qsk_not_a_key"})
    assert r.returncode == 2 and "unknown or revoked API key" in r.stderr

    down = f"http://127.0.0.1:{free_port()}"  # nothing listens there
    for command in (["datasets"], ["jobs", "--state", "queued"], ["cancel", job["id"]], ["delete", job["id"]]):
        r = qshape(None, *command, "--server", down, "--retries", "0")
        assert r.returncode == 1 and r.stdout == "", (command, r.stderr)
        assert r.stderr.strip() == f"qshape: error: cannot reach {down} after 1 attempt (cannot connect: Connection refused)"
