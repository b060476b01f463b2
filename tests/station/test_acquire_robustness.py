"""Acquisition robustness: a config without [board.pose] (estimated at the start pose), and a view the robot refuses."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from calib.se3 import rotation_angle
from mocks.sim_station import build_sim_station
from station.acquire import acquire
from station.config import parse_config
from station.dataset import load_dataset
from station.errors import ConfigError


def _config_without_pose(st):
    raw = copy.deepcopy(st.config)
    raw["board"].pop("pose")
    cfg = parse_config(raw, "<sim, no board pose>")
    assert cfg.board.pose is None
    return cfg


def test_board_pose_estimated_at_the_start_pose_then_planned_and_acquired(tmp_path):
    with build_sim_station("sim", seed=2, time_scale=50.0, views=6) as st:
        cfg = _config_without_pose(st)
        res = acquire(cfg, st.robot, st.camera, tmp_path / "ds", simulated=True)
        world = st.world
    assert res.new_shots == 6
    ds = load_dataset(tmp_path / "ds")
    est = np.asarray(ds.extra["board_pose_estimate"]["T_base_board"])
    T_true = world.T_base_board
    # Only the rough mount and the nominal kinematics stand between the estimate and the truth.
    assert np.linalg.norm(est[:3, 3] - T_true[:3, 3]) < 0.03
    assert rotation_angle(T_true[:3, :3].T @ est[:3, :3]) < np.deg2rad(4)
    # The saved config carries the estimate, so --resume plans nothing new.
    saved = ds.extra["station_config"]["board"]["pose"]
    assert np.allclose(saved["xyz_m"], est[:3, 3])


def test_board_not_visible_at_start_is_a_clear_config_error(tmp_path):
    with build_sim_station("sim", seed=2, time_scale=50.0, views=6) as st:
        cfg = _config_without_pose(st)
        st.camera.occlude_next()
        with pytest.raises(ConfigError, match=r"board\.pose"):
            acquire(cfg, st.robot, st.camera, tmp_path / "ds", simulated=True)
    assert not (tmp_path / "ds" / "dataset.json").exists()


class _Refuses:
    """A Robot that refuses (before moving) the move to one planned view, like a KUKA RSI driver
    whose correction limits do not reach it; everything else goes to the simulated robot."""

    def __init__(self, inner, refuse_q):
        self._inner, self._refuse_q = inner, refuse_q

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def move_joints_async(self, q, speed, accel):
        from drivers.errors import MoveRefusedError

        if np.allclose(q, self._refuse_q):
            raise MoveRefusedError(f"robot {self._inner.address}: axis A6 would need a total correction of -136 deg")
        return self._inner.move_joints_async(q, speed, accel)


def test_a_refused_view_is_skipped_and_the_acquisition_goes_on(tmp_path):
    from calib.planning import Plan

    with build_sim_station("sim", seed=2, time_scale=50.0, views=5) as st:
        cfg = parse_config(st.config, "<sim>")
        from station.acquire import plan_acquisition

        st.robot.connect()
        plan: Plan = plan_acquisition(cfg, st.world.camera, st.robot.read_joints())
        robot = _Refuses(st.robot, plan.views[2].q)
        res = acquire(cfg, robot, st.camera, tmp_path / "ds", simulated=True)
    # The refused view is skipped, and replaced by a topped-up view 5: 5 views recorded.
    assert res.new_shots == 5 and not res.error
    (skipped,) = res.skipped
    assert skipped.view == 2 and "refused by the robot" in skipped.reason and "A6" in skipped.reason
    ds = load_dataset(tmp_path / "ds")
    assert sorted(int(s.extra["view"]) for s in ds.shots) == [0, 1, 3, 4, 5]
    assert "refused" in ds.extra["skipped"]["2"] and ds.extra["topup"]["retired"] == [2]
