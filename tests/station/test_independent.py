"""`station calibrate DATASET --verify-dataset VDS` (issue 12, "Generalisation"): the exported model
on a separate acquisition of the same station whose views were planned independently, against the
simulator's truth; refused in one line for another station; kept by `station report`; and
`station acquire --plan-seed` (how such a set is acquired)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from calib.se3 import inv, rotation_angle
from station import cli
from station.simdata import make_sim_dataset


@pytest.fixture(autouse=True)
def _state(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))


@pytest.fixture(scope="module")
def verified(tmp_path_factory):
    """A 16-view rendered dataset of world 3 calibrated with --verify-dataset: 6 rendered views of
    the same world from another view stream (independent of the identification views)."""
    root = tmp_path_factory.mktemp("independent")
    make_sim_dataset(root / "ds", robot="ur5e", seed=3, n_shots=16)
    make_sim_dataset(root / "vds", robot="ur5e", seed=3, n_shots=6, view_seed=1)
    assert cli.run(["calibrate", str(root / "ds"), "--no-compare", "--verify-dataset", str(root / "vds")]) == 0
    out = root / "ds" / "calibration"
    return root / "ds", root / "vds", out, json.loads((out / "calibration.json").read_text())


def _shots(folder: Path) -> list[dict]:
    return [json.loads(line) for line in (folder / "shots.jsonl").read_text().splitlines() if line.strip()]


def _fk_board_camera(urdf: str, joint_names: list[str], q: list[float]) -> np.ndarray:
    """T_board_camera of corrected.urdf at joint values q (pinocchio on the exported file)."""
    model = pin.buildModelFromXML(urdf)
    data = model.createData()
    qp = pin.neutral(model)
    for name, v in zip(joint_names, q, strict=True):
        qp[model.idx_qs[model.getJointId(name)]] = v
    pin.framesForwardKinematics(model, data, qp)
    return inv(data.oMf[model.getFrameId("board")].homogeneous) @ data.oMf[model.getFrameId("camera_optical")].homogeneous


def test_the_independent_views_are_verified_against_the_truth(verified):
    ds, vds, out, cj = verified
    iv = cj["independent_verification"]
    vshots = _shots(vds)
    assert iv["dataset"]["folder"] == str(vds) and iv["dataset"]["shots"] == 6
    assert iv["shots"]["ids"] == [s["id"] for s in vshots] and iv["excluded"] == []
    # The views are not the identification's: every one is away from every identification shot
    # (joint-space distance, the UR5e's revolute joints wrapped to (-pi, pi]).
    ident = set(cj["shots"]["identification_ids"])
    q_id = np.array([s["q"] for s in _shots(ds) if s["id"] in ident])
    q_v = np.array([s["q"] for s in vshots])
    dq = (q_v[:, None] - q_id[None] + np.pi) % (2 * np.pi) - np.pi
    nearest = np.min(np.linalg.norm(dq, axis=2), axis=1)
    assert np.all(nearest > 0.05)
    assert np.allclose(iv["shots"]["nearest_identification_q_rad"], nearest, atol=1e-9)
    # The error against the truth, recomputed through the exported corrected.urdf.
    urdf = (out / "corrected.urdf").read_text()
    joints = cj["robot"]["joints"]
    for k, s in enumerate(vshots):
        T = _fk_board_camera(urdf, joints, s["q"])
        T_true = np.array(s["sim_true_T_board_camera"])
        assert iv["shots"]["truth_position_m"][k] == pytest.approx(np.linalg.norm(T[:3, 3] - T_true[:3, 3]), abs=1e-9)
        assert iv["shots"]["truth_rotation_rad"][k] == pytest.approx(
            float(rotation_angle(T_true[:3, :3].T @ T[:3, :3])), abs=1e-9)
    sm = iv["summary"]
    assert sm["truth_position_m"] == pytest.approx(np.mean(iv["shots"]["truth_position_m"]))
    # The calibration generalises: tens of µm against the truth where Shah's guess is off by 0.1 mm and more.
    shah, comb = iv["methods"][0], next(m for m in iv["methods"] if m["name"] == cj["exported_method"])
    assert comb["truth"]["position_m"] < 30e-6 and comb["truth"]["rotation_rad"] < 150e-6
    assert shah["truth"]["position_m"] > 10 * comb["truth"]["position_m"]
    assert sm["reprojection_px"] < 0.5
    # Stated uncertainty: the achieved errors are of the size the covariance predicts (z ~ 1).
    assert sm["against"] == "truth"
    assert 0.3 < sm["z_rms"]["position"] < 3 and 0.3 < sm["z_rms"]["rotation"] < 3
    z = np.array(iv["shots"]["truth_position_m"]) / np.array(iv["shots"]["predicted_position_m"])
    assert np.allclose(iv["shots"]["z_position"], z)
    # Against the PnP measurement the prediction adds the measurement's own covariance.
    assert all(m >= p for m, p in zip(iv["shots"]["predicted_meas_position_m"], iv["shots"]["predicted_position_m"],
                                      strict=True))


def test_the_reports_and_the_verdict_cover_the_independent_set(verified):
    _, vds, out, cj = verified
    md = (out / "report.md").read_text()
    assert "## Independent verification dataset" in md and str(vds) in md
    section = md.split("## Independent verification dataset", 1)[1]
    for i in cj["independent_verification"]["shots"]["ids"]:
        assert f"\n| {i} | " in section
    verdict = md.splitlines()[2]
    assert "independent verification error" in verdict and "held-out camera error" in verdict
    assert cj["acceptance"]["independent_within_tolerance"] is True
    page = (out / "report.html").read_text()
    assert "Independent verification dataset" in page and "independent verification error" in page


def test_the_verdict_fails_when_the_independent_set_is_out_of_tolerance(verified):
    from station.html_report import verdict

    _, _, _, cj = verified
    assert verdict(cj)[0] == "pass"
    bad = json.loads(json.dumps(cj))
    bad["independent_verification"]["summary"]["position_m"] = 1e-3  # 1 mm, the thresholds say 0.2
    bad["acceptance"]["independent_within_tolerance"] = False
    status, sentence = verdict(bad)
    assert status == "fail" and "independent verification position error exceeds" in sentence, sentence
    bad["independent_verification"] = None
    assert verdict(bad)[0] == "pass"  # the held-out shots alone are within


def test_station_report_keeps_the_independent_verification(verified, tmp_path, monkeypatch):
    import station.calibrate as pipeline

    _, _, out, _ = verified
    before = (out / "report.md").read_bytes()

    def no_identify(*a, **k):
        raise AssertionError("station report identified again")

    monkeypatch.setattr(pipeline, "calibrate_dataset", no_identify)
    assert cli.run(["report", str(out), "--out", str(tmp_path / "again")]) == 0
    assert (tmp_path / "again" / "report.md").read_bytes() == before
    assert "Independent verification dataset" in (tmp_path / "again" / "report.html").read_text()


def _another_camera(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    meta = json.loads((dst / "dataset.json").read_text())
    meta["camera"]["K"][0][0] *= 1.01
    (dst / "dataset.json").write_text(json.dumps(meta))
    return dst


@pytest.mark.parametrize("make, words", [
    (lambda root, t: make_sim_dataset(t / "w4", seed=4, n_shots=4, images=False) and t / "w4", "simulated world"),
    (lambda root, t: _another_camera(root / "vds", t / "cam"), "camera intrinsics"),
    (lambda root, t: root / "ds", "it is the dataset being calibrated"),
])
def test_a_verification_dataset_of_another_station_is_refused_in_one_line(verified, tmp_path, capsys, make, words):
    ds, vds, _, _ = verified
    other = make(vds.parent, tmp_path)
    out = tmp_path / "out"
    assert cli.run(["calibrate", str(ds), "--out", str(out), "--verify-dataset", str(other)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0] and "--verify-dataset" in err[0], err
    assert not out.exists()


def test_acquire_plan_seed_plans_other_views_of_the_same_station(tmp_path, capsys):
    from station.dataset import load_dataset
    from station.simulated import acquire_simulated

    a = acquire_simulated(tmp_path / "a", seed=2, views=3, time_scale=50.0)
    b = acquire_simulated(tmp_path / "b", seed=2, views=3, time_scale=50.0, plan_seed=5)
    assert a.new_shots == 3 and b.new_shots == 3
    da, db = load_dataset(tmp_path / "a"), load_dataset(tmp_path / "b")
    assert db.extra["sim"]["plan_seed"] == 5 and da.extra["sim"]["plan_seed"] == 0
    assert db.extra["station_config"]["plan"]["seed"] == 5
    qa, qb = da.q_matrix(), db.q_matrix()
    assert np.min(np.linalg.norm(qa[:, None] - qb[None], axis=2)) > 0.05  # other views
    from station.independent import check_same_station, station_fingerprint

    check_same_station(da, db)  # the same station
    assert station_fingerprint(da) == station_fingerprint(db)
    assert cli.run(["acquire", "--resume", str(tmp_path / "b"), "--plan-seed", "3"]) == 2
    assert "--plan-seed plans a new acquisition" in capsys.readouterr().err
