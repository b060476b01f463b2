"""Eye-to-hand (camera fixed in the cell, board on the flange) through the station, against the
simulator's truth: a station.dataset/2 folder of rendered views -> `station calibrate`'s pipeline
-> calibration.json / report / exports / corrected URDF named by the setup; misuse of the format."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess

import numpy as np
import pinocchio as pin
import pytest
import yaml

from calib import se3
from station import cli
from station.calibrate import CalibrateOptions, calibrate_dataset
from station.dataset import FORMAT, FORMAT_V2, load_dataset
from station.errors import DatasetError
from station.report import write_outputs
from station.simdata import make_sim_dataset

E2H = "eye-to-hand"


@pytest.fixture(scope="module")
def e2h(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2h")
    world = make_sim_dataset(root / "ds", seed=1, n_shots=14, standoff_m=0.3, mount=E2H)
    run = calibrate_dataset(root / "ds", CalibrateOptions())
    write_outputs(run, root / "out", report="md")
    return root, world, run


def test_dataset_is_version_2_with_its_mount_and_loads_as_eye_to_hand(e2h):
    root, _, _ = e2h
    meta = json.loads((root / "ds" / "dataset.json").read_text())
    assert meta["format"] == FORMAT_V2 and meta["mount"] == {"kind": E2H}
    ds = load_dataset(root / "ds")
    assert ds.mount == E2H and "mount" not in ds.extra


def test_combined_beats_shah_twentyfold_against_the_truth(e2h):
    _, _, run = e2h
    assert run.model.mount == E2H
    assert len(run.identifiability.kept) == 30  # 4 per revolute joint + 6, as eye-in-hand
    shah, comb = run.methods[0], run.chosen
    assert comb.name == "combined weighted"
    # held-out camera poses against the simulator's truth
    assert comb.truth.position_m < 30e-6 and comb.truth.rotation_rad < 150e-6, comb.truth
    assert shah.truth.position_m / comb.truth.position_m >= 20, (shah.truth, comb.truth)
    assert comb.verification.reprojection_px < 0.5


def _rz(a: float) -> np.ndarray:
    return se3.make_T(se3.rotvec_to_R([0.0, 0.0, a]), np.zeros(3))


def test_mounts_recovered_on_a_robot_with_exact_joint_origins(tmp_path):
    """With exact joint origins nothing but the two structural ambiguities separates the mounts from
    the truth: the camera's turn about the first joint's axis is that joint's offset, the board's
    about the last joint's axis the last offset; folded back, both mounts match the truth."""
    w = make_sim_dataset(tmp_path / "ds", seed=1, n_shots=14, standoff_m=0.3, mount=E2H,
                         world_options={"origin_sigma_m": 0.0, "origin_sigma_rad": 0.0})
    run = calibrate_dataset(tmp_path / "ds", CalibrateOptions(compare=False))
    m, ch = run.model, run.chosen
    d1 = ch.x[m.index("shoulder_pan_joint.offset")] - w.joint_offsets_rad[0]
    dn = ch.x[m.index("wrist_3_joint.offset")] - w.joint_offsets_rad[-1]
    A1 = w.nominal_joint_placements()[0]
    T_base_camera = se3.inv(ch.T_board_base @ A1 @ _rz(d1) @ se3.inv(A1))
    T_last_flange = m._T_last_flange
    T_flange_board = se3.inv(T_last_flange) @ _rz(dn) @ T_last_flange @ ch.T_flange_camera
    for est, true, pos, rot in ((T_base_camera, w.T_base_camera, 150e-6, 250e-6),
                                (T_flange_board, w.T_flange_board, 20e-6, 60e-6)):
        assert np.linalg.norm(est[:3, 3] - true[:3, 3]) < pos
        assert se3.rotation_angle(est[:3, :3].T @ true[:3, :3]) < rot
    # what it takes the ambiguity for is real: the raw camera mount is millimetres off
    assert np.linalg.norm(se3.inv(ch.T_board_base)[:3, 3] - w.T_base_camera[:3, 3]) > 5 * 150e-6


def test_outputs_say_the_setup(e2h):
    root, _, run = e2h
    out = root / "out"
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["mount"] == E2H
    assert {"T_base_camera", "T_camera_base", "T_flange_board"} <= set(cal) and "T_board_base" not in cal
    np.testing.assert_allclose(np.array(cal["T_base_camera"]["T"]), se3.inv(run.chosen.T_board_base), atol=1e-15)
    np.testing.assert_allclose(np.array(cal["T_flange_board"]["T"]), run.chosen.T_flange_camera, atol=0)
    assert [p["name"] for p in cal["parameters"]][-6:] == [f"board.{k}" for k in ("tx", "ty", "tz", "rx", "ry", "rz")]
    assert "T_flange_board" in cal["methods"][0] and "T_flange_camera" not in cal["methods"][0]
    md = (out / "report.md").read_text()
    assert "- Setup: eye-to-hand (camera fixed in the cell, board on the flange)" in md
    assert "- base → camera: xyz" in md and "- flange → board: xyz" in md
    tfs = yaml.safe_load((out / "transforms.yaml").read_text())["transforms"]
    assert [(t["header"]["frame_id"], t["child_frame_id"]) for t in tfs] == [("base_link", "camera_optical"),
                                                                           ("tool0", "board")]
    np.testing.assert_allclose(tfs[1]["xyz"], run.chosen.T_flange_camera[:3, 3], atol=1e-15)


def test_corrected_urdf_has_the_fixed_camera_and_the_board_on_the_flange(e2h):
    root, world, run = e2h
    path = root / "out" / "corrected.urdf"
    urdf = path.read_text()
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    cam, board = model.getFrameId("camera_optical"), model.getFrameId("board")
    # the camera hangs on the base (fixed joint from base_link), the board on the flange
    assert model.frames[model.frames[cam].parentFrame].name.startswith("base_link")
    assert model.frames[board].parentJoint == model.getJointId("wrist_3_joint")
    rng = np.random.default_rng(5)
    q = world.views(6, rng, standoff_m=0.3)
    T_pred = run.model.predict(q, run.chosen.x, run.methods[0].T_board_base, run.methods[0].T_flange_camera)
    for qi, Tp in zip(q, T_pred, strict=True):
        qp = pin.neutral(model)
        for name, v in zip(run.model.joint_names, qi, strict=True):
            qp[model.idx_qs[model.getJointId(name)]] = v
        pin.framesForwardKinematics(model, data, qp)
        T = se3.inv(data.oMf[board].homogeneous) @ data.oMf[cam].homogeneous
        assert np.allclose(T, Tp, atol=1e-10), np.abs(T - Tp).max()
    if shutil.which("check_urdf") or os.environ.get("CI"):
        r = subprocess.run(["check_urdf", str(path)], capture_output=True, text=True)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "camera_optical" in r.stdout and "board" in r.stdout
        assert "root Link: board" not in r.stdout  # the robot's own root stays the root
        broken = root / "broken.urdf"
        broken.write_text(re.sub(r'<link name="board"\s*/>', "", urdf))
        assert subprocess.run(["check_urdf", str(broken)], capture_output=True, text=True).returncode != 0


# -- misuse ---------------------------------------------------------------------------------------


def _edit(src, dst, **changes):
    shutil.copytree(src, dst)
    meta = json.loads((dst / "dataset.json").read_text())
    for k, v in changes.items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    (dst / "dataset.json").write_text(json.dumps(meta))
    return dst


@pytest.fixture(scope="module")
def poses_e2h(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2h-poses")
    make_sim_dataset(root / "ds", seed=2, n_shots=12, images=False, standoff_m=0.3, mount=E2H)
    return root


@pytest.mark.parametrize("changes, words", [
    ({"format": FORMAT}, "a 'station.dataset/1' dataset has no mount block (it is eye-in-hand); this one says "
                         "\"eye-to-hand\": its format must be 'station.dataset/2'"),
    ({"mount": None}, "field mount: missing (a 'station.dataset/2' dataset says its mount"),
    ({"mount": {"kind": "eye-on-base"}}, "field mount.kind: expected one of eye-in-hand, eye-to-hand, got \"eye-on-base\""),
    ({"mount": {"kind": E2H, "where": "cell"}}, "unknown key(s) ['where']"),
    ({"format": "station.dataset/3"}, "expected 'station.dataset/1' or 'station.dataset/2', got \"station.dataset/3\""),
], ids=["read-as-v1", "no-mount", "unknown-kind", "extra-key", "future-version"])
def test_a_mislabelled_dataset_is_refused_in_one_line(poses_e2h, tmp_path, capsys, changes, words):
    ds = _edit(poses_e2h / "ds", tmp_path / "ds", **changes)
    with pytest.raises(DatasetError) as e:
        load_dataset(ds)
    assert words in str(e.value) and "\n" not in str(e.value), str(e.value)
    rc = cli.run(["calibrate", str(ds), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not (tmp_path / "out").exists()


def test_pose_only_eye_to_hand_dataset_calibrates_through_the_cli(poses_e2h, tmp_path, capsys):
    rc = cli.run(["calibrate", str(poses_e2h / "ds"), "--out", str(tmp_path / "out"), "--report", "md"])
    assert rc == 0, capsys.readouterr().err
    cal = json.loads((tmp_path / "out" / "calibration.json").read_text())
    shah, comb = cal["methods"][0]["truth"], cal["methods"][1]["truth"]  # exact poses, noisy encoders
    assert cal["mount"] == E2H and comb["position_m"] < 30e-6 and shah["position_m"] / comb["position_m"] >= 20


# -- acquisition on the simulated station ------------------------------------------------------------


def test_station_acquire_sim_eye_to_hand_then_calibrate(tmp_path, capsys):
    ds = tmp_path / "ds"
    rc = cli.run(["acquire", "--sim", "--mount", E2H, "--views", "14", "--time-scale", "60", "--out", str(ds)])
    assert rc == 0, capsys.readouterr().err
    meta = json.loads((ds / "dataset.json").read_text())
    assert meta["format"] == FORMAT_V2 and meta["mount"] == {"kind": E2H}
    assert meta["station_config"]["camera"]["mount"]["kind"] == E2H and meta["sim"]["mount"] == E2H
    assert len(load_dataset(ds).shots) == 14
    rc = cli.run(["calibrate", str(ds), "--report", "md"])
    assert rc == 0, capsys.readouterr().err
    cal = json.loads((ds / "calibration" / "calibration.json").read_text())
    exported = next(m for m in cal["methods"] if m["name"] == cal["exported_method"])
    shah, comb = cal["methods"][0]["truth"], exported["truth"]
    assert cal["mount"] == E2H and exported["name"].startswith("combined weighted")
    assert comb["position_m"] < 30e-6 and comb["rotation_rad"] < 150e-6, comb
    # 4 held-out shots: the ratio to Shah spreads (19.5x seen once at 20.8 µm); the bound on the
    # combined error above is the claim, this one says it is far better than the initial guess.
    assert shah["position_m"] / comb["position_m"] >= 10, (shah, comb)


def test_station_demo_mount_eye_to_hand(tmp_path, capsys):
    """`station demo --mount eye-to-hand`: the eye-to-hand world end to end, its error against the
    truth printed; the default demo stays eye-in-hand (its dataset format 1)."""
    rc = cli.run(["demo", "--mount", E2H, "--views", "12", "--time-scale", "60", "--dir", str(tmp_path / "d")])
    out = capsys.readouterr().out
    assert rc == 0, out[-2000:]
    meta = json.loads((tmp_path / "d" / "dataset" / "dataset.json").read_text())
    assert meta["format"] == FORMAT_V2 and meta["mount"] == {"kind": E2H} and meta["sim"]["mount"] == E2H
    assert "simulated acquisition (sim, eye-to-hand): 12 of 12 planned views" in out
    cal = json.loads((tmp_path / "d" / "calibration" / "calibration.json").read_text())
    shah, comb = cal["methods"][0]["truth"], next(m for m in cal["methods"] if m["name"] == "combined weighted")["truth"]
    assert cal["mount"] == E2H and comb["position_m"] < 60e-6 and shah["position_m"] / comb["position_m"] >= 5, (shah, comb)
    m = re.search(r"held-out camera position error against the truth: Shah ([\d.]+) µm, combined ([\d.]+) µm", out)
    assert m is not None, out[-1500:]
    rc = cli.run(["demo", "--views", "8", "--time-scale", "60", "--dir", str(tmp_path / "e")])
    assert rc == 0 and "simulated acquisition (sim): 8 of 8" in capsys.readouterr().out
    assert json.loads((tmp_path / "e" / "dataset" / "dataset.json").read_text())["format"] == FORMAT


def test_eye_to_hand_through_the_ur_and_kuka_drivers(tmp_path):
    """--robot ur|kuka with the eye-to-hand world: the arms start at that world's home (the board on
    the flange in the fixed camera's view) and the recorded shots see the board (the calibration
    against the truth through ur_rtde / RSI: tests/station/test_cli_hardware_path.py)."""
    from drivers.protocols import TRUTH_KEY
    from station.simulated import acquire_simulated, sim_world

    for kind, ts in (("ur", 20.0), ("kuka", 2.0)):
        r = acquire_simulated(tmp_path / kind, robot=kind, views=2, time_scale=ts, mount=E2H)
        assert r.new_shots == 2, kind
        ds = load_dataset(tmp_path / kind)
        assert ds.mount == E2H and ds.extra["sim"]["robot"] == kind
        assert ds.extra["station_config"]["plan"]["standoff_m"] == 0.3
        world = sim_world(ds.extra["sim"]["arm"], 0, mount=E2H)
        for s in ds.shots:
            q_true = np.array(s.extra["sim_q_true"])
            assert np.max(np.abs(s.q - q_true)) < 1e-4 and s.extra["n_corners"] >= 8
            # the camera rendered the eye-to-hand world at the simulator's true joints
            assert np.allclose(s.extra[TRUTH_KEY], world.true_T_board_camera(q_true), atol=1e-9)


@pytest.mark.parametrize("argv, words", [
    (["--sim", "--mount", "sideways"], "--mount must be eye-in-hand or eye-to-hand, got 'sideways'"),
    (["--config", "fixtures/stations/sim.toml", "--mount", E2H], "apply to --sim only"),
], ids=["unknown-mount", "mount-with-config"])
def test_acquire_mount_misuse_is_one_line(tmp_path, capsys, argv, words):
    rc = cli.run(["acquire", *argv, "--out", str(tmp_path / "ds")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and words in err[0], err
    assert not (tmp_path / "ds").exists()


def test_config_mount_kind(tmp_path):
    from mocks.sim_station import build_sim_station
    from station.config import parse_config

    with build_sim_station("sim", seed=0, mount=E2H) as st:
        raw = st.config
        world = st.world
    cfg = parse_config(raw, source="e2h.toml")
    assert cfg.camera.kind == E2H and cfg.camera.eye_to_hand
    assert np.allclose(cfg.camera.mount.T, world.T_base_camera_rough, atol=1e-9)  # the camera in the cell
    assert np.allclose(cfg.board.pose.T, world.T_flange_board_rough, atol=1e-9)  # the board on the flange
    assert parse_config(cfg.to_dict(), source="again").camera.kind == E2H
    raw["camera"]["mount"]["kind"] = "eye-on-base"
    with pytest.raises(Exception, match=r"\[camera.mount\] kind: unknown mount kind 'eye-on-base' "
                                        r"\(choose from eye-in-hand, eye-to-hand\)"):
        parse_config(raw, source="e2h.toml")


# -- commanding through the corrected eye-to-hand model ------------------------------------------------


def test_station_correct_commands_the_board_through_the_corrected_model(e2h, capsys):
    """IK of the corrected model for board poses in the camera frame, run on the TRUE robot, puts the
    board where asked; the baseline (nominal kinematics + Shah) misses by far more."""
    from station.commands.correct import load_models

    root, world, _ = e2h
    models = load_models(root / "out", need_nominal=True)
    corr, nom = models.corrected, models.nominal
    assert (corr.mount, corr.frames, corr.tool_target) == (E2H, ("camera", "base"), "board")
    assert nom.mount == E2H
    rng = np.random.default_rng(8)
    q_views = world.views(10, rng, standoff_m=0.3)
    T_camera_base = se3.inv(world.T_base_camera)
    err = {"corrected": [], "nominal": []}
    for qv in q_views:
        goal = T_camera_base @ world.true_T_base_board(qv)  # a board pose the camera sees
        for name, m in (("corrected", corr), ("nominal", nom)):
            q = m.ik(goal, qv).q
            got = T_camera_base @ world.true_T_base_board(q)
            err[name].append(np.linalg.norm(got[:3, 3] - goal[:3, 3]))
    c, n = np.mean(err["corrected"]), np.mean(err["nominal"])
    assert c < 30e-6 and n / c >= 10, (c, n)
    # the CLI: the board in the camera frame by default; the camera cannot be a target
    q0 = ",".join(f"{v:.6f}" for v in q_views[0])
    assert cli.run(["correct", "-m", str(root / "out"), "--joints", q0, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frame"] == "camera" and out["target"] == "board"
    for argv, words in ((["--target", "camera"], "the camera is fixed in the cell"),
                        (["--frame", "board"], "--frame must be one of camera, base (an eye-to-hand calibration)")):
        assert cli.run(["correct", "-m", str(root / "out"), "--joints", q0, *argv]) == 2
        err_lines = capsys.readouterr().err.strip().splitlines()
        assert len(err_lines) == 1 and words in err_lines[0], err_lines


def test_interrupted_eye_to_hand_acquisition_resumes_as_eye_to_hand(tmp_path, capsys):
    ds = tmp_path / "ds"
    rc = cli.run(["acquire", "--sim", "--mount", E2H, "--views", "6", "--time-scale", "60",
                  "--sim-fault", "pstop@3", "--out", str(ds)])
    assert rc == 4, capsys.readouterr().err
    assert "resume with: station acquire --resume" in capsys.readouterr().err
    first = len(load_dataset(ds).shots)
    assert 0 < first < 6
    assert cli.run(["acquire", "--resume", str(ds), "--time-scale", "60"]) == 0, capsys.readouterr().err
    done = load_dataset(ds)
    assert done.mount == E2H and len(done.shots) == 6
    # every shot, before and after the stop, is of the eye-to-hand world (seed 0): its true camera
    # pose is that world's at the recorded joints (to the encoder noise)
    from station.simulated import sim_world

    world = sim_world("ur5e", 0, mount=E2H)
    for s in done.shots:
        T = np.asarray(s.extra["sim_true_T_board_camera"])
        assert np.linalg.norm(T[:3, 3] - world.true_T_board_camera(s.q)[:3, 3]) < 1e-4, s.id
    assert json.loads((ds / "dataset.json").read_text())["format"] == FORMAT_V2


def test_a_board_bump_does_not_apply_to_the_eye_to_hand_station(tmp_path, capsys):
    rc = cli.run(["acquire", "--sim", "--mount", E2H, "--sim-fault", "board-bump@2:3", "--out", str(tmp_path / "ds")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "does not apply to the eye-to-hand station" in err[0], err
    assert not (tmp_path / "ds").exists()
