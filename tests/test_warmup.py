"""No cold start: after the warm-up a sparse fit compiles nothing, and a server is not ready before it."""

import numba
import pytest

from qcore import warmup
from qcore.kernels import admm as admm_kernels
from qcore.kernels import cholesky, row_threads
from qcore.kernels import sparse as sparse_kernels
from qcore.methods import SPARSE_METHODS, make_estimator
from qcore.kernels.sparse import MAX_BLOCK_COLUMNS, block_width
from qcore.synthetic import articulated_tube_with_n_vertices


def _compiled_signatures() -> int:
    """How many (kernel, signature) pairs numba has compiled or loaded in this process."""
    def dispatchers(values):
        return [v for v in values if isinstance(v, numba.core.registry.CPUDispatcher)]

    found = []
    for module in (admm_kernels, cholesky, row_threads, sparse_kernels):
        found += dispatchers(vars(module).values())
        for table in (v for v in vars(module).values() if isinstance(v, dict)):  # kernels made per width, per algebra
            found += dispatchers(table.values())
    return sum(len(d.signatures) for d in found)


@pytest.mark.parametrize("threads", [1, 2, 4])
def test_block_widths_cover_every_width(threads):
    widths = warmup.block_widths(threads)
    assert {block_width(k, threads) for k in range(1, 8 * threads * MAX_BLOCK_COLUMNS)} == set(widths)
    assert all(block_width(k, threads) == w for w, k in widths.items())


def test_a_sparse_fit_after_the_warmup_compiles_nothing():
    warmup.warm_kernels()  # a no-op here: conftest warmed the session
    assert warmup.kernels_warm()
    before = _compiled_signatures()
    assert before > 0
    V, F = articulated_tube_with_n_vertices(9000, 8, seed=0)  # n x 3K > SPLIT_ENTRIES: row-split products
    for method, k in zip(sorted(SPARSE_METHODS), (7, 13, 41, 41)):  # other K than the warm-up's: other widths
        make_estimator(method, k, {"n_iter": 2, "n_admm_iter": 3}).fit(V, F)
    assert _compiled_signatures() == before
    assert warmup.warm_kernels() == 0.0


def test_readiness_waits_for_the_kernels(tmp_path, monkeypatch):
    from service.app import create_app
    from service.settings import Settings
    from service_helpers import local_client

    app = create_app(Settings(data_dir=tmp_path))
    with local_client(app) as client:
        assert client.get("/readyz").json()["checks"]["worker"] == "ok"
        monkeypatch.setattr(warmup._done, "is_set", lambda: False)
        r = client.get("/readyz")
        assert r.status_code == 503 and "warming the compiled kernels" in r.json()["checks"]["worker"]
