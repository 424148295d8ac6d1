"""Jobs over HTTP: validation naming the field, the life cycle (progress, cancellation, failure,
deletion), artifacts equal to `qshape decompose`'s, Idempotency-Key and reuse.

Through the real ASGI app in embedded mode (in-process worker, SQLite, local store);
the fixtures are in tests/api/conftest.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from service_helpers import (
    decompose_locally,
    heavy_sequence,
    npz_bytes,
    small_sequence,
    wait_for_job,
    without_timings,
)
from sqlalchemy import func, select

from qcore.methods import METHODS, method_parameters
from service.db import Job
from service.schemas import METHOD_PARAMS, TOP_LEVEL_PARAMS

from .api_support import error_fields, upload


def test_method_table_matches_qcore():
    """One entry per qcore method; its model plus the top-level fields are exactly the estimator's parameters."""
    assert set(METHOD_PARAMS) == set(METHODS)
    for method, model in METHOD_PARAMS.items():
        accepted = set(method_parameters(method))
        assert set(model.model_fields) | (set(TOP_LEVEL_PARAMS) & accepted) == accepted, method


@pytest.mark.parametrize("method", ["pca", "qpca"])
def test_job_end_to_end_matches_qshape_decompose(client, dataset, seq, tmp_path, method):
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": method, "n_components": 4, "folds": 4,
                                      "mass": True, "center": "mass", "params": {"solver": "snapshots"}})
    assert r.status_code == 202, r.text
    job = r.json()
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert job["state"] in ("queued", "running") and job["progress"]["fraction"] <= 1
    done = wait_for_job(client.get, job["id"])
    assert done["state"] == "succeeded", done
    assert done["progress"] == {"fraction": 1.0, "stage": "done", "iteration": None}
    assert done["attempts"] == 1 and done["n_components"] == 4 and done["error"] is None
    t = done["timings"]
    assert t["queue_seconds"] >= 0 and t["run_seconds"] > 0 and t["finished_at"] >= t["started_at"] >= t["created_at"]
    figures = {"error_curves.png", "variance.png", "rate_distortion.png", "components.png"}
    assert set(done["artifacts"]) >= {"result.json", "weights.npy", "model.npz", "basis.glb"} | figures
    listing = client.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]
    assert {a["name"] for a in listing} == set(done["artifacts"])
    assert {a["name"] for a in listing if a["media_type"] == "image/png"} == figures
    result = client.get(f"/v1/jobs/{job['id']}/artifacts/result.json")
    assert result.headers["content-type"].startswith("application/json")
    assert result.headers["content-disposition"].startswith("attachment")
    for name in sorted(figures):  # the figures open in a browser: image/png, inline
        png = client.get(f"/v1/jobs/{job['id']}/artifacts/{name}")
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG\r\n\x1a\n"), name
        assert png.headers["content-type"] == "image/png"
        assert png.headers["content-disposition"].startswith("inline") and name in png.headers["content-disposition"]
    assert result.json()["dataset_name"] == "seq"  # the uploaded file's name, in the figures' titles
    weights = client.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content
    local, local_weights = decompose_locally(tmp_path, npz_bytes(*seq), "seq.npz",
                                             ["--method", method, "-k", "4", "--folds", "4", "--mass", "--center", "mass",
                                              "--solver", "snapshots"])
    assert without_timings(result.json()) == without_timings(local)
    assert weights == local_weights


def test_figures_are_drawn_when_first_asked_for(client, svc, dataset, tmp_path):
    """A job succeeds without drawing its figures; it lists them, draws one on its first download
    (the bytes qcore.plots draws from the stored artifacts) and keeps it, and draws the rest when
    the artifacts are listed.  A job whose result.json names no figures (an earlier version's,
    which drew its own) draws none; an attempt deleted meanwhile is not recreated."""
    import io

    from qcore.plots import figure_names, write_figure
    from qcore.shape_space import ShapeSpace

    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca",
                                                                  "n_components": 3}).json()["id"])
    assert done["state"] == "succeeded", done
    (folder,) = (svc.store.root / "jobs" / done["id"]).glob("a*")
    figures = ["error_curves.png", "variance.png", "rate_distortion.png", "components.png"]
    assert figure_names("pca") == figures and figure_names("splocs")[1] == "convergence.png"

    def drawn():
        return sorted(p.name for p in folder.glob("*.png"))

    assert drawn() == [] and set(figures) <= set(done["artifacts"])
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    assert result["figures"] == figures and "plots_seconds" not in result["timings"]

    r = client.get(f"/v1/jobs/{done['id']}/artifacts/components.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and drawn() == ["components.png"]
    space = ShapeSpace.load(io.BytesIO(client.get(f"/v1/jobs/{done['id']}/artifacts/model.npz").content))
    weights = np.load(io.BytesIO(client.get(f"/v1/jobs/{done['id']}/artifacts/weights.npy").content))
    assert r.content == write_figure("components.png", result, tmp_path, space=space, weights=weights).read_bytes()
    kept = (folder / "components.png").stat().st_mtime_ns
    assert client.get(f"/v1/jobs/{done['id']}/artifacts/components.png").content == r.content
    assert (folder / "components.png").stat().st_mtime_ns == kept  # drawn once
    listing = client.get(f"/v1/jobs/{done['id']}/artifacts").json()["items"]
    assert drawn() == sorted(figures) and {a["name"] for a in listing} == set(done["artifacts"])
    assert all(a["size_bytes"] > 0 for a in listing)

    # an earlier version's job: its result.json names no figures, so a missing one is a 404
    (folder / "variance.png").unlink()
    (folder / "result.json").write_text(json.dumps({k: v for k, v in result.items() if k != "figures"}))
    r = client.get(f"/v1/jobs/{done['id']}/artifacts/variance.png")
    assert r.status_code == 404 and "no artifact 'variance.png'" in r.json()["detail"] and drawn() != sorted(figures)
    with pytest.raises(FileNotFoundError):
        svc.store.add_artifact(f"jobs/{done['id']}/a9", "variance.png", b"x")
    assert not (svc.store.root / "jobs" / done["id"] / "a9").exists()


def test_figures_are_drawn_once_and_never_into_a_deleted_job(client, svc, dataset, monkeypatch):
    """Eight requests at once for a job's undrawn figures draw each figure once; a 404 names the
    undrawn figures among what is available; a job deleted while a figure is added -- before the
    add (its folder gone) or after it (the record gone, the file left behind by the deletion's
    sweep of the folder) -- answers 404 and keeps no folder."""
    import threading

    from service import figures as figures_module
    from service import retention

    def job():
        done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca",
                                                                      "n_components": 2}).json()["id"])
        assert done["state"] == "succeeded", done
        return done["id"]

    drawn = []
    real_write = figures_module.write_figure
    monkeypatch.setattr(figures_module, "write_figure", lambda name, *a, **k: drawn.append(name) or real_write(name, *a, **k))
    job_id = job()
    answers = []
    paths = [f"/v1/jobs/{job_id}/artifacts"] * 4 + [f"/v1/jobs/{job_id}/artifacts/{n}" for n in
                                                    ("error_curves.png", "variance.png", "components.png", "components.png")]
    threads = [threading.Thread(target=lambda p=p: answers.append(client.get(p).status_code)) for p in paths]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert answers == [200] * 8 and sorted(drawn) == sorted(figures_module.figure_names("pca")), (answers, drawn)
    r = client.get(f"/v1/jobs/{job_id}/artifacts/nothing.png")
    assert r.status_code == 404 and "components.png" in r.json()["detail"]

    real_add = type(svc.store).add_artifact
    for when in ("before", "after"):
        job_id = job()
        (folder,) = (svc.store.root / "jobs" / job_id).glob("a*")
        assert "variance.png" in client.get(f"/v1/jobs/{job_id}/artifacts/result.json").json()["figures"]

        def add(self, relative, name, data, when=when, job_id=job_id):
            if when == "before":
                retention.delete_job(svc.db, svc.store, job_id)
                return real_add(self, relative, name, data)
            real_add(self, relative, name, data)
            with svc.db.session() as s:  # the record gone, the folder not yet (or a file the sweep missed)
                s.delete(s.get(Job, job_id))
                s.commit()

        monkeypatch.setattr(type(svc.store), "add_artifact", add)
        r = client.get(f"/v1/jobs/{job_id}/artifacts/variance.png")
        monkeypatch.setattr(type(svc.store), "add_artifact", real_add)
        assert r.status_code == 404 and "not found" in r.json()["detail"], (when, r.text)
        assert not folder.exists() and not (svc.store.root / "jobs" / job_id).exists(), when


@pytest.mark.parametrize("method, params, flags", [
    ("qsplocs", {"n_iter": 2, "sparsity": 2.0}, ["--iterations", "2", "--sparsity", "2.0"]),
    ("splocs_combined", {"n_iter": 1, "laplacian": 2.0, "init": "random"}, ["--iterations", "1", "--laplacian", "2.0", "--init", "random"]),
])
def test_sparse_job_matches_qshape_decompose(client, tmp_path, method, params, flags):
    from qcore.synthetic import planted_deformations

    v, f, _ = planted_deformations(12, regions=2, support_radius=0.3, seed=1)
    data = npz_bytes(v.astype(np.float32), f)
    d = upload(client, "planted.npz", data).json()
    r = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": method, "n_components": 2, "seed": 3, "params": params})
    assert r.status_code == 202, r.text
    done = wait_for_job(client.get, r.json()["id"], timeout=120)
    assert done["state"] == "succeeded", done
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    weights = client.get(f"/v1/jobs/{done['id']}/artifacts/weights.npy").content
    local, local_weights = decompose_locally(tmp_path, data, "planted.npz", ["--method", method, "-k", "2", "--seed", "3", *flags])
    assert without_timings(result) == without_timings(local) and weights == local_weights
    assert result["history"] and "e_sparsity" in result and result["params"]["random_state"] == 3


def test_jobs_choose_k_by_target_error_or_max_bytes(client, dataset):
    """pca/qpca jobs pick K from their rate-distortion table; a target the data cannot meet fails the job, saying
    the best it allows."""
    first = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca",
                                                                   "n_components": 8}).json()["id"])
    table = client.get(f"/v1/jobs/{first['id']}/artifacts/result.json").json()["rate_distortion"]
    target = table[2]["train_erms"] * 1.0001
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "target_error": target})
    assert r.status_code == 202, r.text
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "succeeded" and done["n_components"] <= 3 and done["spec"]["target_error"] == target
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    assert result["selection"]["components"] == done["n_components"] and "basis.quaternion.glb" in done["artifacts"]
    budget = table[4]["bytes"]["compact_glb"]
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca",
                                                                  "max_bytes": budget}).json()["id"])
    assert done["state"] == "succeeded" and done["n_components"] >= 4
    assert len(client.get(f"/v1/jobs/{done['id']}/artifacts/basis.compact.glb").content) <= budget
    own = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()["rate_distortion"]
    assert all(e["bytes"]["compact_glb"] > budget for e in own[done["n_components"]:])  # the largest K that fits
    failed = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca",
                                                                    "target_error": 1e-30, "folds": 2}).json()["id"])
    assert failed["state"] == "failed" and "below the best the data allows" in failed["error"]


def test_energy_job_and_list_filters(client, dataset):
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "energy": 0.9})
    assert r.status_code == 202
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "succeeded" and done["spec"]["energy"] == 0.9
    ids = [j["id"] for j in client.get("/v1/jobs", params={"state": "succeeded", "method": "qpca"}).json()["items"]]
    assert done["id"] in ids
    assert done["id"] not in [j["id"] for j in client.get("/v1/jobs", params={"state": ["failed", "cancelled"]}).json()["items"]]
    assert done["id"] not in [j["id"] for j in client.get("/v1/jobs", params={"method": "pca"}).json()["items"]]
    assert done["id"] in [j["id"] for j in client.get("/v1/jobs", params={"dataset_id": dataset["id"]}).json()["items"]]
    page = client.get("/v1/jobs", params={"limit": 1}).json()
    assert len(page["items"]) == 1 and page["next_offset"] == 1
    assert client.get("/v1/jobs", params={"state": "sleeping"}).status_code == 422
    assert client.get("/v1/jobs", params={"limit": 0}).status_code == 422


BAD_JOBS = [
    ({"method": "nope"}, "method", "unknown method 'nope'"),
    ({"method": "splocs", "n_components": None, "energy": 0.5}, "energy", "needs a number of components"),
    ({"method": "splocs", "mass": True}, "mass", "does not take mass"),
    ({"method": "splocs", "center": "none"}, "center", "does not take center"),
    ({"method": "splocs", "params": {"laplacian": 1.0}}, "params.laplacian", "unknown parameter 'laplacian' for method splocs"),
    ({"method": "splocs_lap", "params": {"laplacian": -1}}, "params.laplacian", ""),
    ({"method": "qsplocs", "params": {"d_min": 0.7}}, "params.d_min", "d_min must be smaller than d_max"),
    ({"method": "qsplocs_combined", "params": {"init": "zeros"}}, "params.init", "greedy"),
    ({"method": "splocs", "params": {"n_iter": -1}}, "params.n_iter", "greater than or equal to 0"),
    ({"method": "splocs", "params": {"solver": "auto"}}, "params.solver", "unknown parameter 'solver' for method splocs"),
    ({"method": None}, "method", "choose one of"),
    ({"method": "qpca", "n_components": None}, "n_components", "exactly one"),
    ({"method": "qpca", "energy": 0.5}, "n_components", "exactly one"),
    ({"method": "qpca", "n_components": 0}, "n_components", "greater than or equal to 1"),
    ({"method": "qpca", "n_components": "four"}, "n_components", "integer"),
    ({"method": "qpca", "n_components": None, "energy": 1.5}, "energy", "less than or equal to 1"),
    ({"method": "qpca", "folds": 1}, "folds", "greater than or equal to 2"),
    ({"method": "qpca", "folds": 17}, "folds", "number of frames (16)"),
    ({"method": "qpca", "mass": 16}, "mass", "outside 0..15"),
    ({"method": "qpca", "mass": "heaviest"}, "mass", ""),
    ({"method": "qpca", "center": "middle"}, "center", "centroid"),
    ({"method": "qpca", "params": {"solver": "magic"}}, "params.solver", "snapshots"),
    ({"method": "qpca", "params": {"sparsity": 2}}, "params.sparsity", "unknown parameter 'sparsity' for method qpca; allowed: solver"),
    ({"method": "qpca", "params": {"mass": "first"}}, "params.mass", "top-level field"),
    # choosing K by a target (pca/qpca)
    ({"method": "qpca", "n_components": None, "target_error": 0}, "target_error", "greater than 0"),
    ({"method": "qpca", "n_components": None, "target_error": -1e-3}, "target_error", "greater than 0"),
    ({"method": "qpca", "n_components": None, "target_error": "small"}, "target_error", "valid number"),
    ({"method": "qpca", "n_components": None, "target_error": float("nan")}, "target_error", "finite number"),
    ({"method": "qpca", "target_error": 0.1}, "target_error", "not n_components and target_error together"),
    ({"method": "pca", "n_components": None, "target_error": 0.1, "max_bytes": 10**6}, "max_bytes",
     "not target_error and max_bytes together"),
    ({"method": "pca", "n_components": None, "energy": 0.9, "max_bytes": 10**6}, "energy", "exactly one"),
    ({"method": "pca", "n_components": None, "max_bytes": 0}, "max_bytes", "greater than or equal to 1"),
    ({"method": "pca", "n_components": None, "max_bytes": 1.5}, "max_bytes", "valid integer"),
    ({"method": "pca", "n_components": None, "max_bytes": 20}, "max_bytes", "bytes that the mesh's triangles take"),
    ({"method": "splocs", "n_components": None, "target_error": 0.1}, "target_error", "nested components"),
    ({"method": "qsplocs", "n_components": None, "max_bytes": 10**6}, "max_bytes", "nested components"),
    ({"method": "qpca", "params": {"subtract_mean": "maybe"}}, "params.subtract_mean", "boolean"),
    ({"method": "qpca", "colour": "red"}, "colour", "unknown field"),
    ({"method": "qpca", "dataset_id": "ds_" + "0" * 24}, "dataset_id", "no dataset ds_000"),
    ({"method": "qpca", "dataset_id": "ds_missing"}, "dataset_id", "should match pattern"),
    ({"method": "splocs", "params": {"nonnegative_weights": "yes"}}, "params.nonnegative_weights", "boolean"),
    ({"method": "qsplocs", "params": {"nonnegative_weights": True}}, "params.nonnegative_weights", "no sign"),
    ({"method": "qpca", "params": {"align": "affine"}}, "params.align", "'none' or 'rigid'"),
    ({"method": "splocs", "params": {"align": 1}}, "params.align", "'none' or 'rigid'"),
    ({"method": "qpca", "dataset_id": "ds_a\u0000b"}, "dataset_id", "should match pattern"),
    ({"method": "qpca", "dataset_id": None}, "dataset_id", ""),
    # values of the wrong JSON type are errors, not converted
    ({"method": "qpca", "n_components": 3.0}, "n_components", "valid integer"),
    ({"method": "splocs_lap", "params": {"laplacian": True}}, "params.laplacian", ""),
    ({"method": "splocs", "params": {"sparsity": True}}, "params.sparsity", "valid number"),
    ({"method": "splocs", "params": {"n_iter": "2"}}, "params.n_iter", "valid integer"),
    ({"method": "splocs", "params": {"scale_to_box": "no"}}, "params.scale_to_box", "valid boolean"),
    ({"method": "splocs", "params": {"normalize": 0}}, "params.normalize", "valid boolean"),
    # numbers outside what the fit can represent, or than a job may run
    ({"method": "splocs", "params": {"sparsity": float("inf")}}, "params.sparsity", "finite number"),
    ({"method": "splocs", "params": {"rho": 1e-300}}, "params.rho", "greater than or equal to 0.00000001"),
    ({"method": "splocs_combined", "params": {"laplacian": 1e300}}, "params.laplacian", "less than or equal to 100000000"),
    ({"method": "splocs", "params": {"n_iter": 1001}}, "params.n_iter", "less than or equal to 1000"),
    ({"method": "splocs", "params": {"n_iter": 500, "n_admm_iter": 500}}, "params.n_admm_iter",
     "n_iter x n_admm_iter x fits (1: 1 + folds) is 250000; a job runs at most 100000 ADMM iterations"),
    ({"method": "qsplocs", "folds": 4, "params": {"n_iter": 1000, "n_admm_iter": 25}}, "params.n_admm_iter",
     "n_iter x n_admm_iter x fits (5: 1 + folds) is 125000"),
    # what the fit would reject about the dataset (16 frames), found before the job is queued
    ({"method": "splocs", "n_components": 100_000}, "n_components", "at most the number of vertices"),
    ({"method": "qsplocs", "params": {"rest_shape": 16}}, "params.rest_shape", "frame index 16 is outside -16..15"),
    ({"method": "splocs", "params": {"rest_shape": -17}}, "params.rest_shape", "frame index -17 is outside -16..15"),
    ({"method": "qpca", "n_components": 17}, "n_components", "between 1 and 16 (the largest possible rank)"),
    ({"method": "pca", "n_components": 16, "folds": 4}, "n_components", "more than the 12 training frames of a fold"),
]


@pytest.mark.parametrize("patch, field, needle", BAD_JOBS)
def test_bad_job_requests_name_the_field(client, svc, dataset, patch, field, needle):
    body = {"dataset_id": dataset["id"], "method": "qpca", "n_components": 3}
    body.update(patch)
    body = {k: v for k, v in body.items() if v is not None}
    with svc.db.session() as s:
        before = s.execute(select(func.count()).select_from(Job)).scalar_one()
    # json.dumps writes Infinity, as some clients do (httpx's json= refuses it); Python's parser reads it
    r = client.post("/v1/jobs", content=json.dumps(body), headers={"content-type": "application/json"})
    assert r.status_code == 422, r.text
    assert field in error_fields(r), r.json()
    assert needle in r.json()["detail"]
    with svc.db.session() as s:
        assert s.execute(select(func.count()).select_from(Job)).scalar_one() == before


def test_jobs_beyond_the_memory_budget_are_refused(client, svc, dataset, monkeypatch):
    """A solver or a job whose working set exceeds QSHAPE_MEMORY_BUDGET is a 422 naming the field and
    the bytes, before anything is queued."""
    monkeypatch.setenv("QSHAPE_MEMORY_BUDGET", "4K")
    with svc.db.session() as s:
        before = s.execute(select(func.count()).select_from(Job)).scalar_one()
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2,
                                      "params": {"solver": "covariance"}})
    assert r.status_code == 422 and error_fields(r) == ["params.solver"], r.text
    assert "bytes" in r.json()["detail"] and "QSHAPE_MEMORY_BUDGET" in r.json()["detail"]
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "splocs", "n_components": 2})
    assert r.status_code == 422 and error_fields(r) == ["n_components"], r.text
    with svc.db.session() as s:
        assert s.execute(select(func.count()).select_from(Job)).scalar_one() == before


@pytest.mark.parametrize("raw", [b"not json", b"[1, 2]", b"null", b"{\"method\": "])
def test_malformed_job_bodies(client, raw):
    r = client.post("/v1/jobs", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"]


def test_failing_job_records_its_error(client, seq):
    """What only the data can tell fails in the worker: frames that all equal the rest shape."""
    vertices, faces = seq
    still = np.repeat(vertices[:1], 4, axis=0)
    r = client.post("/v1/datasets", files={"file": ("still.npz", npz_bytes(still, faces))})
    assert r.status_code == 201, r.text
    r = client.post("/v1/jobs", json={"dataset_id": r.json()["id"], "method": "splocs", "n_components": 2})
    assert r.status_code == 202
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "failed" and "do not move away from the rest shape" in done["error"]
    assert done["timings"]["finished_at"] and done["artifacts"] == []
    r = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json")
    assert r.status_code == 409 and "do not move" in r.json()["detail"]


def test_unknown_ids_and_artifact_names(client, dataset):
    """A well-formed id that names nothing is a 404; a malformed one (wrong prefix or length, a NUL
    byte, a megabyte) a 422 naming the path field, before any database sees it."""
    job, ds = "job_" + "0" * 24, "ds_" + "0" * 24
    routes = [("get", "/v1/jobs/{job}"), ("post", "/v1/jobs/{job}/cancel"), ("get", "/v1/jobs/{job}/artifacts"),
              ("get", "/v1/jobs/{job}/artifacts/result.json"), ("delete", "/v1/jobs/{job}"),
              ("get", "/v1/datasets/{ds}"), ("delete", "/v1/datasets/{ds}")]
    for method, url in routes:
        r = getattr(client, method)(url.format(job=job, ds=ds))
        assert r.status_code == 404 and "not found" in r.json()["detail"], (url, r.text)
        for bad in ("0", "x%00y", "0" * 25, "a" * 5000):
            r = getattr(client, method)(url.format(job="job_" + bad, ds="ds_" + bad))
            assert r.status_code == 422 and error_fields(r)[0] in ("job_id", "dataset_id"), (url, bad, r.text)
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2})
    job = wait_for_job(client.get, r.json()["id"])
    for name, status in (("model.pkl", 404), (".hidden", 404), ("%2e%2e%2f%2e%2e%2fqshape.db", 404),
                         ("..%5cqshape.db", 422), ("a%00b", 422)):  # (plain ../ is resolved by the client)
        r = client.get(f"/v1/jobs/{job['id']}/artifacts/{name}")
        assert r.status_code == status, (name, r.text)
    assert "result.json" in client.get(f"/v1/jobs/{job['id']}/artifacts/model.pkl").json()["detail"]
    assert client.get("/v1/nothing").status_code == 404


def test_cancel_queued_and_running_jobs(client, svc):
    v, f = heavy_sequence(5000, 50)
    heavy = client.post("/v1/datasets", files={"file": ("heavy.npz", npz_bytes(v, f))}).json()
    spec = {"dataset_id": heavy["id"], "method": "qpca", "n_components": 6, "folds": 10}  # the data have rank 7
    running = client.post("/v1/jobs", json=spec).json()
    queued = client.post("/v1/jobs", json=spec).json()  # one worker: waits behind the first
    wait_for_job(client.get, running["id"], where=lambda j: j["progress"]["stage"] == "evaluation", timeout=30, interval=0.01)
    r = client.post(f"/v1/jobs/{queued['id']}/cancel")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    r = client.post(f"/v1/jobs/{running['id']}/cancel")
    assert r.status_code == 200 and r.json()["state"] == "cancelled"
    assert client.post(f"/v1/jobs/{running['id']}/cancel").status_code == 409
    # the worker stops at the job's next progress report and goes on with the next job
    after = client.post("/v1/jobs", json={**spec, "folds": None, "n_components": 2}).json()
    assert wait_for_job(client.get, after["id"], timeout=60)["state"] == "succeeded"
    for j in (running, queued):
        final = client.get(f"/v1/jobs/{j['id']}").json()
        assert final["state"] == "cancelled" and final["artifacts"] == []
        assert not (svc.store.root / "jobs" / j["id"]).exists()
        assert client.get(f"/v1/jobs/{j['id']}/artifacts").status_code == 409
    assert client.get(f"/v1/jobs/{queued['id']}").json()["attempts"] == 0  # never started


def test_delete_rules_for_jobs_and_datasets(client, svc, seq):
    d = upload(client, "del.npz", npz_bytes(*small_sequence(11))).json()  # its own bytes: it is deleted below
    job = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 2}).json()
    r = client.delete(f"/v1/datasets/{d['id']}")
    if r.status_code == 409:  # still queued or running
        assert job["id"] in r.json()["detail"]
        assert client.delete(f"/v1/jobs/{job['id']}").status_code == 409
    done = wait_for_job(client.get, job["id"])
    assert done["state"] == "succeeded"
    assert client.delete(f"/v1/datasets/{d['id']}").status_code in (204, 404)
    assert client.get(f"/v1/jobs/{job['id']}/artifacts/result.json").status_code == 200  # outlives its dataset
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert not (svc.store.root / "jobs" / job["id"]).exists()


def test_an_idempotency_key_makes_a_retry_return_the_same_job(client, svc, dataset):
    body = {"dataset_id": dataset["id"], "method": "pca", "n_components": 2, "seed": 41}
    key = {"Idempotency-Key": "retry-41"}
    first = client.post("/v1/jobs", json=body, headers=key)
    assert first.status_code == 202
    again = client.post("/v1/jobs", json={**dict(reversed(body.items()))}, headers=key)  # the same body, other key order
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert again.headers["x-qshape-earlier-job"] == "idempotency-key"
    with svc.db.session() as s:
        assert s.execute(select(func.count()).select_from(Job).where(Job.spec["seed"].as_integer() == 41)).scalar_one() == 1
    other = client.post("/v1/jobs", json={**body, "n_components": 3}, headers=key)
    assert other.status_code == 409 and other.json()["errors"][0]["field"] == "idempotency-key"
    assert first.json()["id"] in other.json()["detail"]
    assert client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "has space"}).status_code == 422
    assert client.post("/v1/jobs", json=body, headers={"Idempotency-Key": "k" * 201}).status_code == 422
    wait_for_job(client.get, first.json()["id"])


def test_reuse_answers_with_a_succeeded_job_that_ran_exactly_this(client, dataset):
    body = {"dataset_id": dataset["id"], "method": "qpca", "n_components": 2, "seed": 42}
    done = wait_for_job(client.get, client.post("/v1/jobs", json=body).json()["id"])
    assert done["state"] == "succeeded"
    same = client.post("/v1/jobs", json={**body, "reuse": True})
    assert same.status_code == 200 and same.json()["id"] == done["id"] and same.headers["x-qshape-earlier-job"] == "reuse"
    changed = client.post("/v1/jobs", json={**body, "n_components": 3, "reuse": True})
    assert changed.status_code == 202 and changed.json()["id"] != done["id"]
    fresh = client.post("/v1/jobs", json=body)  # reuse is asked for, never assumed
    assert fresh.status_code == 202 and fresh.json()["id"] != done["id"]
    for job in (changed, fresh):
        wait_for_job(client.get, job.json()["id"])


def test_head_of_an_artifact_answers_a_downloads_headers(client, dataset):
    """HEAD of an artifact: the size, type and ETag a GET answers, no body; 404 for an artifact the
    job does not have."""
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca",
                                                                  "n_components": 2}).json()["id"])
    url = f"/v1/jobs/{done['id']}/artifacts/basis.compact.glb"
    whole, head = client.get(url), client.head(url)
    assert head.status_code == 200 and head.content == b"" and int(head.headers["content-length"]) == len(whole.content)
    assert head.headers["content-type"] == "model/gltf-binary" and head.headers["etag"] == whole.headers["etag"]
    assert client.head(f"/v1/jobs/{done['id']}/artifacts/nothing.glb").status_code == 404
