"""calib/planning: every accepted view honours every constraint, re-checked here independently of
the planner's own code (fresh pinocchio model and geometry, cv2 projection, coal distances and
line-of-sight segments instead of the planner's collision pairs and view pyramid); ordering
shortens the tour; impossible requests report why; plans round-trip through JSON."""

from __future__ import annotations

import itertools
import json

import coal
import cv2
import numpy as np
import pinocchio as pin
import pytest

from calib import se3
from calib.errors import CalibrationError
from calib.planning import (
    REASONS,
    Plan,
    PlanningScene,
    PlanOptions,
    aim_camera,
    order_tour,
    plan_views,
)
from mocks.world import SimWorld

ROBOTS = ["ur5e", "kr6_r900"]
OPTS = PlanOptions(n_views=20, seed=1)


@pytest.fixture(scope="module", params=ROBOTS)
def planned(request):
    w = SimWorld.create(request.param, 11)
    plan = plan_views(
        w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
        w.camera, w.board, OPTS, q_start=w.q_home,
    )
    return w, plan


def _tf(M):
    return coal.Transform3s(M.rotation, M.translation)


class IndependentChecker:
    """A separate build of the nominal robot + environment, for the tests only."""

    def __init__(self, w: SimWorld, o: PlanOptions):
        self.w, self.o = w, o
        self.model = pin.buildModelFromXML(w.urdf_text)
        self.data = self.model.createData()
        self.gm = pin.buildGeomFromUrdfString(self.model, w.urdf_text, pin.GeometryType.COLLISION)
        self.n_robot = len(self.gm.geometryObjects)
        self.fid = self.model.getFrameId(w.flange_frame)
        self.bid = self.model.getFrameId(w.base_frame)
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        oMb = self.data.oMf[self.bid].copy()
        self.oMb = oMb
        th = 0.05
        self.table = self.gm.addGeometryObject(pin.GeometryObject(
            "t", 0, 0, oMb * pin.SE3(np.eye(3), np.array([0, 0, o.table_z_m - th / 2])), coal.Box(4, 4, th)))
        bw, bh = w.board.size_m
        self.board = self.gm.addGeometryObject(pin.GeometryObject(
            "b", 0, 0, oMb * pin.SE3(w.T_base_board_rough) * pin.SE3(np.eye(3), np.array([bw / 2, bh / 2, 0.002])),
            coal.Box(bw, bh, 0.004)))
        f = self.model.frames[self.fid]
        bx, by, bz = o.camera_body_m
        self.cam_joint = f.parentJoint
        self.cam = self.gm.addGeometryObject(pin.GeometryObject(
            "c", f.parentJoint, self.fid,
            f.placement * pin.SE3(w.T_flange_camera_rough) * pin.SE3(np.eye(3), np.array([0, 0, -bz / 2])),
            coal.Box(bx, by, bz)))
        self.gd = pin.GeometryData(self.gm)
        self.parents = list(self.model.parents)

    def update(self, q):
        pin.framesForwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.gm, self.gd)

    def T_base_camera(self, q):
        self.update(q)
        return (self.oMb.inverse() * self.data.oMf[self.fid]).homogeneous @ self.w.T_flange_camera_rough

    def min_clearance(self, q) -> float:
        """Smallest distance over every pair that must not touch: non-adjacent links, links (but
        the base) vs table, links vs board, camera body vs table, board and non-carrying links."""
        self.update(q)
        objs = self.gm.geometryObjects
        pairs = []
        for a in range(self.n_robot):
            ja = objs[a].parentJoint
            for b in range(a + 1, self.n_robot):
                jb = objs[b].parentJoint
                if ja != jb and self.parents[ja] != jb and self.parents[jb] != ja:
                    pairs.append((a, b))
            if ja != 0:
                pairs.append((a, self.table))
            pairs.append((a, self.board))
            if ja != self.cam_joint:
                pairs.append((a, self.cam))
        pairs += [(self.cam, self.table), (self.cam, self.board)]
        best = np.inf
        for a, b in pairs:
            req, res = coal.DistanceRequest(), coal.DistanceResult()
            d = coal.distance(objs[a].geometry, _tf(self.gd.oMg[a]), objs[b].geometry, _tf(self.gd.oMg[b]), req, res)
            best = min(best, d)
        return best

    def visible(self, T_base_camera):
        T_cb = se3.inv(T_base_camera) @ self.w.T_base_board_rough
        P = self.w.board.corners_board()
        pc = P @ T_cb[:3, :3].T + T_cb[:3, 3]
        uv, _ = cv2.projectPoints(P, cv2.Rodrigues(T_cb[:3, :3])[0], T_cb[:3, 3], self.w.camera.K, self.w.camera.dist)
        uv = uv.reshape(-1, 2)
        m = self.o.margin_px
        cam = self.w.camera
        return (pc[:, 2] > 0) & (uv[:, 0] >= m) & (uv[:, 0] <= cam.width - 1 - m) & (uv[:, 1] >= m) & (uv[:, 1] <= cam.height - 1 - m)

    def sight_lines_clear(self, q, T_base_camera, vis) -> bool:
        """Thin capsules from 2 cm ahead of the lens to each visible corner vs every link."""
        self.update(q)
        objs = self.gm.geometryObjects
        c = T_base_camera[:3, 3]
        P = self.w.board.corners_board()[vis] @ self.w.T_base_board_rough[:3, :3].T + self.w.T_base_board_rough[:3, 3]
        oMb = self.oMb.homogeneous
        for p in P:
            u = (p - c) / np.linalg.norm(p - c)
            a, b = c + 0.02 * u, p - 0.002 * u
            L = np.linalg.norm(b - a)
            # Capsule along its local z, centred: rotate z onto u.
            z = np.array([0, 0, 1.0])
            ax = np.cross(z, u)
            R = se3.rotvec_to_R(ax / max(np.linalg.norm(ax), 1e-12) * np.arccos(np.clip(u @ z, -1, 1)))
            mid = oMb[:3, :3] @ ((a + b) / 2) + oMb[:3, 3]
            Tcap = coal.Transform3s(oMb[:3, :3] @ R, mid)
            cap = coal.Capsule(1e-4, L)
            for g in range(self.n_robot):
                req, res = coal.CollisionRequest(), coal.CollisionResult()
                if coal.collide(cap, Tcap, objs[g].geometry, _tf(self.gd.oMg[g]), req, res):
                    return False
        return True


def test_plan_is_complete_and_fast_enough(planned):
    _w, plan = planned
    assert plan.complete and len(plan.views) == 20 and plan.requested == 20
    assert "planned 20 of 20" in plan.message
    assert set(plan.rejected) <= set(REASONS)


def test_every_view_honours_every_constraint(planned):
    w, plan = planned
    o = OPTS
    chk = IndependentChecker(w, o)
    lo, hi = chk.model.lowerPositionLimit, chk.model.upperPositionLimit
    corners = w.board.corners_board()
    for v in plan.views:
        # Joint limits.
        assert np.all(v.q >= lo) and np.all(v.q <= hi)
        # IK: the configuration puts the camera (through the rough mount) where the plan says.
        T = chk.T_base_camera(v.q)
        assert np.linalg.norm(T[:3, 3] - v.T_base_camera[:3, 3]) < 1e-5
        assert se3.rotation_angle((se3.inv(T) @ v.T_base_camera)[:3, :3]) < 1e-5
        # Aim: the optical axis hits the target at the standoff, within the cone of the normal.
        T_board_cam = se3.inv(w.T_base_board_rough) @ v.T_base_camera
        hit = T_board_cam[:3, 3] + o.standoff_m * T_board_cam[:3, 2]
        assert np.allclose(hit, v.target_board, atol=1e-9) and abs(hit[2]) < 1e-9
        assert np.allclose(T_board_cam[:3, 2], v.direction, atol=1e-9)
        assert np.degrees(np.arccos(v.direction[2])) <= o.cone_deg + 1e-9
        assert np.all(v.target_board[:2] >= corners[:, :2].min(0) - 1e-9)
        assert np.all(v.target_board[:2] <= corners[:, :2].max(0) + 1e-9)
        # Roll within its range.
        assert np.deg2rad(o.roll_range_deg[0]) - 1e-9 <= v.roll_rad <= np.deg2rad(o.roll_range_deg[1]) + 1e-9
        # Visibility with margin.
        vis = chk.visible(T)
        assert vis.sum() >= o.min_corners and vis.sum() == v.n_corners
        # No collision (with the clearance) and nothing between the camera and the board.
        assert chk.min_clearance(v.q) >= o.collision_margin_m - 1e-6
        assert chk.sight_lines_clear(v.q, T, vis)
    # Separation: no two views with both direction and target close.
    for i, a in enumerate(plan.views):
        for b in plan.views[i + 1:]:
            ang = np.degrees(np.arccos(np.clip(a.direction @ b.direction, -1, 1)))
            dist = np.linalg.norm(a.target_board - b.target_board)
            assert ang >= o.min_separation_deg or dist >= o.min_target_separation_m


def _tour(Q, vmax, q0):
    Q = [q0, *Q]
    return sum(np.max(np.abs(b - a) / vmax) for a, b in itertools.pairwise(Q))


def test_ordering_shortens_the_tour(planned):
    w, plan = planned
    unordered = plan_views(
        w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
        w.camera, w.board, PlanOptions(n_views=20, seed=1, order=False), q_start=w.q_home,
    )
    # Same views found (ordering happens after the search), different order.
    key = lambda p: sorted(tuple(np.round(v.target_board, 12)) for v in p.views)  # noqa: E731
    assert key(plan) == key(unordered)
    vmax = pin.buildModelFromXML(w.urdf_text).velocityLimit
    t_ord = _tour(plan.joint_array(), vmax, w.q_home)
    t_un = _tour(unordered.joint_array(), vmax, w.q_home)
    assert t_ord == pytest.approx(plan.tour_time_s) and t_un == pytest.approx(unordered.tour_time_s)
    assert t_un == pytest.approx(plan.unordered_tour_time_s)
    assert t_ord < 0.8 * t_un, (t_ord, t_un)


def test_order_tour_is_optimal_on_points_along_a_line():
    rng = np.random.default_rng(0)
    x = rng.permutation(np.linspace(0, 1, 12))
    C = np.abs(x[:, None] - x[None, :])
    path = order_tour(C, start_cost=np.abs(x - 0.0))
    assert np.allclose(x[path], np.sort(x))
    path = order_tour(C)  # free start: either end
    assert np.allclose(np.abs(np.diff(x[path])).sum(), 1.0)


def test_impossible_requests_say_why():
    w = SimWorld.create("ur5e", 2)
    # Views must differ by 30 deg AND 0.3 m (the whole board): only a handful exist in a 40 deg cone.
    o = PlanOptions(n_views=40, min_separation_deg=30, min_target_separation_m=0.3, max_candidates=400, seed=3)
    p = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                   w.camera, w.board, o, q_start=w.q_home)
    assert not p.complete and 1 <= len(p.views) < 40
    assert p.candidates == 400 and sum(p.rejected.values()) == 400 - len(p.views)
    assert p.rejected["overlaps_accepted"] > 100
    assert f"planned {len(p.views)} of 40" in p.message and f"overlaps_accepted {p.rejected['overlaps_accepted']}" in p.message
    # A board out of reach: every candidate that shows the board fails IK.
    far = se3.make_T(np.eye(3), [2.5, 0.0, 0.0]) @ w.T_base_board_rough
    p = plan_views(w.urdf_text, w.base_frame, w.flange_frame, far, w.T_flange_camera_rough, w.camera, w.board,
                   PlanOptions(n_views=5, max_candidates=50), q_start=w.q_home)
    assert len(p.views) == 0 and p.rejected.get("out_of_reach", 0) > 40
    assert set(p.rejected) <= {"out_of_reach", "ik_failed", "too_few_corners"} and "out_of_reach" in p.message
    # A board overlapping the robot's base is a config error, said at once.
    centre_base = w.T_base_board_rough[:3, :3] @ np.r_[np.array(w.board.size_m) / 2, 0.0] + w.T_base_board_rough[:3, 3]
    under = se3.make_T(np.eye(3), [-centre_base[0], -centre_base[1], 0.0]) @ w.T_base_board_rough
    with pytest.raises(CalibrationError, match="base_link"):
        plan_views(w.urdf_text, w.base_frame, w.flange_frame, under, w.T_flange_camera_rough, w.camera, w.board)


@pytest.mark.parametrize("robot", ["ur5e", "kr6_r900", "iiwa7"])
def test_reach_bound_is_sound(robot):
    w = SimWorld.create(robot, 0)
    s = PlanningScene(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                      w.camera, w.board)
    rng = np.random.default_rng(0)
    c = s.chain
    Q = rng.uniform(c.lower, c.upper, (500, c.nq))
    assert all(s.reachable(c.fk(q)) for q in Q)
    assert not s.reachable(se3.make_T(np.eye(3), [0.0, 0.0, 2.5]))
    assert s.reach_m < 1.6  # a tight-ish bound: all three arms reach about 0.85..1.3 m


def test_collision_and_line_of_sight_checks_catch_obvious_cases():
    w = SimWorld.create("ur5e", 0)
    s = PlanningScene(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                      w.camera, w.board)
    assert s.dropped_pairs == []  # the fixture primitives need no "always colliding" exclusions
    # Upper arm pointing down through the table.
    assert s.collision([0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0]) == "collision_table"
    # Elbow folded back onto the upper arm.
    assert s.collision([0.0, -np.pi / 2, 3.1, 0.0, 0.0, 0.0]) == "collision_self"
    assert s.collision(w.q_home) is None
    # A camera behind the robot looking at the board past the upper arm's place when it stands
    # upright (the tube is at y = -0.138 m, 0.16..0.59 m up).
    centre = np.r_[np.array(w.board.size_m) / 2, 0.0]
    t_base = w.T_base_board_rough[:3, :3] @ centre + w.T_base_board_rough[:3, 3]
    through = np.array([0.0, -0.138, 0.4])
    c_base = t_base + 1.4 * (through - t_base) / np.linalg.norm(through - t_base)
    d_base = (t_base - c_base) / np.linalg.norm(t_base - c_base)
    d_board = w.T_base_board_rough[:3, :3].T @ d_base
    T = aim_camera(w.T_base_board_rough, centre, d_board, np.linalg.norm(t_base - c_base))
    vis = s.visible(T, 0.0)
    assert vis.sum() == len(vis)
    upright = np.array([0.0, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0])  # arm standing straight up
    folded = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # arm stretched along -x at shoulder height
    assert not s.line_of_sight_clear(upright, T, vis)
    assert s.line_of_sight_clear(folded, T, vis)
    chk = IndependentChecker(w, PlanOptions())
    assert not chk.sight_lines_clear(upright, T, vis) and chk.sight_lines_clear(folded, T, vis)


def test_plan_round_trips_through_plain_json(planned):
    _w, plan = planned
    text = plan.to_json()
    d = json.loads(text)  # plain JSON
    assert d["requested"] == 20 and len(d["views"]) == 20
    back = Plan.from_json(text)
    assert back.message == plan.message and dict(back.rejected) == dict(plan.rejected)
    assert back.options == plan.options and back.tour_time_s == plan.tour_time_s
    assert np.array_equal(back.q_start, plan.q_start)
    for a, b in zip(plan.views, back.views, strict=True):
        assert np.array_equal(a.q, b.q) and np.array_equal(a.T_base_camera, b.T_base_camera)
        assert np.array_equal(a.target_board, b.target_board) and np.array_equal(a.direction, b.direction)
        assert a.roll_rad == b.roll_rad and a.n_corners == b.n_corners
    with pytest.raises(CalibrationError):
        Plan.from_json("{not json")
    with pytest.raises(CalibrationError, match="malformed"):
        Plan.from_json(json.dumps({"views": []}))


def test_planning_is_deterministic_from_its_seed():
    w = SimWorld.create("kr6_r900", 5)
    args = (w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough, w.camera, w.board)
    a = plan_views(*args, PlanOptions(n_views=6, seed=9), q_start=w.q_home)
    b = plan_views(*args, PlanOptions(n_views=6, seed=9), q_start=w.q_home)
    c = plan_views(*args, PlanOptions(n_views=6, seed=10), q_start=w.q_home)
    assert a.to_json() == b.to_json() and a.to_json() != c.to_json()


def test_planned_views_see_the_board_in_the_true_world():
    """The plan is made on the nominal model with rough poses; executed on the TRUE robot it still
    shows the board (the margin absorbs the mm / degree errors)."""
    w = SimWorld.create("ur5e", 6)
    p = plan_views(w.urdf_text, w.base_frame, w.flange_frame, w.T_base_board_rough, w.T_flange_camera_rough,
                   w.camera, w.board, PlanOptions(n_views=10, seed=2), q_start=w.q_home)
    for v in p.views:
        assert w.visible_corners(v.q).sum() >= 15
