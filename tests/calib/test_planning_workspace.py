"""calib/planning with a workspace box: every move of the tour (start -> first view, view to view,
the joint-space straight line the robot follows) stays inside the box, re-checked here with a
separate pinocchio model at the safety guard's sampling (every joint at most 2 deg between checked
points); a plan whose paths leave the box is repaired (views re-solved on another IK branch,
dropped ones said and replaced); the box round-trips through the plan's JSON."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pinocchio as pin
import pytest

from calib.planning import Plan, PlanOptions, plan_optimal_views, plan_views
from calib.workspace import WorkspaceBox
from mocks.world import SimWorld

STEP = math.radians(2.0)


class BoxChecker:
    """The flange and camera origins along joint-space moves, from a fresh pinocchio model."""

    def __init__(self, w: SimWorld, box: WorkspaceBox):
        self.model = pin.buildModelFromXML(w.urdf_text)
        self.data = self.model.createData()
        self.fid = self.model.getFrameId(w.flange_frame)
        self.bid = self.model.getFrameId(w.base_frame)
        self.T_fc = w.T_flange_camera_rough
        self.lo, self.hi = np.array(box.min_m), np.array(box.max_m)

    def points(self, q):
        pin.framesForwardKinematics(self.model, self.data, np.asarray(q, float))
        T = (self.data.oMf[self.bid].inverse() * self.data.oMf[self.fid]).homogeneous
        return T[:3, 3], (T @ self.T_fc)[:3, 3]

    def worst(self, qa, qb) -> float:
        """Largest distance (m) outside the box of the flange or camera along qa -> qb (<= 0: inside)."""
        qa, qb = np.asarray(qa, float), np.asarray(qb, float)
        n = max(2, math.ceil(np.max(np.abs(qb - qa)) / STEP) + 1)
        out = -np.inf
        for s in np.linspace(0.0, 1.0, n):
            for p in self.points(qa + s * (qb - qa)):
                out = max(out, float(np.max(np.concatenate([self.lo - p, p - self.hi]))))
        return out

    def tour(self, q_start, views) -> list[float]:
        qs = [q_start] + [v.q for v in views]
        return [self.worst(a, b) for a, b in itertools.pairwise(qs)]


def _world_box(w: SimWorld, margin: float = 0.01) -> WorkspaceBox:
    # The simulated station's box (mocks.sim_station.workspace_box) less its 1 cm margin.
    z0 = w.table_z_m
    return WorkspaceBox((-1.0 + margin, -1.0 + margin, z0 + 0.05 + margin), (1.0 - margin, 1.0 - margin, z0 + 1.2 - margin))


def _plan(w, box, seed, n=20, **kw):
    o = PlanOptions(n_views=n, standoff_m=0.2, cone_deg=35.0, seed=seed, workspace=box)
    return plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                      w.camera, w.board, o, q_start=w.q_home, **kw)


@pytest.fixture(scope="module")
def world6():
    return SimWorld.create("ur5e", 6)


def test_every_move_of_the_tour_stays_inside_the_box(world6):
    w = world6
    box = _world_box(w)
    chk = BoxChecker(w, box)
    for seed in (1, 412315276):
        plan = _plan(w, box, seed)
        assert len(plan.views) == 20
        worst = chk.tour(w.q_home, plan.views)
        assert max(worst) <= 0.0, (seed, max(worst))


def test_a_plan_whose_paths_leave_the_box_is_repaired_and_says_what_it_dropped(world6):
    """Plan seed 412315276 on world 6 (the station's reproducer): without the box its tour jumps
    to another IK branch at view 8 and the camera dips below the floor; with the box every move is
    inside, the views are re-solved on the start's branch, those that have no safe branch are
    dropped (each with its reason) and replaced, and the message says so."""
    w = world6
    box = _world_box(w)
    chk = BoxChecker(w, box)
    free = _plan(w, None, 412315276)
    assert max(chk.tour(w.q_home, free.views)) > 0.01  # the defect: paths leave the box by cm
    plan = _plan(w, box, 412315276)
    assert len(plan.views) == 20 and max(chk.tour(w.q_home, plan.views)) <= 0.0
    assert plan.resolved > 0 and "solved again on a neighbouring IK branch" in plan.message
    assert plan.dropped and f"{len(plan.dropped)} view(s) dropped" in plan.message
    for d in plan.dropped:
        assert "leaves the workspace box" in d["reason"] and len(d["q"]) == 6
    assert plan.rejected["path_outside_workspace"] >= len(plan.dropped)
    # Every kept view is still a view of the free plan's sampler or a replacement, at its own pose.
    for v in plan.views:
        assert np.allclose(chk.points(v.q)[1], v.T_base_camera[:3, 3], atol=1e-6)
    back = Plan.from_json(plan.to_json())
    assert back.options is not None and back.options.workspace == box
    assert back.dropped == plan.dropped and back.resolved == plan.resolved


def test_a_tight_box_forces_a_repair_and_the_tour_stays_inside(world6):
    """A box 5 cm around the views of a plan made in the station's box: every view fits, but some
    moves between them swing the arm far outside (a joint-space line through another IK branch);
    planned in the tight box, every move is inside, and the plan tells what it took."""
    w = world6
    free = _plan(w, _world_box(w), 1)
    chk0 = BoxChecker(w, _world_box(w))
    P = np.array([p for v in free.views for p in chk0.points(v.q)] + list(chk0.points(w.q_home)))
    tight = WorkspaceBox(tuple(np.maximum(P.min(axis=0) - 0.05, _world_box(w).min_m)),
                         tuple(P.max(axis=0) + 0.05))
    chk = BoxChecker(w, tight)
    assert max(chk.tour(w.q_home, free.views)) > 0.05  # the free tour leaves the tight box
    plan = _plan(w, tight, 1)
    assert len(plan.views) >= 15 and max(chk.tour(w.q_home, plan.views)) <= 0.0
    assert plan.dropped or plan.resolved
    assert "to keep every move inside the workspace box" in plan.message
    for d in plan.dropped:
        assert d["reason"].startswith("the move to it leaves the workspace box: at ")


def test_optimal_selection_keeps_its_tour_inside_the_box(world6):
    w = world6
    box = _world_box(w)
    o = PlanOptions(n_views=12, standoff_m=0.2, cone_deg=35.0, seed=412315276, workspace=box)
    plan = plan_optimal_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough,
                              w.T_flange_camera_rough, w.camera, w.board, o, pool_size=40, q_start=w.q_home)
    assert len(plan.views) == 12
    assert max(BoxChecker(w, box).tour(w.q_home, plan.views)) <= 0.0


def test_views_outside_the_box_are_never_planned(world6):
    w = world6
    free = _plan(w, None, 3, n=10)
    chk0 = BoxChecker(w, _world_box(w))
    zs = sorted(min(p[2] for p in chk0.points(v.q)) for v in free.views)
    lo = list(_world_box(w).min_m)
    lo[2] = zs[len(zs) // 2]  # half of the free plan's views are below this floor
    box = WorkspaceBox(tuple(lo), _world_box(w).max_m)
    plan = _plan(w, box, 3, n=10)
    chk = BoxChecker(w, box)
    assert all(min(p[2] for p in chk.points(v.q)) >= lo[2] for v in plan.views)
    assert plan.rejected.get("outside_workspace", 0) > 0
    assert max(chk.tour(w.q_home, plan.views)) <= 0.0
