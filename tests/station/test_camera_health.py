"""Camera health during an acquisition (issue "Keeping a cell calibrated", Unattended runs): every
capture must be a fresh frame of the arm's current pose. A frozen camera, a camera that hands out
an old frame under a new time stamp, and a camera that is not on this arm are caught at the second
view, recaptured per [retries] capture, then the run stops naming the camera (exit 4, the arm's
stop confirmed, the shots before it kept). A board bumped by 1 mm does not trip the check (that is
the calibration gates' job)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from typer.testing import CliRunner

from drivers.protocols import Still
from mocks.sim_camera import SimCamera
from mocks.sim_station import build_sim_station
from station.acquire import AcquisitionFailed, acquire
from station.cli import app
from station.config import RetryConfig, parse_config
from station.dataset import load_dataset

TS = 50.0
CAMERA = "camera sim://ur5e?seed=0"


def _views(folder):
    return sorted(int(s.extra["view"]) for s in load_dataset(folder).shots)


class _Lagging:
    """A camera driver whose buffer is one frame behind from capture number ``from_capture`` on:
    it returns the previous frame's image with a NEW time stamp (so the time stamp cannot tell)."""

    def __init__(self, inner: SimCamera, from_capture: int) -> None:
        self._inner = inner
        self._from = from_capture
        self._n = 0
        self._prev: Still | None = None
        self.address = inner.address

    def capture(self) -> Still:
        s = self._inner.capture()
        self._n += 1
        out = s if self._n < self._from or self._prev is None else Still(self._prev.image, s.timestamp_s, s.settings,
                                                                        self._prev.meta)
        self._prev = s
        return out

    def __getattr__(self, name):
        return getattr(self._inner, name)


def test_a_frozen_camera_is_caught_at_the_next_view_and_stops_the_run_naming_it(tmp_path):
    out = tmp_path / "ds"
    r = CliRunner().invoke(app, ["acquire", "--sim", "--views", "5", "--time-scale", str(TS), "--out", str(out),
                                 "--sim-fault", "camera-stuck@3"])
    assert r.exit_code == 4, r.output
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output
    err = errors[0]
    assert f"{CAMERA}: it returned a frame no newer than view 1's (a frozen or stale frame)" in err
    assert "stopped after 2 capture(s)" in err and "the arm is stopped" in err  # retries.capture = 1
    assert _views(out) == [0, 1]  # views 1 and 2 (counted from 1) kept; the stuck one not recorded
    # The fault does not fire again on resume: the dataset is completed.
    r = CliRunner().invoke(app, ["acquire", "--resume", str(out), "--time-scale", str(TS)])
    assert r.exit_code == 0, r.output
    assert _views(out) == [0, 1, 2, 3, 4]


def test_a_camera_handing_out_old_frames_under_new_time_stamps_is_recaptured_then_stopped(tmp_path):
    # capture.retries = 1: the recapture at a lagging view is the frame of the first attempt at
    # that view, taken with the arm there: usable, and the retry is recorded with its reason.
    with build_sim_station("sim", seed=0, time_scale=TS, views=4) as st:
        cfg = parse_config(st.config, "<sim>")
        cam = _Lagging(st.camera, from_capture=3)  # views 0, 1 fine; from view 2 one frame behind
        acquire(cfg, st.robot, cam, tmp_path / "ds", clock=st.clock)
    ds = load_dataset(tmp_path / "ds")
    assert _views(tmp_path / "ds") == [0, 1, 2, 3]
    ex = {int(s.extra["view"]): s.extra for s in ds.shots}
    assert "retries" not in ex[0] and "retries" not in ex[1]
    for v in (2, 3):
        assert ex[v]["retries"] == {"capture": 1}
        assert ex[v]["retry_reasons"][0].startswith(f"its frame does not follow the arm from view {v - 1} to view {v}")
    # What was recorded at a recaptured view is the arm's pose there, not the previous view's.
    for s in ds.shots:
        T_true = np.asarray(s.extra["sim_true_T_board_camera"])
        assert np.allclose(T_true, st.world.true_T_board_camera(np.asarray(s.extra["sim_q_true"])), atol=1e-9)
        assert np.linalg.norm(np.asarray(s.extra["sim_q_true"]) - s.q) < 1e-4

    # No retries allowed: the run stops at the first lagging view, naming the camera.
    with build_sim_station("sim", seed=0, time_scale=TS, views=4) as st:
        cfg = replace(parse_config(st.config, "<sim>"), retries=RetryConfig(capture=0))
        with pytest.raises(AcquisitionFailed) as e:
            acquire(cfg, st.robot, _Lagging(st.camera, from_capture=3), tmp_path / "ds0", clock=st.clock)
    msg = str(e.value)
    assert msg.startswith(f"{CAMERA}: its frame does not follow the arm from view 1 to view 2: the nominal model moved")
    assert "a camera not on this arm" in msg and "stopped after 1 capture(s)" in msg and e.value.exit_code == 4
    assert _views(tmp_path / "ds0") == [0, 1]


def test_a_camera_that_is_not_on_this_arm_is_caught_at_the_second_view(tmp_path):
    with build_sim_station("sim", seed=0, time_scale=TS, views=4) as st:
        cfg = parse_config(st.config, "<sim>")
        q_parked = st.sim_robot.true_joints().copy()
        # Another arm's camera: it renders the same world, but from an arm parked where this one started.
        other = SimCamera(st.camera.address, st.world, lambda: q_parked, clock=st.clock, seed=1)
        with pytest.raises(AcquisitionFailed) as e:
            acquire(cfg, st.robot, other, tmp_path / "ds", clock=st.clock)
    msg = str(e.value)
    assert f"{CAMERA}: its frame does not follow the arm from view 0 to view 1" in msg
    assert "stopped after 2 capture(s)" in msg and "the arm is stopped" in msg and e.value.exit_code == 4
    assert _views(tmp_path / "ds") == [0]  # only the first view: nothing to compare it with yet


def test_a_board_bumped_by_1_mm_does_not_trip_the_camera_check(tmp_path):
    out = tmp_path / "ds"
    r = CliRunner().invoke(app, ["acquire", "--sim", "--views", "5", "--time-scale", str(TS), "--out", str(out),
                                 "--sim-fault", "board-bump@3:1"])
    assert r.exit_code == 0, r.output
    ds = load_dataset(out)
    assert _views(out) == [0, 1, 2, 3, 4]
    assert not any("retry_reasons" in s.extra for s in ds.shots)
    assert json.loads((out / "dataset.json").read_text())["acquisition"]["runs"][-1]["status"] == "complete"
