"""calib.design and calib.planning.plan_optimal_views: the chosen views beat random subsets of the
same feasible pool in the criterion and in the predicted error at independent views."""

from __future__ import annotations

from functools import cache

import numpy as np
import pytest

from calib import se3
from calib.design import DesignOptions, design_index, select_views, view_factors
from calib.errors import CalibrationError
from calib.identify import select_identifiable
from calib.model import KinematicModel
from calib.planning import Plan, PlanOptions, plan_optimal_views, plan_views
from calib.uncertainty import predict_pose_uncertainty
from mocks.world import SimWorld


@cache
def _pool(seed=0, n=80):
    w = SimWorld.create("ur5e", seed)
    model = KinematicModel.from_urdf(w.urdf_text, w.base_frame, w.flange_frame)
    pool = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                      w.camera, w.board, PlanOptions(n_views=n, order=False, seed=seed))
    Q = pool.joint_array()
    T0bb, T0fc = se3.inv(w.T_base_board_rough), w.T_flange_camera_rough
    sel = select_identifiable(model, Q, T0bb, T0fc)
    return w, model, Q, T0bb, T0fc, sel


@pytest.mark.parametrize("criterion", ["d", "o1"])
def test_selection_beats_every_random_subset_of_the_pool(criterion):
    w, model, Q, T0bb, T0fc, sel = _pool()
    opts = DesignOptions(criterion=criterion, n_random=60)
    F = view_factors(model, Q, T0bb, T0fc, sel.kept, w.camera, w.board.corners_board(), opts)
    d = select_views(F, 12, opts, params=sel.kept)
    assert len(set(d.chosen)) == 12
    assert d.index > d.random_best
    Fs = F / np.sqrt(np.einsum("vai,vai->i", F, F))
    assert d.index == pytest.approx(design_index(Fs, d.chosen, criterion))
    assert "random" in d.summary()


def test_too_few_views_for_every_parameter_still_give_finite_comparable_figures():
    """4 views (24 pose rows) for 30 parameters: the information is singular for every subset; the
    regularised criterion still ranks them (finite, the choice above the random median), so the
    plan's record can be written as JSON."""
    w, model, Q, T0bb, T0fc, sel = _pool()
    assert 6 * 4 < len(sel.kept)
    opts = DesignOptions(criterion="d", n_random=30)
    F = view_factors(model, Q, T0bb, T0fc, sel.kept, w.camera, w.board.corners_board(), opts)
    d = select_views(F, 4, opts, params=sel.kept)
    assert np.isfinite(d.index) and np.all(np.isfinite(d.random_index))
    assert d.index > d.random_median
    Fs = F / np.sqrt(np.einsum("vai,vai->i", F, F))
    assert design_index(Fs, d.chosen, "d") < d.index - 20  # without the ridge: singular (-inf or round-off)


def test_d_optimal_views_predict_smaller_errors_at_independent_views():
    """The information criterion is what it should be: the predicted model error (from the
    information the chosen views would give) at 30 independent views is smaller than with the
    median random subset."""
    w, model, Q, T0bb, T0fc, sel = _pool()
    opts = DesignOptions(criterion="d", n_random=0)
    F = view_factors(model, Q, T0bb, T0fc, sel.kept, w.camera, w.board.corners_board(), opts)
    qv = w.views(30, np.random.default_rng(7))

    def predicted(idx):
        M = np.einsum("vai,vaj->ij", F[list(idx)], F[list(idx)])
        return predict_pose_uncertainty(model, qv, None, T0bb, T0fc, sel.kept, np.linalg.inv(M)).rms_position_m()

    d = select_views(F, 12, opts, params=sel.kept)
    rng = np.random.default_rng(1)
    rand = [predicted(rng.choice(len(Q), 12, replace=False)) for _ in range(15)]
    assert predicted(d.chosen) < 0.7 * np.median(rand)


def test_views_seeing_no_board_carry_no_information_and_pools_too_small_are_refused():
    w, model, Q, T0bb, T0fc, sel = _pool()
    far = T0bb.copy()
    far[:3, 3] += [0.0, 0.0, 5.0]  # the board 5 m away along its normal: behind every camera
    F = view_factors(model, Q[:3], far, T0fc, sel.kept, w.camera, w.board.corners_board())
    assert not F.any()
    with pytest.raises(CalibrationError, match="cannot choose"):
        select_views(np.ones((3, 6, 4)), 5)
    with pytest.raises(CalibrationError, match="criterion"):
        DesignOptions(criterion="a")


def test_plan_optimal_views_keeps_the_plan_format_and_records_the_design():
    w = SimWorld.create("ur5e", 1)
    plan = plan_optimal_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough,
                              w.T_flange_camera_rough, w.camera, w.board, PlanOptions(n_views=8, seed=1),
                              DesignOptions(n_random=30), pool_size=40)
    assert len(plan.views) == 8 and plan.complete
    assert plan.design["criterion"] == "d" and plan.design["index"] > plan.design["random_best"]
    assert "D-optimally" in plan.message
    back = Plan.from_json(plan.to_json())
    assert back.design == plan.design
    assert np.allclose(back.joint_array(), plan.joint_array())
    # an old plan without the record still loads
    d = plan.to_dict()
    del d["design"]
    assert Plan.from_dict(d).design is None
