"""calib.selection: the statistics behind check, the gates and the do-no-harm choice, on
synthetic data with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from calib.errors import CalibrationError
from calib.selection import choose_nested, consistency, kfold, paired_improvement, step_change


def test_consistency_is_calibrated_and_catches_inflated_errors():
    rng = np.random.default_rng(0)
    N = 8
    A = rng.normal(size=(N, 6, 6))
    C = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(6)
    L = np.linalg.cholesky(C)
    ps = []
    for _ in range(400):
        e = (L @ rng.normal(size=(N, 6, 1)))[:, :, 0]
        ps.append(consistency(e, C).p_value)
    ps = np.array(ps)
    assert 0.0 < np.mean(ps < 0.01) < 0.04  # ~1 % false alarms at alpha 0.01
    e = 2.0 * (L @ rng.normal(size=(N, 6, 1)))[:, :, 0]
    assert consistency(e, C).p_value < 1e-6  # errors twice what the covariances say


def test_paired_improvement():
    rng = np.random.default_rng(1)
    ref = rng.uniform(1.0, 2.0, 10)
    assert paired_improvement(ref, ref * 0.5).significant
    assert not paired_improvement(ref, ref + rng.normal(0, 0.01, 10)).significant
    assert not paired_improvement(ref, ref * 2).significant
    t = paired_improvement([1.0], [0.5])
    assert not t.significant and np.isnan(t.p_value)


def _fit_residuals(N, step_at=None, jump=0.0, seed=0):
    """A linear model with 4 parameters and a 'board' jump block; whitened unit noise."""
    rng = np.random.default_rng(seed)
    J = rng.normal(size=(N, 6, 4))
    B = np.broadcast_to(np.eye(6), (N, 6, 6)).copy()
    y = rng.normal(size=(N, 6))
    if step_at is not None:
        y[step_at:] += jump * np.array([1.0, -0.5, 0.2, 0, 0, 0])
    Jf = J.reshape(-1, 4)
    beta, *_ = np.linalg.lstsq(Jf, y.reshape(-1), rcond=None)
    r = (y.reshape(-1) - Jf @ beta).reshape(N, 6)
    return r, J, {"board": B}


def test_step_change_finds_the_split_and_keeps_false_alarms_low():
    r, J, steps = _fit_residuals(20, step_at=9, jump=5.0)
    st = step_change(r, J, steps)
    assert st.split == 9 and st.what == "board" and st.p_value < 1e-6
    alarms = sum(step_change(*_fit_residuals(20, seed=s)).p_value < 0.01 for s in range(100))
    assert alarms <= 3
    assert step_change(*_fit_residuals(4)).p_value == 1.0  # too few shots to split


def test_kfold_and_choose_nested():
    folds = kfold(11, 5, seed=3)
    assert sorted(np.concatenate(folds).tolist()) == list(range(11)) and len(folds) == 5
    rng = np.random.default_rng(2)
    base = rng.uniform(1, 2, 15)
    # the richer model is far better: taken; the richest is no better than it: not taken
    ch = choose_nested(["hew", "offsets", "full"], [base, base * 0.1, base * 0.1 + rng.normal(0, 1e-3, 15)],
                       [base, base * 0.1, base * 0.1 + rng.normal(0, 1e-3, 15)])
    assert ch.index == 1 and "kept the simpler" in ch.steps[1]
    ch = choose_nested(["hew", "offsets", "full"], [base, None, base * 0.01], [base, None, base * 0.01])
    assert ch.index == 2 and "not supported" in ch.steps[0]
    with pytest.raises(CalibrationError, match="no cross-validated errors"):
        choose_nested(["hew"], [None], [None])


def test_a_recalibration_does_not_export_a_simpler_class_than_the_model_in_use(tmp_path):
    """CalibrateOptions.min_nested (what `station recalibrate` passes: the class of the current
    model): with 8 shots the do-no-harm choice alone falls back to hand-eye-world; held to the
    full class it exports the full identifiable set, and says why."""
    from station.calibrate import calibrate_dataset
    from station.results import CalibrateOptions
    from station.simdata import make_sim_dataset

    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=8, images=False)
    free = calibrate_dataset(tmp_path / "ds", CalibrateOptions(compare=False))
    held = calibrate_dataset(tmp_path / "ds", CalibrateOptions(compare=False, min_nested=2))
    assert free.selection is not None and free.selection.chosen == 0
    assert held.selection is not None and held.selection.chosen == 2
    assert len(held.chosen.result.params) > len(free.chosen.result.params)
    assert any("does not export a simpler one" in s for s in held.selection.steps)


def _noisy_fit(N, v_true, step_at=None, jump=0.0, seed=0):
    """Residual rows of a linear 4-parameter fit whose noise is base + v * extra: the last 6 shots
    far out on the levers (a large extra: a tour ending in an optimal design's extreme views), the
    joint noise v_true."""
    from calib.selection import NoiseFamily

    rng = np.random.default_rng(seed)
    J = rng.normal(size=(N, 6, 4))
    lever = np.where(np.arange(N) >= N - 6, 3.0, 0.3)
    A = rng.normal(size=(N, 6, 2)) * lever[:, None, None]
    extra = A @ np.swapaxes(A, 1, 2)
    base = np.broadcast_to(np.eye(6), (N, 6, 6)).copy()
    C = base + v_true * extra
    y = (np.linalg.cholesky(C) @ rng.normal(size=(N, 6, 1)))[:, :, 0]
    if step_at is not None:
        y[step_at:] += jump * np.array([1.0, -0.5, 0.2, 0, 0, 0])
    W = np.linalg.inv(np.linalg.cholesky(C))
    Jw = (W @ J).reshape(-1, 4)
    beta, *_ = np.linalg.lstsq(Jw, (W @ y[:, :, None]).reshape(-1), rcond=None)
    e = y - (J @ beta)
    return e, J, {"board": np.broadcast_to(np.eye(6), (N, 6, 6)).copy()}, NoiseFamily(base, extra, 4.0), C


def test_step_change_noise_estimates_the_joint_noise_and_keeps_its_power():
    """A noise model without the joint-reading part makes the far-out shots look like a jump (the
    fixed-weight test cries wolf); estimated under each alternative it does not, and a real jump is
    still found at its split."""
    from calib.selection import step_change_noise

    fixed = noisy = 0
    for s in range(30):
        e, J, steps, fam, _ = _noisy_fit(20, 1.0, seed=s)
        Wb = np.linalg.inv(np.linalg.cholesky(fam.base))  # the joint noise left out
        fixed += step_change((Wb @ e[:, :, None])[:, :, 0], Wb @ J, {k: Wb @ c for k, c in steps.items()}).p_value < 0.01
        noisy += step_change_noise(e, J, steps, fam).p_value < 0.01
    assert fixed >= 5 and noisy <= 2, (fixed, noisy)
    e, J, steps, fam, _ = _noisy_fit(20, 1.0, step_at=9, jump=4.0, seed=1)
    st = step_change_noise(e, J, steps, fam)
    assert st.split == 9 and st.what == "board" and st.p_value < 1e-4, st
    assert step_change_noise(*_noisy_fit(4, 1.0)[:4]).p_value == 1.0  # too few shots to split
