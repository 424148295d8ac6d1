"""The sparse methods' two backends (qcore.sparse_backend): the reference one fits every method on
its own, both give the same objective, and the compiled one falls back to it when it cannot compile."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from qcore import sparse_backend, warmup
from qcore.kernels.backend import CompiledBackend
from qcore.methods import SPARSE_METHODS, make_estimator
from qcore.synthetic import planted_deformations

METHODS = sorted(SPARSE_METHODS)


@pytest.fixture(scope="module")
def frames():
    v, faces, _ = planted_deformations(16, regions=3, support_radius=0.3, direction="random", seed=1)
    return v, faces


def _fit(name, frames):
    v, faces = frames
    return make_estimator(name, 3, {"random_state": 0, "n_iter": 3, "n_admm_iter": 8}).fit(v, faces)


@pytest.fixture
def compiled_forbidden(monkeypatch):
    """Any use of the compiled backend fails the test."""
    def forbidden(*args, **kwargs):
        raise AssertionError("the compiled backend was used")

    for name in ("check", "cross_product", "row_product", "factorize", "laplacian", "combine", "shrink"):
        monkeypatch.setattr(CompiledBackend, name, forbidden)
    monkeypatch.setattr(sparse_backend, "_compiled", None)


@pytest.mark.parametrize("name", METHODS)
def test_every_sparse_method_fits_through_the_reference_backend(frames, name, monkeypatch, compiled_forbidden):
    monkeypatch.setenv("QSHAPE_KERNELS", "reference")
    used = []
    real_shrink = sparse_backend.ReferenceBackend.shrink

    def shrink(self, *args, **kwargs):
        used.append(self.name)
        return real_shrink(self, *args, **kwargs)

    monkeypatch.setattr(sparse_backend.ReferenceBackend, "shrink", shrink)
    m = _fit(name, frames)
    assert used and set(used) == {"reference"}
    assert np.all(np.isfinite(m.components_)) and m.history_[-1]["total"] < m.history_[0]["total"]


@pytest.mark.parametrize("name", METHODS)
def test_the_backends_reach_the_same_final_objective(frames, name, monkeypatch):
    totals = {}
    for kernels in ("compiled", "reference"):
        monkeypatch.setenv("QSHAPE_KERNELS", kernels)
        assert sparse_backend.active_backend().name == kernels
        totals[kernels] = _fit(name, frames).history_[-1]["total"]
    assert totals["reference"] == pytest.approx(totals["compiled"], rel=1e-5)


def test_auto_falls_back_to_the_reference_backend_when_the_kernels_do_not_compile(frames, monkeypatch):
    import numba

    def broken(self):
        raise numba.core.errors.TypingError("no kernels today")

    monkeypatch.setattr(CompiledBackend, "check", broken)
    monkeypatch.setattr(sparse_backend, "_compiled", None)
    monkeypatch.setattr(sparse_backend, "_broken", None)
    monkeypatch.delenv("QSHAPE_KERNELS", raising=False)
    with pytest.warns(sparse_backend.KernelFallbackWarning, match="no kernels today"):
        assert sparse_backend.active_backend() is sparse_backend.REFERENCE
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # one warning per process, not one per use
        assert sparse_backend.active_backend() is sparse_backend.REFERENCE
        assert np.isfinite(_fit("qsplocs_combined", frames).history_[-1]["total"])
    monkeypatch.setenv("QSHAPE_KERNELS", "compiled")  # forced: the error itself
    with pytest.raises(numba.core.errors.TypingError):
        sparse_backend.active_backend()


def test_a_warmup_that_fails_to_compile_switches_to_the_reference_backend(monkeypatch):
    import threading

    def broken():
        raise numba_error("cannot lower")

    import numba

    numba_error = numba.core.errors.LoweringError
    monkeypatch.setattr(warmup, "_done", threading.Event())
    monkeypatch.setattr(warmup, "_solve_every_width", broken)
    monkeypatch.setattr(sparse_backend, "_broken", None)
    monkeypatch.setattr(sparse_backend, "_compiled", sparse_backend._compiled)
    monkeypatch.delenv("QSHAPE_KERNELS", raising=False)
    with pytest.warns(sparse_backend.KernelFallbackWarning, match="cannot lower"):
        warmup.warm_kernels()
    assert warmup.kernels_warm()
    assert sparse_backend.active_backend() is sparse_backend.REFERENCE


def test_the_variable_is_checked(monkeypatch):
    monkeypatch.setenv("QSHAPE_KERNELS", "fast")
    with pytest.raises(ValueError, match="QSHAPE_KERNELS must be one of auto, compiled, reference"):
        sparse_backend.active_backend()
