"""qcore: quaternion shape spaces for mesh sequences (the numerical library of qshape).

Estimators follow scikit-learn: ``PCA`` and ``QPCA`` (thesis chapter 4).  The quaternion
algebra lives in :mod:`qcore.quaternion` and :mod:`qcore.qlinalg`, mesh operators in
:mod:`qcore.operators`, the evaluation of chapter 6 in :mod:`qcore.metrics` and
:mod:`qcore.evaluation`.
"""

from .pca import PCA, QPCA
from .quaternion import QArray

__version__ = "0.1.0"

__all__ = ["PCA", "QPCA", "QArray", "__version__"]
