"""The memory budget and the thread setting: every solver states its working set before it runs, and
what would exceed the budget is refused up front (exit 2, a 422 naming the field), never started."""

import numpy as np
import pytest

from qcore import memory, threads
from qcore.pca import PCA, QPCA
from qcore.splocs import SPLOCS
from service.cli import main as cli
from service.jobspec import DecompositionSpec, check_job_memory, job_memory_bytes

from service_helpers import small_sequence


@pytest.mark.parametrize("raw, expected", [("1000", 1000), ("8G", 8 * 1024**3), ("1.5k", 1536), ("2MiB", 2 * 1024**2),
                                           ("3 GB", 3 * 1024**3)])
def test_budget_reads_bytes_with_suffixes(monkeypatch, raw, expected):
    monkeypatch.setenv(memory.ENV_VAR, raw)
    assert memory.memory_budget() == expected


@pytest.mark.parametrize("raw", ["lots", "-5G", "0", "1X"])
def test_budget_rejects_what_is_not_bytes(monkeypatch, raw):
    monkeypatch.setenv(memory.ENV_VAR, raw)
    with pytest.raises(ValueError, match=memory.ENV_VAR):
        memory.memory_budget()


def test_default_budget_is_a_share_of_the_machine(monkeypatch):
    monkeypatch.delenv(memory.ENV_VAR, raising=False)
    physical = memory.physical_memory()
    assert physical > 0 and memory.memory_budget() == int(memory.DEFAULT_FRACTION * physical)


@pytest.mark.parametrize("cls, square", [(PCA, lambda n: (3 * n) ** 2 * 8), (QPCA, lambda n: n * n * 32)])
def test_covariance_states_at_least_its_matrix(cls, square):
    """The covariance solver holds the (3n)^2 real or n^2 quaternion matrix; the snapshots solver
    holds O(f^2) and no vertex-squared term."""
    est = cls(n_components=5, solver="covariance")
    assert est.memory_bytes(48, 8431) >= square(8431)
    snapshots = cls(n_components=5, solver="snapshots").memory_bytes(48, 8431)
    assert snapshots < square(8431) / 10
    assert cls(n_components=5, solver="snapshots").memory_bytes(96, 8431) - snapshots < 200 * 96**2 + 2 * 96 * 8431 * 3 * 8


def test_covariance_beyond_the_budget_is_refused_before_any_work(monkeypatch):
    monkeypatch.setenv(memory.ENV_VAR, "100M")
    est = PCA(n_components=5, solver="covariance")
    with pytest.raises(memory.MemoryBudgetError) as err:
        est.check_sizes(48, 8431)
    message = str(err.value)
    assert message.startswith("solver") and str(est.memory_bytes(48, 8431)) in message
    assert "100 MiB" in message and "snapshots" in message
    v, f = small_sequence(0)
    monkeypatch.setenv(memory.ENV_VAR, "1K")
    with pytest.raises(memory.MemoryBudgetError):
        PCA(n_components=3).fit(v, f)  # the fit itself checks before it allocates


@pytest.mark.parametrize("cls", [PCA, QPCA])
def test_auto_never_picks_covariance_beyond_the_budget(monkeypatch, cls):
    f, n = 40, 10  # more frames than the covariance's size: auto prefers covariance when it fits
    est = cls(n_components=3)
    monkeypatch.delenv(memory.ENV_VAR, raising=False)
    assert est.solver_for(f, n) == "covariance"
    monkeypatch.setenv(memory.ENV_VAR, str(est.memory_bytes(f, n, "covariance") - 1))
    assert est.solver_for(f, n) == "snapshots"


def test_sparse_methods_state_their_memory(monkeypatch):
    est = SPLOCS(n_components=50)
    assert est.memory_bytes(48, 8431) > 2 * 48 * 8431 * 3 * 8 + 50 * 8431 * 3 * 8
    monkeypatch.setenv(memory.ENV_VAR, str(est.memory_bytes(48, 8431) - 1))
    with pytest.raises(memory.MemoryBudgetError, match="^n_components"):
        est.check_sizes(48, 8431)


def test_a_job_is_refused_on_its_total(monkeypatch):
    """A fit within the budget whose job (frames, fit, files of K components) is not is refused,
    naming the size field."""
    spec = DecompositionSpec(method="qpca", n_components=20)
    fit = spec.estimator(48).memory_bytes(48, 8431)
    total = job_memory_bytes(spec, 48, 8431)
    assert total > fit + 4 * 48 * 8431 * 3 * 8
    monkeypatch.setenv(memory.ENV_VAR, str(total - 1))
    spec.estimator(48).check_sizes(48, 8431)  # the fit alone fits
    with pytest.raises(memory.MemoryBudgetError, match="^n_components"):
        check_job_memory(spec, 48, 8431)
    monkeypatch.setenv(memory.ENV_VAR, str(total))
    check_job_memory(spec, 48, 8431)


def test_cli_refuses_covariance_with_the_bytes(tmp_path, monkeypatch, capsys):
    v, f = small_sequence(0)
    np.savez(tmp_path / "s.npz", vertices=v, faces=f)
    monkeypatch.setenv(memory.ENV_VAR, "2K")
    assert cli(["decompose", str(tmp_path / "s.npz"), "--method", "pca", "-k", "2", "--solver", "covariance",
                "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "solver = 'covariance'" in err and "bytes" in err and memory.ENV_VAR in err
    assert not (tmp_path / "o").exists()


def test_fits_run_with_the_thread_setting(monkeypatch):
    from threadpoolctl import threadpool_info

    monkeypatch.setenv(threads.ENV_VAR, "1")
    with threads.fit_threads():
        assert all(pool["num_threads"] == 1 for pool in threadpool_info() if pool["user_api"] == "blas")
    monkeypatch.setenv(threads.ENV_VAR, "two")
    with pytest.raises(ValueError, match=threads.ENV_VAR):
        threads.thread_count()
    monkeypatch.setenv(threads.ENV_VAR, "0")
    with pytest.raises(ValueError, match=">= 1"):
        threads.thread_count()
