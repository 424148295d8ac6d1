"""Encode and decode over HTTP: new frames into weights, weights into frames (npz and glTF), their
bad requests, and the cache of loaded models.

Through the real ASGI app in embedded mode (in-process worker, SQLite, local store);
the fixtures are in tests/api/conftest.py.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
from service_helpers import (
    npz_bytes,
    small_sequence,
    wait_for_job,
)

from .api_support import MiB, error_fields, upload


def test_encode_new_frames(client, dataset, seq):
    job = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "n_components": 4}).json()
    done = wait_for_job(client.get, job["id"])
    assert done["state"] == "succeeded"
    v, f = seq
    r = client.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("new.npz", npz_bytes(v[:3], f))})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["quaternion"] and body["n_frames"] == 3 and np.asarray(body["weights"]).shape == (3, 4, 4)
    result = client.get(f"/v1/jobs/{job['id']}/artifacts/result.json").json()
    trained = np.load(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/artifacts/weights.npy").content))
    np.testing.assert_allclose(np.asarray(body["weights"]), trained[:3], atol=1e-4)
    assert 0 <= body["e_rms_all"] < result["error_curves"]["train_erms"][0]
    r = client.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("other.npz", npz_bytes(*small_sequence(1, n=31)))})
    assert r.status_code == 422 and "vertices" in r.json()["detail"]
    g = f.copy()
    g[0] = [0, 2, 4]
    r = client.post(f"/v1/jobs/{job['id']}/encode", files={"file": ("topo.npz", npz_bytes(v[:2], g))})
    assert r.status_code == 422 and "faces" in r.json()["detail"]


def npy(array) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(array))
    return buf.getvalue()


def npy_header(shape, descr="<f8") -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


@pytest.fixture(scope="module")
def coded(app_and_client, dataset):
    """A succeeded qpca job (mass-weighted, K = 4) and its stored shape space."""
    from qcore.shape_space import ShapeSpace

    _, client = app_and_client
    r = client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "qpca", "n_components": 4, "mass": "first"})
    done = wait_for_job(client.get, r.json()["id"])
    assert done["state"] == "succeeded", done
    space = ShapeSpace.load(io.BytesIO(client.get(f"/v1/jobs/{done['id']}/artifacts/model.npz").content))
    return done["id"], space


def test_encode_reports_centroids_and_compression_and_needs_no_dataset(client, svc, seq):
    d = upload(client, "gone.npz", npz_bytes(*small_sequence(12))).json()  # its own bytes: it is deleted below
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "pca", "n_components": 3}).json()["id"])
    assert client.delete(f"/v1/datasets/{d['id']}").status_code == 204  # the model is the job's model.npz: no refit
    v, f = small_sequence(12)
    r = client.post(f"/v1/jobs/{done['id']}/encode", files={"file": ("all.npz", npz_bytes(v, f))})
    assert r.status_code == 200, r.text
    body = r.json()
    result = client.get(f"/v1/jobs/{done['id']}/artifacts/result.json").json()
    assert body["method"] == "pca" and not body["quaternion"] and np.shape(body["centroids"]) == (16, 3)
    assert body["e_rms_all"] == pytest.approx(result["error_curves"]["train_erms"][-1], rel=1e-9)
    assert body["compression"]["basis"] == pytest.approx(result["compression"]["basis"])
    assert body["compression_ratio"] == body["compression"]["ratio"] == pytest.approx(16 * 30 * 3 / (3 * 30 * 3 + 16 * 3 + 16 * 3))
    assert any(key[0] == done["id"] for key in svc.spaces.keys())
    assert client.delete(f"/v1/jobs/{done['id']}").status_code == 204
    assert not any(key[0] == done["id"] for key in svc.spaces.keys())


def test_decode_round_trip_npz_and_glb(client, coded, seq, tmp_path):
    from qcore.gltf_read import read_basis_frames
    from qcore.metrics import e_rms

    job_id, space = coded
    v, f = seq
    enc = client.post(f"/v1/jobs/{job_id}/encode", files={"file": ("new.npz", npz_bytes(v[:5], f))}).json()
    files = {"weights": ("w.npy", npy(enc["weights"])), "centroids": ("c.npy", npy(enc["centroids"]))}
    r = client.post(f"/v1/jobs/{job_id}/decode", files=files)
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream" and "frames.npz" in r.headers["content-disposition"]
    assert float(r.headers["x-qshape-compression-ratio"]) == pytest.approx(enc["compression_ratio"])
    assert int(r.headers["x-qshape-raw-bytes"]) == 5 * 30 * 3 * 4 and r.headers["x-qshape-frames"] == "5"
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        frames, faces = z["vertices"], z["faces"]
    assert frames.dtype == np.float32 and frames.shape == (5, 30, 3)
    np.testing.assert_array_equal(faces, f)
    assert e_rms(v[:5], frames, space.masses) == pytest.approx(enc["e_rms_all"], rel=1e-5)
    # the decoded .npz is a mesh sequence of the job's mesh (not a fixed point: quaternion frames drop their real parts, 4.3)
    again = client.post(f"/v1/jobs/{job_id}/encode", files={"file": ("again.npz", r.content)})
    assert again.status_code == 200 and again.json()["n_frames"] == 5

    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "glb", "fps": 30}, files=files)
    assert r.status_code == 200 and r.headers["content-type"] == "model/gltf-binary" and r.content[:4] == b"glTF"
    (tmp_path / "frames.glb").write_bytes(r.content)
    np.testing.assert_allclose(read_basis_frames(tmp_path / "frames.glb"), frames, atol=1e-4)
    # the job's own weights.npy decodes to its training reconstruction (centred: no centroids)
    trained = client.get(f"/v1/jobs/{job_id}/artifacts/weights.npy").content
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("weights.npy", trained)})
    with np.load(io.BytesIO(r.content)) as z:
        np.testing.assert_allclose(z["vertices"], space.decode(np.load(io.BytesIO(trained))), atol=1e-5)


def test_decode_is_written_chunk_by_chunk_and_leaves_no_scratch_file(client, coded, svc, monkeypatch, tmp_path):
    """A decode of many chunks (DECODE_CHUNK_BYTES made five frames) answers the frames of the whole
    decode, in npz and glb; the scratch file is gone once the answer is sent; a refusal met in a late
    chunk is a 422 naming the weights, and leaves nothing behind."""
    from qcore.gltf_read import read_basis_frames
    from qcore.preprocessing import MAX_COORDINATE
    from service import codec

    job_id, space = coded
    monkeypatch.setattr(codec, "DECODE_CHUNK_BYTES", 5 * space.n_vertices * 3 * 8)
    w = np.random.default_rng(3).normal(size=(37, 4, 4))
    c = np.zeros((37, 3))

    def scratch():
        return sorted(p.name for p in svc.store.tmp.iterdir() if p.name.startswith("decode"))

    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", npy(w))}, headers={"Range": "bytes=0-99"})
    assert r.status_code == 200 and r.headers["x-qshape-frames"] == "37", r.text  # one POST's answer: no ranges,
    assert not {"accept-ranges", "etag", "last-modified"} & set(r.headers)  # nor validators to use again
    assert int(r.headers["content-length"]) == len(r.content)
    with np.load(io.BytesIO(r.content), allow_pickle=False) as z:
        np.testing.assert_array_equal(z["vertices"], space.decode(w).astype(np.float32))
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "glb"}, files={"weights": ("w.npy", npy(w))})
    assert r.status_code == 200 and r.content[:4] == b"glTF"
    (tmp_path / "frames.glb").write_bytes(r.content)
    np.testing.assert_allclose(read_basis_frames(tmp_path / "frames.glb"), space.decode(w), atol=1e-4)
    assert scratch() == []

    w[33] = c[33] = 0.99 * MAX_COORDINATE  # within range, but the frame they make is not
    assert np.abs(space.decode(w[33:34], c[33:34])).max() > MAX_COORDINATE > 1e3 > np.abs(space.decode(w[:33], c[:33])).max()
    for fmt in ("npz", "glb"):
        r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": fmt},
                        files={"weights": ("w.npy", npy(w)), "centroids": ("c.npy", npy(c))})
        assert r.status_code == 422 and error_fields(r) == ["weights"] and "frames reach a magnitude" in r.text, r.text
    assert scratch() == []


def test_decode_of_a_sparse_job(client):
    from qcore.shape_space import ShapeSpace
    from qcore.synthetic import planted_deformations

    v, f, _ = planted_deformations(10, regions=2, support_radius=0.3, seed=2)
    d = upload(client, "planted-decode.npz", npz_bytes(v.astype(np.float32), f)).json()
    r = client.post("/v1/jobs", json={"dataset_id": d["id"], "method": "splocs", "n_components": 2, "params": {"n_iter": 2}})
    job_id = wait_for_job(client.get, r.json()["id"], timeout=120)["id"]
    weights = client.get(f"/v1/jobs/{job_id}/artifacts/weights.npy").content
    space = ShapeSpace.load(io.BytesIO(client.get(f"/v1/jobs/{job_id}/artifacts/model.npz").content))
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", weights)})
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content)) as z:
        np.testing.assert_allclose(z["vertices"], space.decode(np.load(io.BytesIO(weights))), atol=1e-5)
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", weights), "centroids": ("c.npy", npy(np.zeros((10, 3))))})
    assert r.status_code == 422 and error_fields(r) == ["centroids"] and "takes no centroids" in r.json()["detail"]
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "glb"}, files={"weights": ("w.npy", weights)})
    assert r.status_code == 200 and r.content[:4] == b"glTF"


def _npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


@pytest.mark.parametrize("parts, status, field, needle", [
    ({"weights": b"hello"}, 422, "weights", "not a .npy file"),
    ({"weights": _npz(weights=np.zeros((2, 4, 4)))}, 422, "weights", "zip/.npz archive"),
    ({"weights": npy(np.zeros((2, 4, 4)))[:-8]}, 422, "weights", "truncated"),
    ({"weights": npy(np.zeros((2, 4, 4), dtype=complex))}, 422, "weights", "real numbers"),
    ({"weights": npy(np.array([1, "a"], dtype=object))}, 422, "weights", "real numbers"),  # a pickle
    ({"weights": npy(np.zeros((3, 4)))}, 422, "weights", "(frames, 4, 4), got (3, 4)"),
    ({"weights": npy(np.zeros((0, 4, 4)))}, 422, "weights", "got (0, 4, 4)"),
    ({"weights": npy(np.where(np.arange(32).reshape(2, 4, 4) == 17, np.nan, 0.0))}, 422, "weights", "non-finite values (first in frame 1)"),
    ({"weights": npy(np.zeros((2, 4, 4))), "centroids": npy(np.zeros((3, 3)))}, 422, "centroids", "(2, 3)"),
    ({"weights": npy(np.zeros((2, 4, 4))), "centroids": npy(np.full((2, 3), np.inf))}, 422, "centroids", "non-finite"),
    ({"centroids": npy(np.zeros((2, 3)))}, 422, "weights", "field required"),
    ({"weights": npy(np.zeros((2, 4, 4))), "extra": b"1"}, 422, "extra", "unknown field"),
    ({"weights": npy(np.zeros((201, 4, 4)))}, 413, "weights", "max_frames=200"),
    ({"weights": npy_header((10**11, 4, 4)) + b"\0" * 64}, 422, "weights", "bytes follow it"),  # no allocation from the header
])
def test_bad_decode_requests_name_the_field(client, coded, parts, status, field, needle):
    job_id, _ = coded
    r = client.post(f"/v1/jobs/{job_id}/decode", files={k: (f"{k}.npy", v) for k, v in parts.items()})
    assert r.status_code == status, r.text
    assert error_fields(r) == [field] and needle in r.json()["detail"], r.text


def test_decode_request_shape_errors(client, coded):
    job_id, _ = coded
    files = {"weights": ("w.npy", npy(np.zeros((2, 4, 4))))}
    r = client.post(f"/v1/jobs/{job_id}/decode", json={"weights": [[0.0]]})
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"format": "obj"}, files=files)
    assert r.status_code == 422 and error_fields(r) == ["format"]
    r = client.post(f"/v1/jobs/{job_id}/decode", params={"fps": 0}, files=files)
    assert r.status_code == 422 and error_fields(r) == ["fps"]
    assert client.post("/v1/jobs/job_" + "0" * 24 + "/decode", files=files).status_code == 404
    big = b"\x93NUMPY" + b"\0" * (5 * MiB)
    r = client.post(f"/v1/jobs/{job_id}/decode", files={"weights": ("w.npy", big)})
    assert r.status_code == 413 and "larger than the limit" in r.json()["detail"]


def test_jobs_without_a_model_answer_409(client, svc, dataset):
    done = wait_for_job(client.get, client.post("/v1/jobs", json={"dataset_id": dataset["id"], "method": "pca", "n_components": 2}).json()["id"])
    (model,) = (svc.store.root / "jobs" / done["id"]).glob("a*/model.npz")
    model.unlink()  # as a job written before model.npz existed
    r = client.post(f"/v1/jobs/{done['id']}/decode", files={"weights": ("w.npy", npy(np.zeros((1, 2))))})
    assert r.status_code == 409 and "no model.npz" in r.json()["detail"]
    v, f = small_sequence(0)
    r = client.post(f"/v1/jobs/{done['id']}/encode", files={"file": ("x.npz", npz_bytes(v[:1], f))})
    assert r.status_code == 409 and "no model.npz" in r.json()["detail"]
    model.write_bytes(b"PK\x03\x04 not a zip")  # a damaged one
    r = client.post(f"/v1/jobs/{done['id']}/decode", files={"weights": ("w.npy", npy(np.zeros((1, 2))))})
    assert r.status_code == 409 and "cannot be read" in r.json()["detail"]


def test_lru_cache_loads_once_under_concurrency_and_evicts():
    import threading
    import time

    from service.deps import LRUCache

    cache, calls = LRUCache(2), []

    def load(key):
        def run():
            calls.append(key)
            time.sleep(0.05)
            return key * 10
        return run

    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get(1, load(1)))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [10] * 8 and calls == [1]
    cache.get(2, load(2))
    cache.get(1, load(1))  # 1 is now the most recent
    cache.get(3, load(3))  # evicts 2
    assert cache.keys() == [1, 3] and calls == [1, 2, 3]

    def fail():
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        cache.get(4, fail)
    assert cache.keys() == [1, 3]
    cache.discard(lambda k: k == 1)
    assert cache.keys() == [3]
