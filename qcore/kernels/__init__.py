"""The compiled backend of the sparse methods (numba): everything here is acceleration.

:class:`~qcore.kernels.backend.CompiledBackend` implements :class:`qcore.sparse_backend.SparseBackend`
with the modules below; :class:`qcore.sparse_backend.ReferenceBackend` is the specification it
is tested against (``QSHAPE_KERNELS`` chooses, :mod:`qcore.sparse_backend`).

* :mod:`.sparse` -- the multi-column sparse triangular solves and quadratic forms (LLVM intrinsics);
* :mod:`.cholesky` -- the sparse LDLᵀ on SuperLU's ordering, refactorized on a known pattern;
* :mod:`.laplacian` -- the Laplacian step (5.18) in single precision on that factor;
* :mod:`.admm` -- the fused elementwise passes and the group shrink of an ADMM iteration;
* :mod:`.row_threads` -- the large products split by rows over numba's two threads.

Importing this package does not import numba; its modules do.
"""
