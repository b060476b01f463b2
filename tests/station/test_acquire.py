"""Acquisition on the simulated station: a dataset that loads, one shot per feasible planned view,
the plan saved before the first motion, unsafe targets never sent, a hidden board retried once
then skipped with its reason, faults and interrupts (also SIGINT / SIGKILL of the real command)
leaving a valid dataset that --resume completes with every view exactly once."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from calib.errors import StationError
from calib.planning import Plan
from mocks.sim_station import build_sim_station
from station.acquire import (
    AcquisitionFailed,
    AcquisitionInterrupted,
    NullProgress,
    StopRequest,
    acquire,
    plan_acquisition,
    resume,
    sigint_stops,
    summary_lines,
)
from station.config import WorkspaceBox, parse_config
from station.dataset import load_dataset
from station.safety import SafetyError, SafetyGuard

ROOT = Path(__file__).resolve().parents[2]
TS = 50.0  # simulated seconds per wall second
VIEWS = 6


def _station(seed=0, views=VIEWS):
    return build_sim_station("sim", seed=seed, time_scale=TS, views=views)


def _cfg(st, **changes):
    cfg = parse_config(st.config, "<sim>")
    return replace(cfg, **changes) if changes else cfg


def _views(ds):
    return sorted(int(s.extra["view"]) for s in ds.shots)


class _Spy:
    """A Robot that delegates to the sim and lets a test look at every move command first."""

    def __init__(self, inner, on_move):
        self._inner = inner
        self._on_move = on_move

    def __getattr__(self, name):
        return getattr(self._inner, name)

    def move_joints_async(self, q, speed, accel):
        self._on_move(np.asarray(q))
        return self._inner.move_joints_async(q, speed, accel)


class _Hook(NullProgress):
    """Progress that calls fn(outcome, n_done) after every view."""

    def __init__(self, fn):
        self.fn = fn
        self.n = 0

    def end(self, outcome):
        self.n += 1
        self.fn(outcome, self.n)


def test_acquire_writes_a_dataset_with_one_shot_per_planned_view(tmp_path):
    out = tmp_path / "ds"
    with _station() as st:
        cfg = _cfg(st)
        seen_plan_at_first_move = []

        def on_move(q):
            if not seen_plan_at_first_move:
                meta = json.loads((out / "dataset.json").read_text())
                seen_plan_at_first_move.append("plan" in meta and len(meta["plan"]["views"]) > 0)

        robot = _Spy(st.robot, on_move)
        r = acquire(cfg, robot, st.camera, out, clock=st.clock)
    assert seen_plan_at_first_move == [True]
    ds = load_dataset(out)  # validates every line, image and the URDF copy
    plan = Plan.from_dict(ds.extra["plan"])
    assert len(plan.views) == VIEWS == r.planned
    assert r.new_shots == VIEWS and r.shot_views == tuple(range(VIEWS)) and not r.skipped
    assert _views(ds) == list(range(VIEWS)) and [s.id for s in ds.shots] == list(range(VIEWS))
    assert ds.robot.joints == st.world.joint_names
    assert (out / "shots.jsonl").read_text().count("\n") == VIEWS
    for s in ds.shots:
        e = s.extra
        # q as the controller read it at capture: the true joints + encoder noise (1e-5 rad).
        assert np.max(np.abs(s.q - np.array(e["sim_q_true"]))) < 1e-4
        # ... near the planned target (the controller moves where it is told).
        assert np.max(np.abs(s.q - plan.views[e["view"]].q)) < 1e-3
        assert e["settle_s"] >= cfg.settle.dwell_s and e["move_s"] > 0 and e["attempts"] == 1
        assert e["n_corners"] >= 8 and (out / s.image).is_file()
    # The saved config rebuilds the same station config.
    assert ds.extra["station_config"]["robot"]["address"] == cfg.robot.address
    run = ds.extra["acquisition"]["runs"][-1]
    assert run["status"] == "complete" and run["shots"] == VIEWS


def test_a_plan_outside_the_workspace_is_refused_before_any_motion(tmp_path):
    with _station() as st:
        # The floor just below the camera at home (0.25 m above the board): every view (0.2 m) is under it.
        z_home = min(p[2] for p in SafetyGuard.from_config(_cfg(st)).points(st.world.q_home))
        cfg = _cfg(st, workspace=WorkspaceBox((-1.0, -1.0, z_home - 0.01), (1.0, 1.0, 1.5)), workspace_margin_m=0.0)
        # The planner keeps the views inside the guard's box: none can be planned.
        with pytest.raises(StationError, match=r"no view can be planned: planned 0 of 6 .*outside_workspace"):
            acquire(cfg, st.robot, st.camera, tmp_path / "ds", clock=st.clock)
        assert st.sim_robot.commands == [] and not st.sim_robot.state().motion_enabled
        assert np.allclose(st.sim_robot.true_joints(), st.world.q_home)
        assert not (tmp_path / "ds" / "dataset.json").exists()


def test_an_arm_starting_outside_the_box_is_refused(tmp_path):
    with _station() as st:
        cfg = _cfg(st, workspace=WorkspaceBox((-1.0, -1.0, 0.05), (0.1, 1.0, 1.5)))  # home is at x > 0.3
        with pytest.raises(SafetyError, match=r"current position .* outside the workspace box.*jog the arm inside first"):
            acquire(cfg, st.robot, st.camera, tmp_path / "ds", clock=st.clock)
        assert st.sim_robot.commands == []


def test_a_box_cutting_through_the_views_is_planned_around_and_never_left(tmp_path):
    """A box whose floor cuts through the views of the default plan: the acquisition plans within
    it (views and the moves between them), records every view, and never sends a target whose
    path the guard refuses."""
    with _station() as st:
        cfg = _cfg(st)
        model = st.camera.intrinsics()
        plan = plan_acquisition(cfg, model, st.world.q_home)
        guard = SafetyGuard.from_config(cfg)
        low = np.array([min(p[2] for p in guard.points(v.q)) for v in plan.views])  # flange or camera
        # Cut the box between the views' lowest points: the lower views fall outside.
        z_cut = float(np.median(low))
        lo = np.array(cfg.workspace.min_m)
        lo[2] = z_cut - cfg.workspace_margin_m
        cfg = replace(cfg, workspace=WorkspaceBox(tuple(lo), cfg.workspace.max_m))
        outside = {i for i, z in enumerate(low) if z < z_cut}
        assert 0 < len(outside) < len(plan.views)
        sent = []
        robot = _Spy(st.robot, lambda q: sent.append(q))
        r = acquire(cfg, robot, st.camera, tmp_path / "ds", clock=st.clock)
    g2 = SafetyGuard.from_config(cfg)
    prev = st.world.q_home
    for q in sent:  # every move sent stays inside the box, all along its path
        g2.check_move(prev, q)
        prev = q
    assert not r.skipped and r.new_shots == VIEWS == len(sent)
    ds = load_dataset(tmp_path / "ds")
    planned = Plan.from_dict(ds.extra["plan"])
    assert planned.options is not None and planned.options.workspace == g2.box
    assert all(min(p[2] for p in g2.points(v.q)) >= z_cut for v in planned.views)


def test_hidden_board_is_retried_once_then_the_view_skipped_and_resume_retakes_it(tmp_path):
    out = tmp_path / "ds"
    with _station() as st:
        # Frames 1-2 (view 0, both tries) and 3 (view 1, first try) show no board.
        st.camera.occlude_next(3)
        r = acquire(_cfg(st), st.robot, st.camera, out, clock=st.clock, top_up_rounds=0)
        assert st.camera.frames == VIEWS + 2
    assert [o.view for o in r.skipped] == [0]
    assert r.skipped[0].reason.startswith("board not detected after 2 captures:")
    ds = load_dataset(out)
    assert _views(ds) == list(range(1, VIEWS))
    assert ds.extra["skipped"]["0"] == r.skipped[0].reason
    by_view = {s.extra["view"]: s for s in ds.shots}
    assert by_view[1].extra["attempts"] == 2 and by_view[2].extra["attempts"] == 1
    # Resume retakes the skipped view; nothing is taken twice.
    with _station() as st:
        r2 = resume(out, st.robot, st.camera, clock=st.clock)
    assert r2.new_shots == 1 and r2.remaining == 0
    ds = load_dataset(out)
    assert _views(ds) == list(range(VIEWS)) and ds.extra["skipped"] == {}


def test_a_skipped_view_is_replaced_by_a_top_up_and_resume_has_nothing_left(tmp_path):
    """View 0 shows no board (both captures): the run plans one replacement view from where the arm
    is (view 6 of the saved plan, overlapping no recorded view), records it, and says so; the
    dataset holds 6 views; resume does not retake the retired view 0."""
    out = tmp_path / "ds"
    with _station() as st:
        st.camera.occlude_next(2)
        r = acquire(_cfg(st), st.robot, st.camera, out, clock=st.clock)
    assert [o.view for o in r.skipped] == [0] and r.new_shots == VIEWS and r.remaining == 0
    assert r.planned == VIEWS and any(n.startswith("topping up (round 1 of at most 3): 5 of 6") for n in r.notes)
    assert any("topping up" in line for line in summary_lines(r))
    ds = load_dataset(out)
    assert _views(ds) == list(range(1, VIEWS + 1))
    plan = Plan.from_dict(ds.extra["plan"])
    assert len(plan.views) == VIEWS + 1
    topup = ds.extra["topup"]
    assert topup["target"] == VIEWS and topup["retired"] == [0] and topup["rounds"][0]["views"] == [VIEWS, VIEWS]
    assert topup["rounds"][0]["seed"] != plan.options.seed
    # The replacement is a new view: neither direction and target both close to a recorded one.
    new = plan.views[VIEWS]
    for v in plan.views[1:VIEWS]:
        close_dir = float(new.direction @ v.direction) > np.cos(np.deg2rad(plan.options.min_separation_deg))
        assert not (close_dir and np.linalg.norm(new.target_board - v.target_board) < plan.options.min_target_separation_m)
    assert ds.extra["acquisition"]["runs"][-1]["notes"] == list(r.notes)
    with _station() as st:
        r2 = resume(out, st.robot, st.camera, clock=st.clock)
    assert r2.new_shots == 0 and r2.remaining == 0 and st.sim_robot.commands == []


def test_topping_up_stops_at_its_limit_and_says_so(tmp_path):
    """A camera that shows no board after the second shot: 2 of 3 views recorded, each top-up
    round's view skipped too; after the rounds allowed the run stops and says how far it got; the
    replaced views are retired in the dataset, the last replacement is left for resume."""
    class HideAfterTwo(NullProgress):
        shots = 0

        def end(self, outcome):
            self.shots += outcome.status == "shot"
            if self.shots == 2:
                st.camera.occlude_next(10**6)

    out = tmp_path / "ds"
    with _station(views=3) as st:
        r = acquire(_cfg(st), st.robot, st.camera, out, clock=st.clock, top_up_rounds=2, progress=HideAfterTwo())
    assert r.new_shots == 2 and r.remaining == 1
    assert r.notes[-1] == "topping up stopped after 2 round(s) (the limit): 2 of 3 views recorded"
    topup = load_dataset(out).extra["topup"]
    assert len(topup["rounds"]) == 2 and topup["retired"] == [2, 3]
    assert len(Plan.from_dict(load_dataset(out).extra["plan"]).views) == 5


def test_protective_stop_fails_cleanly_and_resume_completes(tmp_path):
    out = tmp_path / "ds"
    with _station() as st:
        st.sim_robot.inject_protective_stop(at_fraction=0.5, on_move=3)
        with pytest.raises(AcquisitionFailed) as e:
            acquire(_cfg(st), st.robot, st.camera, out, clock=st.clock)
        msg = str(e.value)
        assert "robot sim://ur5e" in msg and "protective stop" in msg and "; the arm is stopped; " in msg
        assert f"resume with: station acquire --resume {out}" in msg and "\n" not in msg
        assert e.value.exit_code == 4
        assert st.sim_robot.stop_count >= 1 and not st.sim_robot.state().moving
    ds = load_dataset(out)
    assert _views(ds) == [0, 1]
    assert ds.extra["acquisition"]["runs"][-1]["status"] == "failed"
    with _station() as st:
        r = resume(out, st.robot, st.camera, clock=st.clock)
    assert r.resumed and r.new_shots == VIEWS - 2
    assert _views(load_dataset(out)) == list(range(VIEWS))


def test_a_failed_capture_is_retried_per_the_policy_and_reported(tmp_path):
    with _station(views=3) as st:
        st.camera.fail_next(1)  # retries.capture = 1: the second try works
        r = acquire(_cfg(st), st.robot, st.camera, tmp_path / "ds", clock=st.clock)
    assert r.new_shots == 3 and r.retries == {"capture": 1}
    ds = load_dataset(tmp_path / "ds")
    first = ds.shots[0].extra
    assert first["attempts"] == 2 and first["retries"] == {"capture": 1}
    assert first["retry_reasons"][0].startswith("capture failed (camera sim://ur5e?seed=0: capture failed")
    assert "retries" not in ds.shots[1].extra
    assert ds.extra["acquisition"]["runs"][-1]["retries"] == {"capture": 1}


def test_camera_fault_beyond_the_retries_names_the_camera_and_the_confirmed_stop(tmp_path):
    with _station() as st:
        st.camera.fail_next(2)
        with pytest.raises(AcquisitionFailed, match=r"camera sim://ur5e\?seed=0: capture failed") as e:
            acquire(_cfg(st), st.robot, st.camera, tmp_path / "ds", clock=st.clock)
    assert "; the arm is stopped; " in str(e.value) and e.value.exit_code == 4 and e.value.stopped
    assert load_dataset(tmp_path / "ds").shots == ()


def test_sigint_stops_the_arm_at_once_and_resume_completes(tmp_path):
    out = tmp_path / "ds"
    with build_sim_station("sim", seed=0, time_scale=5.0, views=VIEWS) as st:
        stop = StopRequest()
        sent = threading.Event()

        def after(outcome, n):
            if n == 2 and not sent.is_set():
                sent.set()
                # Ctrl-C while the arm is on its way to the third view.
                threading.Timer(0.1, lambda: os.kill(os.getpid(), signal.SIGINT)).start()

        with pytest.raises(AcquisitionInterrupted, match=f"interrupted: the arm is stopped; .*resume with: station acquire --resume {out}"):
            with sigint_stops(st.robot, stop):
                acquire(_cfg(st), st.robot, st.camera, out, clock=st.clock, stop=stop, progress=_Hook(after))
        assert stop.is_set() and st.sim_robot.stop_count >= 1
        assert not st.sim_robot.state().moving
        n_sent = len(st.sim_robot.commands)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    ds = load_dataset(out)
    assert _views(ds) == [0, 1] and n_sent == 3
    with _station() as st:
        resume(out, st.robot, st.camera, clock=st.clock)
    assert _views(load_dataset(out)) == list(range(VIEWS))


def test_temperature_from_the_instrument(tmp_path):
    from drivers.registry import open_instrument
    from mocks.serial_instrument import start_serial_simulator
    from station.config import InstrumentConfig

    sim = start_serial_simulator(seed=1)
    inst = open_instrument(f"serial://{sim.port}")
    try:
        with _station(views=2) as st:
            cfg = _cfg(st, instrument=InstrumentConfig(f"serial://{sim.port}"))
            acquire(cfg, st.robot, st.camera, tmp_path / "ds", clock=st.clock, instrument=inst)
    finally:
        inst.close()
        sim.stop()
    temps = [s.extra["temperature_c"] for s in load_dataset(tmp_path / "ds").shots]
    assert len(temps) == 2 and all(15.0 < t < 35.0 for t in temps)


def test_existing_dataset_is_not_overwritten(tmp_path):
    from station.errors import DatasetError

    with _station(views=1) as st:
        acquire(_cfg(st), st.robot, st.camera, tmp_path / "ds", clock=st.clock)
        with pytest.raises(DatasetError, match="already holds a dataset; continue it with `station acquire --resume"):
            acquire(_cfg(st), st.robot, st.camera, tmp_path / "ds", clock=st.clock)


# ---------------------------------------------------------------------------------------------
# The real command, killed mid-way


STATION = [sys.executable, "-m", "station.cli"]


def _lines(path: Path) -> int:
    try:
        return path.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def _start_and_wait(out: Path, views: int, n_lines: int) -> subprocess.Popen:
    p = subprocess.Popen(
        STATION + ["acquire", "--sim", "--views", str(views), "--time-scale", "4", "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    deadline = time.monotonic() + 60
    while _lines(out / "shots.jsonl") < n_lines:
        assert p.poll() is None, p.communicate()
        assert time.monotonic() < deadline, "acquisition did not progress"
        time.sleep(0.02)
    return p


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_killed_command_resumes_to_every_view_exactly_once(tmp_path, sig):
    out = tmp_path / "ds"
    views = 7
    p = _start_and_wait(out, views, 2)
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=30)
    if sig == signal.SIGINT:
        assert p.returncode == 130, (stdout, stderr)
        last = [ln for ln in stderr.strip().splitlines() if ln.strip()][-1]
        assert last.startswith("interrupted: the arm is stopped;") and f"station acquire --resume {out}" in last
    else:
        assert p.returncode == -signal.SIGKILL
    mid = load_dataset(out, check_images=False)
    assert 2 <= len(mid.shots) < views
    r = subprocess.run(STATION + ["acquire", "--resume", str(out), "--time-scale", "50"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert f"{views} of {views} planned views recorded" in r.stdout
    ds = load_dataset(out)
    assert _views(ds) == list(range(views))
    assert len({s.id for s in ds.shots}) == views == (out / "shots.jsonl").read_text().count("\n")


def test_command_fault_is_one_line_naming_the_robot_and_resumes(tmp_path):
    out = tmp_path / "ds"
    r = subprocess.run(STATION + ["acquire", "--sim", "--views", "4", "--time-scale", "50", "--sim-fault", "pstop@3",
                                  "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 4, r.stderr  # a device fault, the arm's stop confirmed
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: robot sim://ur5e?seed=0&time_scale=50: protective stop at 50% of move 3;")
    assert "; the arm is stopped; " in last
    assert last.endswith(f"resume with: station acquire --resume {out}")
    assert _views(load_dataset(out)) == [0, 1]
    r = subprocess.run(STATION + ["acquire", "--resume", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert _views(load_dataset(out)) == [0, 1, 2, 3]


def test_command_line_errors_are_one_line():
    r = subprocess.run(STATION + ["acquire", "--sim"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip() == "error: --out DATASET is required for a new acquisition"
    r = subprocess.run(STATION + ["acquire", "--sim", "--resume", "x", "--out", "y"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "give exactly one of --config FILE, --sim or --resume DATASET" in r.stderr


# ---------------------------------------------------------------------------------------------
# The other commands of this area


def test_every_command_has_help_with_examples():
    from typer.testing import CliRunner

    from station.cli import app

    runner = CliRunner()
    for args in (["acquire"], ["robot", "status"], ["robot", "move"], ["camera", "capture"], ["sim", "ur"], ["sim", "kuka"]):
        r = runner.invoke(app, args + ["--help"])
        assert r.exit_code == 0, (args, r.output)
        assert "Examples" in r.output and f"station {' '.join(args)}" in r.output, args


def test_robot_and_camera_commands_on_the_sim_config(tmp_path):
    import cv2

    cfg = str(ROOT / "fixtures" / "stations" / "sim.toml")
    r = subprocess.run(STATION + ["robot", "status", "--config", cfg], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and "shoulder_pan_joint" in r.stdout and "flange" in r.stdout, r.stderr
    # Under the table: refused, one line, nothing moved.
    r = subprocess.run(STATION + ["robot", "move", "--config", cfg, "--deg", "--joints", "28,-180,-77,110,-90,-164"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "outside the workspace box" in r.stderr
    r = subprocess.run(STATION + ["robot", "move", "--config", cfg, "--deg", "--joints", "30,-120,-80,110,-90,-160"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("reached: 30.0"), r.stderr
    out = tmp_path / "still.png"
    r = subprocess.run(STATION + ["camera", "capture", "--config", cfg, "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0 and "board detected:" in r.stdout, r.stderr
    img = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert img.shape == (1080, 1920)
