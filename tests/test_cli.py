"""`qshape decompose`: the local CLI of DESIGN.md writes result.json and weights.npy; `qshape keys
create` names the database it wrote to, refuses one it cannot use, and warns when the first key
hides the datasets and jobs made without a key."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from service.cli import main

RESULT_KEYS = {"method", "n_vertices", "n_frames", "n_components", "params", "eigenvalues",
               "explained_variance_ratio", "error_curves", "timings"}


@pytest.fixture
def sequence_file(tmp_path, rng):
    base = rng.standard_normal((30, 3))
    vertices = (base + 0.2 * rng.standard_normal((16, 30, 3))).astype(np.float32)
    faces = np.array([[i, i + 1, i + 2] for i in range(28)])
    path = tmp_path / "seq.npz"
    np.savez(path, vertices=vertices, faces=faces)
    return path, vertices


@pytest.mark.parametrize("method, weights_shape", [("pca", (16, 4)), ("qpca", (16, 4, 4))])
def test_decompose_writes_the_contracted_artifacts(tmp_path, sequence_file, method, weights_shape):
    path, vertices = sequence_file
    out = tmp_path / method
    assert main(["decompose", str(path), "--method", method, "-k", "4", "--folds", "4", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert RESULT_KEYS <= set(result)
    assert result["method"] == method and result["n_components"] == 4
    assert (result["n_frames"], result["n_vertices"]) == (16, 30)
    assert len(result["eigenvalues"]) == len(result["explained_variance_ratio"]) == 16
    assert result["eigenvalues"] == sorted(result["eigenvalues"], reverse=True)
    np.testing.assert_allclose(sum(result["explained_variance_ratio"]), 1.0)
    curves = result["error_curves"]
    assert curves["components"] == [1, 2, 3, 4] and curves["folds"] == 4
    assert len(curves["train_erms"]) == len(curves["test_erms"]) == len(curves["memory_floats"]) == 4
    per = 3 if method == "pca" else 4
    assert curves["memory_floats"] == [k * per * 30 for k in (1, 2, 3, 4)]
    assert result["timings"]["fit_seconds"] >= 0
    assert result["dataset_name"] == "seq"  # INPUT's name, in the figures' titles
    for figure in ("error_curves.png", "variance.png", "rate_distortion.png", "components.png"):
        assert (out / figure).read_bytes().startswith(b"\x89PNG\r\n\x1a\n"), figure
    weights = np.load(out / "weights.npy")
    assert weights.shape == weights_shape
    assert not list(out.glob(".*.tmp"))  # no temporary files left behind


def test_decompose_energy_and_mass_options(tmp_path, sequence_file):
    path, _ = sequence_file
    out = tmp_path / "e"
    assert main(["decompose", str(path), "--method", "qpca", "--energy", "0.9", "--mass", "first",
                 "--center", "mass", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["params"]["mass"] == "first" and result["params"]["center"] == "mass"
    assert np.cumsum(result["explained_variance_ratio"])[result["n_components"] - 1] >= 0.9 - 1e-9
    assert result["error_curves"]["test_erms"] is None


def test_decompose_errors_are_readable(tmp_path, sequence_file, capsys):
    path, _ = sequence_file
    assert main(["decompose", str(tmp_path / "missing.npz"), "--method", "qpca", "-k", "2", "--out", str(tmp_path / "x")]) == 2
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.npz"
    np.savez(bad, vertices=np.zeros((2, 3, 3)))
    assert main(["decompose", str(bad), "--method", "qpca", "-k", "2", "--out", str(tmp_path / "y")]) == 2
    assert "missing array(s) faces" in capsys.readouterr().err
    assert main(["decompose", str(path), "--method", "qpca", "-k", "99", "--out", str(tmp_path / "z")]) == 2
    assert "n_components" in capsys.readouterr().err
    assert not (tmp_path / "z").exists()


def test_console_script_runs(tmp_path, sequence_file):
    path, _ = sequence_file
    out = tmp_path / "cli"
    proc = subprocess.run([sys.executable, "-m", "service.cli", "decompose", str(path), "--method", "pca", "-k", "2",
                           "--out", str(out)], capture_output=True, text=True, check=True)
    summary = json.loads(proc.stdout)
    assert summary["n_components"] == 2 and (out / "result.json").exists()


def test_energy_with_folds_and_too_many_components_for_a_fold(tmp_path, sequence_file, capsys):
    path, _ = sequence_file
    out = tmp_path / "energy-folds"
    assert main(["decompose", str(path), "--method", "qpca", "--energy", "0.999999", "--folds", "4",
                 "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert len(result["error_curves"]["test_erms"]) == len(result["error_curves"]["components"])
    assert main(["decompose", str(path), "--method", "pca", "-k", "16", "--folds", "4", "--out", str(tmp_path / "k")]) == 2
    assert "training frames of a fold" in capsys.readouterr().err
    assert not (tmp_path / "k").exists()


def test_sparse_rest_frame_with_folds_is_the_sequence_frame(tmp_path, capsys):
    """A rest frame index counts the sequence's frames in every fold: the last of 16 frames works with
    4 folds, whose training sets hold 12 frames each."""
    from qcore.synthetic import planted_deformations

    vertices, faces, _ = planted_deformations(16, nx=10, ny=10, seed=2)
    path = tmp_path / "planted.npz"
    np.savez(path, vertices=vertices, faces=faces)
    out = tmp_path / "last"
    assert main(["decompose", str(path), "--method", "splocs", "-k", "2", "--rest-shape", "15", "--folds", "4",
                 "--iterations", "1", "--admm-iterations", "2", "--out", str(out), "--quiet"]) == 0
    result = json.loads((out / "result.json").read_text())
    assert result["params"]["rest_shape"] == 15 and np.isfinite(result["error_curves"]["test_erms"]).all()
    assert main(["decompose", str(path), "--method", "splocs", "-k", "2", "--rest-shape", "16",
                 "--out", str(tmp_path / "outside")]) == 2
    assert "rest_shape frame index 16 is outside -16..15" in capsys.readouterr().err
    assert not (tmp_path / "outside").exists()


# ------------------------------------------------------------------------------------------------
# `qshape keys create`: which database, and the data made without a key
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def no_qshape_env(monkeypatch):
    import os

    for name in [k for k in os.environ if k.startswith("QSHAPE_")]:
        monkeypatch.delenv(name)


def _key(out: str) -> str:
    assert re.fullmatch(r"qsk_[0-9a-f]{12}_\S+\n", out), out  # stdout is the key alone: scripts read it
    return out.strip()


def test_redact_url_hides_only_the_password():
    from service.db import redact_url

    assert redact_url("postgresql+psycopg2://qshape:s3cr:et@db:5432/qshape") == "postgresql+psycopg2://qshape:***@db:5432/qshape"
    for plain in ("postgresql://db/qshape", "postgresql://user@db/qshape", "sqlite:////tmp/a:b/qshape.db"):
        assert redact_url(plain) == plain


def test_keys_create_names_the_database_and_warns_about_keyless_data(tmp_path, no_qshape_env, capsys):
    from service.app import create_app
    from service.settings import Settings
    from service_helpers import local_client, npz_bytes, small_sequence, wait_for_job

    fresh = tmp_path / "fresh"
    assert main(["keys", "create", "--tenant", "me", "--data-dir", str(fresh)]) == 0
    out, err = capsys.readouterr()
    _key(out)
    db = f"sqlite:///{(fresh / 'qshape.db').absolute()}"
    assert f"qshape: note: {db} is a new database" in err and f"qshape: key created in {db}: id " in err
    assert "warning" not in err  # no data made without a key

    data = tmp_path / "data"  # a server without keys: its datasets and jobs belong to tenant 'local'
    settings = Settings(data_dir=data, progress_interval=0.0, auth_cache_seconds=0.0)
    with local_client(create_app(settings)) as c:
        ds = c.post("/v1/datasets", files={"file": ("seq.npz", npz_bytes(*small_sequence(0)))}).json()
        c.post("/v1/datasets", files={"file": ("two.npz", npz_bytes(*small_sequence(1)))})
        job = c.post("/v1/jobs", json={"dataset_id": ds["id"], "method": "pca", "n_components": 2}).json()
        wait_for_job(c.get, job["id"])
    db = f"sqlite:///{(data / 'qshape.db').absolute()}"

    assert main(["keys", "create", "--tenant", "me", "--data-dir", str(data)]) == 0
    out, err = capsys.readouterr()
    me = _key(out)
    assert f"qshape: key created in {db}: id " in err and "new database" not in err
    assert ("qshape: warning: this is the first API key, so from now on every request needs one. The 2 datasets and "
            "1 job made without a key belong to the tenant 'local', which a key of tenant 'me' does not see") in err
    assert f"`qshape keys create --tenant local --data-dir {data}`" in err
    assert main(["keys", "create", "--tenant", "other", "--data-dir", str(data)]) == 0
    assert "warning" not in capsys.readouterr().err  # only the first key hides them
    assert main(["keys", "create", "--tenant", "local", "--data-dir", str(data)]) == 0
    local = _key(capsys.readouterr().out)

    with local_client(create_app(settings)) as c:  # the advice works: the key of tenant 'local' reaches the data
        assert c.get("/v1/datasets").status_code == 401
        seen = c.get("/v1/datasets", headers={"Authorization": f"Bearer {local}"}).json()["items"]
        assert {d["filename"] for d in seen} == {"seq.npz", "two.npz"}
        assert [j["id"] for j in c.get("/v1/jobs", headers={"Authorization": f"Bearer {local}"}).json()["items"]] == [job["id"]]
        assert c.get("/v1/datasets", headers={"Authorization": f"Bearer {me}"}).json()["items"] == []


def test_keys_refuse_a_database_they_cannot_use(tmp_path, no_qshape_env, monkeypatch, capsys):
    from service_helpers import free_port

    url = f"postgresql+psycopg2://qshape:hunter2@127.0.0.1:{free_port()}/qshape"  # nothing listens there
    monkeypatch.setenv("QSHAPE_DATABASE_URL", url)
    for command in (["create", "--tenant", "me"], ["list"], ["revoke", "0123456789ab"]):
        assert main(["keys", *command]) == 1
        out, err = capsys.readouterr()
        assert out == "" and f"qshape: error: cannot use the database {url.replace(':hunter2@', ':***@')}: " in err
        assert "hunter2" not in err and "Traceback" not in err
    monkeypatch.delenv("QSHAPE_DATABASE_URL")
    blocked = tmp_path / "a-file"
    blocked.write_text("not a folder")
    assert main(["keys", "create", "--tenant", "me", "--data-dir", str(blocked)]) == 1
    out, err = capsys.readouterr()
    assert out == "" and f"qshape: error: cannot use the database sqlite:///{blocked.absolute()}/qshape.db: " in err
