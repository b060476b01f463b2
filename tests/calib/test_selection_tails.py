"""calib.selection's distribution tails against scipy.stats (the reference they replace)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from calib.errors import CalibrationError
from calib.selection import consistency, paired_improvement, t_sf


@pytest.mark.parametrize("dof", [1, 2, 3, 4, 5, 8, 19, 20, 57, 200, 1999])
def test_t_sf_matches_scipy(dof):
    ts = np.concatenate([np.linspace(-8.0, 8.0, 81), [0.0, 0.3, 25.0, -25.0, 1e3]])
    ours = np.array([t_sf(float(t), dof) for t in ts])
    ref = scipy.stats.t.sf(ts, dof)
    assert np.allclose(ours, ref, rtol=1e-5, atol=1e-13)
    big = ref > 1e-6  # away from the far tail: to rounding
    assert np.allclose(ours[big], ref[big], rtol=1e-11, atol=1e-14)


def test_t_sf_edges():
    assert t_sf(float("inf"), 3) == 0.0 and t_sf(float("-inf"), 3) == 1.0
    assert t_sf(0.0, 7) == 0.5
    for bad in (0, -1, 2.5):
        with pytest.raises(CalibrationError):
            t_sf(1.0, bad)


def test_paired_test_and_consistency_p_values_match_scipy():
    rng = np.random.default_rng(4)
    a = rng.normal(1.0, 0.2, 15)
    b = a - rng.normal(0.05, 0.1, 15)
    pt = paired_improvement(a, b)
    ref = scipy.stats.ttest_rel(a, b, alternative="greater")
    assert pt.p_value == pytest.approx(float(ref.pvalue), rel=1e-10)
    e = rng.normal(0.0, 1.0, (10, 6))
    C = np.broadcast_to(np.eye(6), (10, 6, 6))
    c = consistency(e, C)
    assert c.p_value == pytest.approx(float(scipy.stats.chi2.sf(c.statistic, 60)), rel=1e-12)
    assert c.critical_ratio(0.05) == pytest.approx(float(scipy.stats.chi2.isf(0.05, 60)) / 60, rel=1e-12)
    cf = consistency(e, C, scale_dof=40)
    assert cf.p_value == pytest.approx(float(scipy.stats.f.sf(cf.statistic / 60, 60, 40)), rel=1e-12)
    assert cf.critical_ratio(0.05) == pytest.approx(float(scipy.stats.f.isf(0.05, 60, 40)), rel=1e-12)
