"""Design quality metrics."""

from __future__ import annotations

import numpy as np
import pyDOE3
import pytest
from scipy.stats import qmc

from plans.metrics import quality
from plans.optimal import model_matrix, model_terms


def test_two_level_factorial_is_d_efficient_for_a_linear_model():
    x = pyDOE3.ff2n(3)
    q = quality(x, order=1)
    assert q["n_parameters"] == 4
    assert q["d_efficiency"] == pytest.approx(1.0)
    assert q["condition_number"] == pytest.approx(1.0)
    assert q["min_distance"] == pytest.approx(2.0)
    assert q["points_per_parameter"] == pytest.approx(2.0)
    assert q["cl2_discrepancy"] == pytest.approx(qmc.discrepancy((x + 1) / 2, method="CD"))


def test_singular_design_reports_zero_efficiency():
    q = quality(pyDOE3.ff2n(3), order=2)  # squares not estimable from two levels
    assert q["d_efficiency"] == 0.0 and q["condition_number"] is None
    q = quality(np.zeros((3, 2)), order=1)
    assert q["d_efficiency"] == 0.0 and q["replicates"] == 2


def test_model_terms_and_matrix():
    t = model_terms(2, 2)
    assert t.tolist() == [[0, 0], [1, 0], [0, 1], [2, 0], [1, 1], [0, 2]]
    f = model_matrix(np.array([[2.0, 3.0]]), t)
    assert f.tolist() == [[1, 2, 3, 4, 6, 9]]
    assert len(model_terms(4, 3)) == 35
    # a two-level discrete variable carries no square
    assert len(model_terms(2, 2, [1, None])) == 5
