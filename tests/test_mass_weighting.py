"""Section 6.4: mass-weighted QPCA is robust to an irregular triangulation.

The left half of every frame of a strip whose halves move independently is refined (about 8x
the vertices there).  Unweighted QPCA then favours the over-sampled half; mass-weighted QPCA
(4.10-4.15) reconstructs about as well as QPCA on the regular mesh.  Errors are the
mass-weighted E_RMS of (6.1) on each mesh, so they measure the same surface error.
"""

from __future__ import annotations

import numpy as np

from qcore import QPCA
from qcore.evaluation import error_curve, error_curves
from qcore.operators import refine_half, vertex_masses
from qcore.synthetic import two_sided_strip


def test_mass_weighting_corrects_a_refined_half():
    v, faces = two_sided_strip(40, nx=40, ny=6, seed=0)
    vr, faces_r = refine_half(v, faces, levels=2)
    assert vr.shape[1] > 5 * v.shape[1]
    m_regular, m_refined = vertex_masses(v[0], faces), vertex_masses(vr[0], faces_r)

    regular = error_curve(QPCA(4, mass="first").fit(v, faces), v, masses=m_regular)
    weighted = error_curve(QPCA(4, mass="first").fit(vr, faces_r), vr, masses=m_refined)
    unweighted = error_curve(QPCA(4).fit(vr, faces_r), vr, masses=m_refined)

    np.testing.assert_allclose(weighted, regular, rtol=0.05)
    assert np.all(unweighted > 1.1 * weighted)
    assert unweighted.mean() > 1.2 * weighted.mean()


def test_mass_weighting_also_helps_unseen_frames():
    v, faces = two_sided_strip(40, nx=40, ny=6, seed=1)
    vr, faces_r = refine_half(v, faces, levels=2)
    m_refined = vertex_masses(vr[0], faces_r)
    weighted = error_curves(QPCA(3, mass="first"), vr, faces_r, folds=5, masses=m_refined)
    unweighted = error_curves(QPCA(3), vr, faces_r, folds=5, masses=m_refined)
    assert np.all(np.array(unweighted["test_erms"]) > np.array(weighted["test_erms"]))
