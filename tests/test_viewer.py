"""The viewer, served by `qshape serve` and driven in a real browser.

A `qshape serve` subprocess with API keys holds real jobs of tenant alice on a small articulated
tube (pca, qpca with held-out folds, qsplocs) and one of tenant bob.  Without a browser the tests
check the pages' answers: HTML with a Content-Security-Policy that allows this origin only, the
session cookie, 404 for foreign or unknown jobs, 422 naming the job for a bad comparison, /docs
and /redoc from the package's own assets, and the committed assets equal to the pinned npm packages.

In Debian's headless Chromium (``tools/gltf/pages.mjs``, playwright-core) alice signs in through
the index page's key form and opens every page: no console errors and no response from anywhere
but 127.0.0.1; the canvas is not blank; moving a component's slider (the input itself, as a
person does) moves the drawn positions to the mean shape plus s standard deviations along that
component, as :meth:`qcore.shape_space.ShapeSpace.decode` computes it from the job's model, to 1e-5
of the bounding box's diagonal, and the reconstruction with the first K components likewise; the
comparison page draws every job's curves; bob's key sees a 404.  Screenshots of every page are kept
in ``test-artifacts/viewer/``.

Needs Node with ``npm ci --prefix tools/gltf`` and /usr/bin/chromium for the browser part, and
``npm ci --prefix tools/viewer`` for the asset check; they skip without them, except under CI=true.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import REPO, require
from service_helpers import Server, clean_env, heavy_sequence, npz_bytes, qshape_command, small_sequence, wait_for_job

CHROMIUM = Path(os.environ.get("CHROMIUM", "/usr/bin/chromium"))
ARTIFACTS = REPO / "test-artifacts" / "viewer"
TOLERANCE = 1e-5  # of the bounding box's diagonal


class Site:
    def __init__(self, server: Server, keys: dict, alice: dict, bob: dict, data: tuple):
        self.server, self.keys, self.alice, self.bob = server, keys, alice, bob
        self.vertices, self.faces = data

    def get(self, path, who="alice", **kw):
        headers = kw.pop("headers", {})
        if who:
            headers["Authorization"] = f"Bearer {self.keys[who]}"
        return self.server.http.get(path, headers=headers, **kw)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    root = tmp_path_factory.mktemp("viewer")
    data_dir = root / "data"
    env = clean_env()
    keys = {}
    for tenant in ("alice", "bob"):
        keys[tenant] = subprocess.run(qshape_command("keys", "create", "--tenant", tenant, "--data-dir", str(data_dir)),
                                      env=env, capture_output=True, text=True, check=True, cwd=REPO).stdout.strip()
    server = Server(data_dir, env=env).wait()
    try:
        def post(path, who, **kw):
            r = server.http.post(path, headers={"Authorization": f"Bearer {keys[who]}"}, **kw)
            assert r.status_code in (201, 202), r.text
            return r.json()

        v, f = heavy_sequence(600, 24)
        ds = post("/v1/datasets", "alice", files={"file": ("tube.npz", npz_bytes(v, f))})
        other = post("/v1/datasets", "alice", files={"file": ("other.npz", npz_bytes(*small_sequence(3)))})
        still = post("/v1/datasets", "alice", files={"file": ("still.npz", npz_bytes(np.repeat(v[:1], 4, axis=0), f))})
        alice = {"dataset": ds, "other": other}
        for method, body in (("pca", {"n_components": 4, "folds": 4}), ("qpca", {"n_components": 3, "folds": 4}),
                             ("qsplocs", {"n_components": 3})):
            alice[method] = post("/v1/jobs", "alice", json={"dataset_id": ds["id"], "method": method, **body})
        alice["elsewhere"] = post("/v1/jobs", "alice", json={"dataset_id": other["id"], "method": "pca", "n_components": 2})
        alice["failed"] = post("/v1/jobs", "alice", json={"dataset_id": still["id"], "method": "splocs", "n_components": 2})
        bds = post("/v1/datasets", "bob", files={"file": ("bob.npz", npz_bytes(*small_sequence(4)))})
        bob = {"dataset": bds, "pca": post("/v1/jobs", "bob", json={"dataset_id": bds["id"], "method": "pca", "n_components": 2})}
        for who, jobs in (("alice", alice), ("bob", bob)):
            for name, job in jobs.items():
                if name in ("dataset", "other"):
                    continue
                done = wait_for_job(lambda url, w=who: server.http.get(url, headers={"Authorization": f"Bearer {keys[w]}"}),
                                    job["id"], timeout=180)
                assert done["state"] == ("failed" if name == "failed" else "succeeded"), done
        yield Site(server, keys, alice, bob, (v, f))
    finally:
        server.stop()


# ------------------------------------------------------------------ answers, without a browser


def test_pages_are_html_from_this_origin_only(site):
    for path in ("/", f"/v1/jobs/{site.alice['qpca']['id']}/view",
                 f"/v1/datasets/{site.alice['dataset']['id']}/compare?jobs={site.alice['pca']['id']},{site.alice['qpca']['id']}"):
        r = site.get(path, headers={"Accept": "text/html"})
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/html"), (path, r.status_code)
        csp = r.headers["content-security-policy"]
        assert "default-src 'self'" in csp and "connect-src 'self'" in csp and "http" not in csp
        assert "https://" not in r.text and "http://" not in r.text
    for asset in ("/static/vendor/three/three.module.js", "/static/viewer/job.js", "/static/viewer/style.css"):
        r = site.get(asset, who=None)
        assert r.status_code == 200 and r.content, asset


def test_docs_and_redoc_use_the_packaged_assets(site):
    for path, asset in (("/docs", "/static/vendor/swagger-ui/swagger-ui-bundle.js"), ("/redoc", "/static/vendor/redoc/redoc.standalone.js")):
        r = site.get(path, who=None)
        assert r.status_code == 200 and asset in r.text
        sources = [line for line in r.text.splitlines() if "src=" in line or "href=" in line]
        assert not [line for line in sources if "://" in line], sources
        assert site.get(asset, who=None).status_code == 200


def test_the_session_cookie_stands_for_the_key(site):
    import httpx

    with httpx.Client(base_url=site.server.url, timeout=30) as http:  # a cookie jar of its own
        _session_checks(site, http)


def _session_checks(site, http):
    r = http.post("/v1/session", headers={"Authorization": f"Bearer {site.keys['alice']}"})
    assert r.status_code == 204
    cookie = r.headers["set-cookie"]
    assert "HttpOnly" in cookie and "SameSite=strict" in cookie.replace("Strict", "strict") and "Path=/" in cookie
    token = cookie.split(";")[0]
    mine = http.get("/v1/jobs", headers={"Cookie": token}).json()["items"]
    assert {j["id"] for j in mine} >= {site.alice["qpca"]["id"]}
    assert http.get("/v1/session", headers={"Cookie": token}).json()["tenant"] == "alice"
    http.cookies.clear()
    assert http.get("/v1/jobs").status_code == 401
    assert http.get("/v1/jobs", headers={"Cookie": "qshape_session=qsk_wrong"}).status_code == 401
    # a browser's page request without a key gets the sign-in page (401, HTML), not JSON
    page = http.get(f"/v1/jobs/{site.alice['qpca']['id']}/view", headers={"Accept": "text/html"})
    assert page.status_code == 401 and page.headers["content-type"].startswith("text/html") and "index.js" in page.text
    # a cookie sent from another site's page cannot change anything
    forged = http.post(f"/v1/jobs/{site.alice['qpca']['id']}/cancel", headers={"Cookie": token, "Origin": "http://evil.example"})
    assert forged.status_code == 403


def test_foreign_and_unknown_jobs_are_404(site):
    alice_job, bob_job = site.alice["qpca"]["id"], site.bob["pca"]["id"]
    unknown = f"job_{'0' * 24}"
    for path in ("/v1/jobs/{}/view", f"/v1/datasets/{site.bob['dataset']['id']}/compare?jobs={{}}"):
        foreign = site.get(path.format(alice_job), who="bob")
        absent = site.get(path.format(unknown), who="bob")
        # another tenant's job answers exactly as a job that does not exist: nothing tells it is there
        assert foreign.status_code == absent.status_code == 404
        assert foreign.text.replace(alice_job, unknown) == absent.text, (foreign.text, absent.text)
    assert site.get(f"/v1/jobs/job_{'0' * 24}/view").status_code == 404
    r = site.get(f"/v1/datasets/{site.alice['dataset']['id']}/compare?jobs={alice_job},{bob_job}")
    assert r.status_code == 404 and bob_job in r.json()["detail"]
    assert site.get(f"/v1/datasets/{site.bob['dataset']['id']}/compare?jobs={alice_job}").status_code == 404


@pytest.mark.parametrize("case", ["other dataset", "too many", "not succeeded", "empty", "twice"])
def test_a_bad_comparison_is_422_naming_the_job(site, case):
    a = site.alice
    ids = {"other dataset": [a["pca"]["id"], a["elsewhere"]["id"]], "too many": [f"job_{i:024x}" for i in range(9)],
           "not succeeded": [a["pca"]["id"], a["failed"]["id"]], "empty": [], "twice": [a["pca"]["id"]] * 2}[case]
    dataset = a["other"]["id"] if case == "not succeeded" else a["dataset"]["id"]
    if case == "not succeeded":  # the failed job is of another dataset (still.npz): compare on its own dataset
        dataset = site.get(f"/v1/jobs/{a['failed']['id']}").json()["dataset_id"]
        ids = [a["failed"]["id"]]
    r = site.get(f"/v1/datasets/{dataset}/compare?jobs={','.join(ids)}")
    assert r.status_code == 422, (case, r.status_code, r.text)
    detail = r.json()["detail"]
    if case == "other dataset":
        assert a["elsewhere"]["id"] in detail
    if case == "not succeeded":
        assert a["failed"]["id"] in detail and "failed" in detail
    if case == "too many":
        assert "at most 8" in detail


def test_the_frames_route_gives_the_stored_sequence(site):
    ds = site.alice["dataset"]
    r = site.get(f"/v1/datasets/{ds['id']}/frames")
    f, n, m = (int(r.headers[h]) for h in ("x-qshape-frames", "x-qshape-vertices", "x-qshape-faces"))
    vertices = np.frombuffer(r.content[: f * n * 12], "<f4").reshape(f, n, 3)
    faces = np.frombuffer(r.content[f * n * 12:], "<u4").reshape(m, 3)
    assert np.array_equal(vertices, site.vertices) and np.array_equal(faces, site.faces)
    assert site.get(f"/v1/datasets/{ds['id']}/frames", who="bob").status_code == 404


def test_the_packaged_assets_equal_the_pinned_packages():
    require(shutil.which("node") is not None, "Node.js is not installed")
    require((REPO / "tools" / "viewer" / "node_modules" / "three").is_dir(), "run `npm ci --prefix tools/viewer`")
    r = subprocess.run(["node", "tools/viewer/build.mjs", "--check"], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


# ------------------------------------------------------------------ in a real browser


def _browser(site, plan: dict, key: str | None) -> dict:
    ready = shutil.which("node") is not None and (REPO / "tools" / "gltf" / "node_modules" / "playwright-core").is_dir()
    require(ready, "Node.js and `npm ci --prefix tools/gltf` (playwright-core) are needed")
    require(os.access(CHROMIUM, os.X_OK), f"no Chromium at {CHROMIUM}: apt-get install chromium (or set CHROMIUM)")
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / f"plan-{key is not None}.json"
    path.write_text(json.dumps({"base": site.server.url, "key": key, "out": str(ARTIFACTS), "chromium": str(CHROMIUM),
                                **plan}))
    r = subprocess.run(["node", "tools/gltf/pages.mjs", str(path)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-4000:]
    return json.loads(r.stdout)


def _artifact(site, job, name) -> bytes:
    return site.get(f"/v1/jobs/{job['id']}/artifacts/{name}").content


def _expected(site, job, *, frame=None, k=None, steps=None, K=None):
    """What the page must draw, from the job's model.npz, weights.npy and centroids.npy."""
    from qcore.shape_space import ShapeSpace

    space = ShapeSpace.from_arrays(dict(np.load(io.BytesIO(_artifact(site, job, "model.npz")))))
    w = np.load(io.BytesIO(_artifact(site, job, "weights.npy"))).astype(float)
    names = [i["name"] for i in site.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]]
    c = np.load(io.BytesIO(_artifact(site, job, "centroids.npy"))).astype(float) if "centroids.npy" in names else None
    if frame is not None:  # the training frame with the first K components
        space = space.truncated(K)
        return space.decode(w[frame:frame + 1, :K], None if c is None else c[frame:frame + 1])[0]
    sparse = space.rest_shape is not None
    moved = np.zeros_like(w[0]) if sparse else w.mean(axis=0)
    if w.ndim == 3:
        for d, s in enumerate(steps):
            moved[k, d] += s * w[:, k, d].std()
    else:
        moved[k] += steps[0] * w[:, k].std()
    return space.decode(moved[None], None if c is None else c.mean(axis=0)[None])[0]


def _variance(png: Path) -> float:
    from PIL import Image

    pixels = np.asarray(Image.open(png).convert("L"), dtype=float)
    return float(pixels.var())


def test_the_pages_in_a_browser(site):
    a = site.alice
    ds = a["dataset"]["id"]
    pca, qpca, sparse = a["pca"]["id"], a["qpca"]["id"], a["qsplocs"]["id"]
    sliders = {"x": 'input[aria-label="steps along x"]', "w": 'input[aria-label="steps along w"]',
               "real": 'input[aria-label="steps along the component"]'}
    plan = {"pages": [
        {"name": "index", "path": "/", "steps": [], "shots": {"index.png": "main"}},
        {"name": "qpca", "path": f"/v1/jobs/{qpca}/view", "shots": {"qpca-frame.png": ".stage canvas"}, "steps": [
            ["input", 'input[aria-label="frame"]', 5], ["input", 'input[aria-label="components used"]', 2], ["positions", 1], ["erms"],
            ["setTab", "components"], ["input", 'select[aria-label="component"]', 1], ["input", sliders["x"], 2.5],
            ["input", sliders["w"], -1.5], ["positions", 1], ["positions", 0], ["plots"]]},
        {"name": "qpca-components", "path": f"/v1/jobs/{qpca}/view", "shots": {"qpca-components.png": "body"},
         "steps": [["setTab", "components"], ["input", sliders["x"], 2]]},
        {"name": "qpca-gpu", "path": f"/v1/jobs/{qpca}/view", "shots": {"qpca-gpu.png": ".stage canvas"},
         "steps": [["setDecoder", "gpu"], ["input", 'input[aria-label="frame"]', 4], ["setTab", "components"],
                   ["input", sliders["x"], 2]]},
        {"name": "pca", "path": f"/v1/jobs/{pca}/view", "shots": {"pca.png": "body"}, "steps": [
            ["setTab", "components"], ["input", sliders["real"], -3], ["positions", 1], ["plots"]]},
        {"name": "qsplocs", "path": f"/v1/jobs/{sparse}/view", "shots": {"qsplocs.png": "body"}, "steps": [
            ["setTab", "components"], ["input", 'select[aria-label="component"]', 2], ["input", sliders["x"], 2],
            ["positions", 1], ["plots"]]},
        {"name": "compare", "path": f"/v1/datasets/{ds}/compare?jobs={pca},{qpca},{sparse}", "shots": {"compare.png": "body"},
         "steps": [["input", 'input[aria-label="frame"]', 7], ["frameErms"], ["plots"]]},
        {"name": "docs", "path": "/docs", "ready": ".swagger-ui .info", "shots": {"docs.png": "body"}},
        {"name": "redoc", "path": "/redoc", "ready": ".api-content", "shots": {"redoc.png": "body"}},
    ]}
    out = _browser(site, plan, site.keys["alice"])
    pages = {p["name"]: p for p in out["pages"]}
    assert all(p["status"] == 200 for p in pages.values()), {n: p["status"] for n, p in pages.items()}
    foreign = [u for u in out["responses"] if not u.startswith(site.server.url) and not u.startswith(("data:", "blob:"))]
    assert not foreign, foreign
    for name, page in pages.items():
        assert not page["pageErrors"], (name, page["pageErrors"])
        errors = [m for m in page["console"] if m["type"] == "error"]
        if name != "redoc":  # ReDoc's bundle asks for its logo from its CDN; the page's policy refuses it
            assert not errors, (name, errors)
    assert pages["qpca-gpu"]["values"][0] == "gpu"  # drawn by clients/three/quaternion-basis.js
    for shot in ("qpca-frame.png", "qpca-components.png", "qpca-gpu.png", "pca.png", "qsplocs.png", "compare.png"):
        assert _variance(ARTIFACTS / shot) > 50, shot  # not a blank canvas
    diag = float(np.linalg.norm(site.vertices.reshape(-1, 3).max(axis=0) - site.vertices.reshape(-1, 3).min(axis=0)))

    def close(drawn, expected, what):
        err = np.abs(np.asarray(drawn, dtype=float).reshape(-1, 3) - expected).max() / diag
        assert err < TOLERANCE, (what, err)

    v = pages["qpca"]["values"]
    close(v[2], _expected(site, a["qpca"], frame=5, K=2), "qpca frame 6 with 2 components")
    erms = float(np.sqrt(((_expected(site, a["qpca"], frame=5, K=2) - site.vertices[5]) ** 2).sum(axis=1).mean()))
    assert v[3]["frame"] == 5 and v[3]["K"] == 2 and abs(v[3]["erms"] - erms) < 1e-4 * diag
    close(v[8], _expected(site, a["qpca"], k=1, steps=[-1.5, 2.5, 0, 0]), "qpca component 2 at (-1.5, 2.5, 0, 0) sigma")
    close(v[9], _expected(site, a["qpca"], k=1, steps=[0, 0, 0, 0]), "qpca mean shape")
    assert not np.allclose(v[8], v[9])
    titles = [p["title"] for p in v[10]]
    assert all("tube.npz" in t for t in titles) and any(p["series"] == ["training frames", "held-out frames"] for p in v[10])
    close(pages["pca"]["values"][2], _expected(site, a["pca"], k=0, steps=[-3]), "pca component 1 at -3 sigma")
    close(pages["qsplocs"]["values"][3], _expected(site, a["qsplocs"], k=2, steps=[0, 2, 0, 0]), "qsplocs component 3")
    assert any(p["title"].startswith("tube.npz: convergence") for p in pages["qsplocs"]["values"][4])
    compare = pages["compare"]["values"]
    assert len(compare[1]) == 3 and all(e > 0 for e in compare[1][:2])
    curves = compare[2][0]["series"]
    for label in ("pca K=4 training", "pca K=4 held-out", "qpca K=3 training", "qpca K=3 held-out", "qsplocs K=3 training"):
        assert label in curves, (label, curves)
    assert len(compare[2][1]["series"]) == 3


def test_another_tenant_sees_404_in_the_browser(site):
    out = _browser(site, {"pages": [{"name": "foreign", "path": f"/v1/jobs/{site.alice['qpca']['id']}/view"},
                                    {"name": "own", "path": f"/v1/jobs/{site.bob['pca']['id']}/view",
                                     "shots": {"bob.png": "body"}, "steps": [["plots"]]},
                                    {"name": "index", "path": "/", "steps": []}]}, site.keys["bob"])
    pages = {p["name"]: p for p in out["pages"]}
    assert pages["foreign"]["status"] == 404 and "tube.npz" not in pages["foreign"]["text"]
    assert pages["own"]["status"] == 200 and pages["own"]["values"][0]
    assert "bob.npz" in pages["index"]["text"] and "tube.npz" not in pages["index"]["text"]
