"""qcore: quaternion shape spaces for mesh sequences (the numerical library of qshape).

Estimators follow scikit-learn: ``PCA`` and ``QPCA`` (thesis chapter 4), ``SPLOCS`` and
``QSPLOCS`` (chapter 5, with the Laplacian and combined variants as parameters).  The
quaternion algebra lives in :mod:`qcore.quaternion` and :mod:`qcore.qlinalg`, mesh operators in
:mod:`qcore.operators`, the evaluation of chapters 6 and 7 in :mod:`qcore.metrics` and
:mod:`qcore.evaluation`, the stored shape space and its glTF form in :mod:`qcore.shape_space`
and :mod:`qcore.gltf_write`.
"""

from .pca import PCA, QPCA
from .quaternion import QArray
from .splocs import QSPLOCS, SPLOCS

__version__ = "0.1.0"

__all__ = ["PCA", "QPCA", "SPLOCS", "QSPLOCS", "QArray", "__version__"]
