"""Station folder: the atomic `current` pointer, the exclusive lock (held, stale after kill -9),
abandoned runs, the model store against corrupted folders, and the [acceptance] / [sim] tables."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from station.config import AcceptanceConfig, parse_acceptance, parse_sim
from station.errors import ConfigError
from station.history import ModelStoreError, list_models, load_model
from station.stationdir import StationDir, StationLockedError, atomic_write, init_station

PY = sys.executable


def _folder(tmp_path):
    return init_station(tmp_path / "st", "[sim]\nrobot = \"sim\"\n")


def _spawn(code: str) -> subprocess.Popen:
    return subprocess.Popen([PY, "-c", textwrap.dedent(code)], stdout=subprocess.PIPE, text=True)


def test_current_switch_survives_kill_9_at_any_moment(tmp_path):
    sd = _folder(tmp_path)
    for mid in ("a", "b"):
        (sd.models_dir / mid).mkdir()
    sd.set_current("a", "test")
    # A process flipping `current` as fast as it can, killed at random moments: the file must
    # always name a whole model id, never be empty or half-written.
    for delay in (0.05, 0.11, 0.23):
        p = _spawn(f"""
            from station.stationdir import StationDir
            sd = StationDir.open({str(sd.root)!r})
            print("ready", flush=True)
            while True:
                for m in ("a", "b"):
                    sd.set_current(m, "flip")
        """)
        assert p.stdout.readline().strip() == "ready"
        time.sleep(delay)
        p.send_signal(signal.SIGKILL)
        p.wait()
        assert sd.current_file.read_text() in ("a\n", "b\n")
        assert sd.current_id() in ("a", "b")
    leftovers = [f for f in os.listdir(sd.root) if f.startswith(".current")]
    assert len(leftovers) <= 3  # at most the temp file of each killed writer, never read as current
    events = sd.history()
    assert events and all(e["event"] == "current" for e in events)


def test_atomic_write_replaces_whole_file(tmp_path):
    p = tmp_path / "f.json"
    atomic_write(p, "old")
    atomic_write(p, "new content")
    assert p.read_text() == "new content"
    assert [f.name for f in tmp_path.iterdir()] == ["f.json"]


def test_lock_held_refuses_naming_the_holder(tmp_path):
    sd = _folder(tmp_path)
    with sd.lock("station recalibrate"):
        with pytest.raises(StationLockedError) as e:
            sd.lock("station check").acquire()
        assert f"pid {os.getpid()}" in str(e.value) and "station recalibrate" in str(e.value)
    with sd.lock("station check") as lk:  # released: free again, and nothing stale
        assert lk.stale is None


def test_stale_lock_of_a_killed_process_is_detected_and_said(tmp_path):
    sd = _folder(tmp_path)
    p = _spawn(f"""
        import time
        from station.stationdir import StationDir
        lk = StationDir.open({str(sd.root)!r}).lock("station recalibrate").acquire()
        print("locked", flush=True)
        time.sleep(60)
    """)
    assert p.stdout.readline().strip() == "locked"
    with pytest.raises(StationLockedError, match=f"pid {p.pid}"):
        sd.lock("station check").acquire()
    p.send_signal(signal.SIGKILL)
    p.wait()
    with sd.lock("station check") as lk:
        msg = lk.stale_message()
    assert msg is not None and f"pid {p.pid}" in msg and "no longer running" in msg


def test_abandoned_run_is_marked_incomplete_not_resumed(tmp_path):
    sd = _folder(tmp_path)
    p = _spawn("import time; print('x', flush=True); time.sleep(60)")
    p.stdout.readline()
    run = sd.new_run("recalibrate")
    run.update(pid=p.pid, pid_start=None)  # as if that process had made it
    assert sd.mark_abandoned_runs() == []  # alive: left alone
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert sd.mark_abandoned_runs() == [run.id]
    info = run.info()
    assert info["status"] == "incomplete" and "not resumed" in info["reason"]
    assert sd.mark_abandoned_runs() == []


def test_corrupted_model_folders_are_named_and_do_not_hide_the_others(tmp_path):
    sd = _folder(tmp_path)
    good = sd.models_dir / "20260101-000000"
    bad_json = sd.models_dir / "20260102-000000"
    missing = sd.models_dir / "20260103-000000"
    for d in (good, bad_json, missing):
        d.mkdir()
    (good / "model.json").write_text(json.dumps({"format": "station.model/1", "held_out": {"n": 3}}))
    (good / "verdict.json").write_text(json.dumps({"verdict": "accepted", "reason": "ok"}))
    (bad_json / "model.json").write_text('{"format": "station.model/1", ')  # truncated
    (bad_json / "verdict.json").write_text(json.dumps({"verdict": "accepted"}))
    (sd.models_dir / ".incoming-x-1").mkdir()  # a killed publisher's leftover: not a model
    rows = list_models(sd)
    assert [r[0] for r in rows] == [good.name, bad_json.name, missing.name]
    assert rows[0][1] is not None and rows[0][1].accepted
    assert rows[1][1] is None and "model.json: model record is not valid JSON" in rows[1][2] and str(bad_json) in rows[1][2]
    assert rows[2][1] is None and "missing" in rows[2][2]
    with pytest.raises(ModelStoreError, match="no such model"):
        load_model(sd, "nope")
    with pytest.raises(ModelStoreError, match=r"field .robot. missing"):
        rows[0][1].kinematics()


def test_station_folder_open_errors(tmp_path):
    from station.stationdir import StationDirError

    with pytest.raises(StationDirError, match="no such station folder"):
        StationDir.open(tmp_path / "none")
    with pytest.raises(StationDirError, match=r"station\.toml missing"):
        StationDir.open(tmp_path)


def test_acceptance_table_units_defaults_and_errors():
    a = parse_acceptance({"max_position_error_mm": 0.3, "max_rotation_error_mrad": 0.7, "max_change_mm": 2})
    assert a.max_position_error_m == pytest.approx(3e-4) and a.max_rotation_error_rad == pytest.approx(7e-4)
    assert a.max_change_m == pytest.approx(2e-3) and a.max_change_rad == AcceptanceConfig().max_change_rad
    assert parse_acceptance(a.to_dict()) == a and parse_acceptance(a.to_toml_dict()) == a
    assert parse_acceptance({}) == AcceptanceConfig()
    with pytest.raises(ConfigError, match=r"\[acceptance\] unknown key 'max_pos'"):
        parse_acceptance({"max_pos": 1})
    with pytest.raises(ConfigError, match="gives both"):
        parse_acceptance({"max_position_error_mm": 1, "max_position_error_m": 0.001})
    with pytest.raises(ConfigError, match="significance"):
        parse_acceptance({"check_alpha": 0.7})


def test_sim_table_drift_and_faults():
    s = parse_sim({"robot": "ur", "seed": 4, "drift": {"mount_shift_mm": 0.5, "mount_tilt_mrad": 1,
                                                     "joint_offset_mrad": {"elbow_joint": 0.2}},
                   "fault": {"faults": ["board-bump@10:1", "pstop@3"]}})
    assert s.robot == "ur" and s.seed == 4 and s.faults == ("board-bump@10:1", "pstop@3")
    assert s.drift.mount_shift_m == pytest.approx(5e-4) and s.drift.mount_tilt_rad == pytest.approx(1e-3)
    assert s.drift.joint_offset_rad == (("elbow_joint", pytest.approx(2e-4)),) and s.drift.any
    with pytest.raises(ConfigError, match="KIND@VIEW"):
        parse_sim({"fault": {"faults": ["board-bump@0:1"]}})
    with pytest.raises(ConfigError, match="robot"):
        parse_sim({"robot": "abb"})


def test_drifted_world_moves_the_camera_by_the_given_magnitudes():
    import numpy as np

    from calib import se3
    from mocks.world import SimWorld

    w = SimWorld.create("ur5e", 0)
    d = w.with_drift(mount_shift_m=5e-4, mount_tilt_rad=1e-3)
    D = se3.inv(w.T_flange_camera) @ d.T_flange_camera
    assert np.linalg.norm(se3.log6(D)[:3]) == pytest.approx(5e-4, rel=0.02)
    assert se3.rotation_angle(D[:3, :3]) == pytest.approx(1e-3, rel=1e-6)
    again = SimWorld.create("ur5e", 0).with_drift(mount_shift_m=5e-4, mount_tilt_rad=1e-3)
    assert np.allclose(again.T_flange_camera, d.T_flange_camera)  # directions from the seed
    assert np.allclose(w.T_flange_camera, SimWorld.create("ur5e", 0).T_flange_camera)  # the original untouched
    b = w.with_board_moved(1e-3)
    assert np.linalg.norm(b.T_base_board[:3, 3] - w.T_base_board[:3, 3]) == pytest.approx(1e-3)
    assert b.T_base_board[2, 3] == pytest.approx(w.T_base_board[2, 3])  # slid on the table
