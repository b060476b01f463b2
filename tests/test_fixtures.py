"""The nominal robot and board fixtures: they load, name what the station expects, and match the
manufacturers' published kinematics (checked against independent DH forward kinematics)."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from calib.board import BoardSpec

FIX = Path(__file__).resolve().parents[1] / "fixtures"

ROBOTS = {
    "ur5e": dict(
        base="base_link",
        flange="tool0",
        joints=[
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ],
        home=[0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0],
    ),
    "kr6_r900": dict(
        base="base_link",
        flange="flange",
        joints=[f"joint_a{i}" for i in range(1, 7)],
        home=[0.0, -np.pi / 2, np.pi / 2, 0.0, np.pi / 4, 0.0],
    ),
    "iiwa7": dict(
        base="iiwa_link_0",
        flange="iiwa_link_ee",
        joints=[f"iiwa_joint_{i}" for i in range(1, 8)],
        home=[0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0],
    ),
}


def _load(name: str):
    path = FIX / "robots" / f"{name}.urdf"
    model = pin.buildModelFromUrdf(str(path))
    geom = pin.buildGeomFromUrdf(model, str(path), pin.COLLISION)
    return path, model, geom


def _fk(model, frame: str, q) -> np.ndarray:
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    return data.oMf[model.getFrameId(frame)].homogeneous


def _dh(rows, q) -> np.ndarray:
    """Standard DH: prod_i Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i); rows of (d, a, alpha)."""
    T = np.eye(4)
    for (d, a, al), th in zip(rows, q, strict=True):
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(al), np.sin(al)
        T = T @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return T


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_loads_with_named_joints_in_order_and_limits(name):
    spec = ROBOTS[name]
    path, model, _ = _load(name)
    names = [model.names[i] for i in range(1, model.njoints)]
    assert names == spec["joints"]
    assert model.nq == len(spec["joints"])
    assert model.existFrame(spec["base"]) and model.existFrame(spec["flange"])
    assert np.all(np.isfinite(model.lowerPositionLimit)) and np.all(model.lowerPositionLimit < 0)
    assert np.all(model.upperPositionLimit > 0) and np.all(model.upperPositionLimit <= 2 * np.pi + 1e-12)
    assert np.all(model.velocityLimit > 0.5)  # rad/s, not deg/s
    assert np.all(model.velocityLimit < 12.0)
    # The home pose used by the sims is inside the limits.
    home = np.asarray(spec["home"])
    assert np.all(home >= model.lowerPositionLimit) and np.all(home <= model.upperPositionLimit)
    # At least one fixed joint inside the chain, so consumers that assume none get tested.
    root = ET.parse(path).getroot()
    assert any(j.get("type") == "fixed" for j in root.iter("joint"))


def test_ur5e_limits():
    _, model, _ = _load("ur5e")
    np.testing.assert_allclose(model.upperPositionLimit, [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi])
    np.testing.assert_allclose(model.lowerPositionLimit, -model.upperPositionLimit)
    np.testing.assert_allclose(model.velocityLimit, np.pi)


UR5E_DH = [
    (0.1625, 0.0, np.pi / 2),
    (0.0, -0.425, 0.0),
    (0.0, -0.3922, 0.0),
    (0.1333, 0.0, np.pi / 2),
    (0.0997, 0.0, -np.pi / 2),
    (0.0996, 0.0, 0.0),
]
IIWA7_DH = [
    (0.34, 0.0, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.40, 0.0, np.pi / 2),
    (0.0, 0.0, -np.pi / 2),
    (0.40, 0.0, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.126, 0.0, 0.0),
]


def test_ur5e_tool0_at_zero_matches_published_dh():
    _, model, _ = _load("ur5e")
    T = _fk(model, "tool0", np.zeros(6))
    np.testing.assert_allclose(T[:3, 3], [-0.8172, -0.2329, 0.0628], atol=1e-12)
    # Upright pose (0, -90, 0, -90, 0, 0) deg: tool0 above the base at d1 + |a2| + |a3| + d5.
    T = _fk(model, "tool0", [0, -np.pi / 2, 0, -np.pi / 2, 0, 0])
    np.testing.assert_allclose(T[:3, 3], [0.0, -0.2329, 1.0794], atol=1e-12)


@pytest.mark.parametrize("name,flange,table", [("ur5e", "tool0", UR5E_DH), ("iiwa7", "iiwa_link_ee", IIWA7_DH)])
def test_fk_equals_published_dh_at_random_q(name, flange, table):
    _, model, _ = _load(name)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(model.lowerPositionLimit, model.upperPositionLimit)
        np.testing.assert_allclose(_fk(model, flange, q), _dh(table, q), atol=1e-12)


def test_kr6_published_poses_and_reach():
    _, model, _ = _load("kr6_r900")
    T0 = _fk(model, "flange", np.zeros(6))
    np.testing.assert_allclose(T0, [[1, 0, 0, 0.980], [0, 1, 0, 0], [0, 0, 1, 0.435], [0, 0, 0, 1]], atol=1e-12)
    Th = _fk(model, "flange", [0, -np.pi / 2, np.pi / 2, 0, 0, 0])
    np.testing.assert_allclose(Th[:3, 3], [0.525, 0.0, 0.890], atol=1e-12)
    # KUKA sign conventions: +A1 turns clockwise seen from above (towards -y).
    assert _fk(model, "flange", [0.3, 0, 0, 0, 0, 0])[1, 3] < 0
    # Published reach 901.5 mm: horizontal distance of the wrist point (A5) from A1, arm stretched.
    a3 = np.arctan2(0.035, 0.42)  # aligns A2-A3 with A3-wrist point
    wrist = _fk(model, "link_5", [0, 0, a3, 0, 0, 0])[:3, 3]
    assert abs(np.hypot(wrist[0], wrist[1]) - 0.9015) < 5e-5
    # tool0 = flange with z out of the flange.
    np.testing.assert_allclose(_fk(model, "tool0", np.zeros(6))[:3, 2], [1, 0, 0], atol=1e-12)


def test_iiwa7_straight_up_at_zero():
    _, model, _ = _load("iiwa7")
    np.testing.assert_allclose(_fk(model, "iiwa_link_ee", np.zeros(7)), _tz(0.34 + 0.40 + 0.40 + 0.126), atol=1e-12)


def _tz(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_collision_geometry_on_every_body_link(name):
    path, model, geom = _load(name)
    root = ET.parse(path).getroot()
    moving_children = {j.find("child").get("link") for j in root.iter("joint") if j.get("type") != "fixed"}
    children = {j.find("child").get("link") for j in root.iter("joint")}
    roots = {link.get("name") for link in root.iter("link")} - children
    body_links = moving_children | roots
    for link in root.iter("link"):
        has = link.find("collision") is not None
        if link.get("name") in body_links:
            assert has, f"{name}: link {link.get('name')} has no collision geometry"
        for c in link.iter("collision"):
            g = c.find("geometry")
            assert g is not None and g[0].tag in ("box", "cylinder", "sphere"), "only simple shapes, no meshes"
    # pinocchio/coal see a geometry object on every joint (0 = base) of the chain.
    assert {g.parentJoint for g in geom.geometryObjects} == set(range(model.njoints))


@pytest.mark.parametrize("name", sorted(ROBOTS))
def test_no_self_collision_at_home_between_non_adjacent_links(name):
    _, model, geom = _load(name)
    geom.addAllCollisionPairs()
    gdata = pin.GeometryData(geom)
    data = model.createData()
    q = np.asarray(ROBOTS[name]["home"])
    pin.computeCollisions(model, data, geom, gdata, q, False)
    hits = []
    for k, cp in enumerate(geom.collisionPairs):
        a, b = geom.geometryObjects[cp.first], geom.geometryObjects[cp.second]
        if abs(a.parentJoint - b.parentJoint) > 1 and gdata.collisionResults[k].isCollision():
            hits.append((a.name, b.name))
    assert not hits
    # And a folded pose does collide: the geometry is not vanishingly small.
    if name == "ur5e":
        q = np.array([0.0, -np.pi / 2, np.pi - 0.05, 0.0, 0.0, 0.0])  # forearm folded onto the upper arm
        pin.computeCollisions(model, data, geom, gdata, q, False)
        assert any(
            gdata.collisionResults[k].isCollision()
            for k, cp in enumerate(geom.collisionPairs)
            if abs(geom.geometryObjects[cp.first].parentJoint - geom.geometryObjects[cp.second].parentJoint) > 1
        )


def test_board_fixture_is_the_dataset_board_block():
    raw = json.loads((FIX / "boards" / "charuco_a4.json").read_text())
    assert set(raw) == {"kind", "squares", "square_m", "marker_m", "dictionary", "legacy"}
    assert raw["kind"] == "charuco"
    spec = BoardSpec(tuple(raw["squares"]), raw["square_m"], raw["marker_m"], raw["dictionary"], raw["legacy"])
    assert spec.corners_board().shape == ((11 - 1) * (8 - 1), 3)
    assert spec.size_m == pytest.approx((0.22, 0.16))
