"""`station intrinsics`: a [camera.intrinsics] block the config reader takes back, the uncertainty
JSON beside it, refusals of poor sets, and datasets left untouched."""

from __future__ import annotations

import json
import subprocess
import sys
import tomllib
from pathlib import Path

import cv2

from station.config import parse_config
from tests.calib.test_intrinsics import rendered_set

ROOT = Path(__file__).resolve().parents[2]
STATION = [sys.executable, "-m", "station.cli"]
BOARD = str(ROOT / "fixtures" / "boards" / "charuco_a4.json")


def _write(folder: Path, ims) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, im in ims:
        cv2.imwrite(str(folder / name), im)
    return folder


def test_writes_a_camera_block_the_config_reads_and_the_uncertainties(tmp_path):
    cam, ims = rendered_set()
    imgs = _write(tmp_path / "imgs", ims)
    out = tmp_path / "camera.toml"
    r = subprocess.run(STATION + ["intrinsics", "--images", str(imgs), "--board", BOARD, "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "reprojection RMS" in r.stdout and "cover" in r.stdout and "fx " in r.stdout
    sim = tomllib.loads((ROOT / "fixtures" / "stations" / "sim.toml").read_text())
    sim["camera"]["intrinsics"] = tomllib.loads(out.read_text())["camera"]["intrinsics"]
    cfg = parse_config(sim, "sim+block", base_dir=ROOT / "fixtures" / "stations")
    K = cfg.camera.intrinsics.K
    unc = json.loads((tmp_path / "camera.uncertainty.json").read_text())
    assert abs(K[0, 0] - cam.K[0, 0]) < 4 * unc["std"]["fx"] + 0.01
    assert abs(K[0, 2] - cam.K[0, 2]) < 4 * unc["std"]["cx"] + 0.01
    assert len(unc["images"]) == len(ims) and 0.7 <= unc["coverage"] <= 1.0
    # the block is not rewritten without --force
    r = subprocess.run(STATION + ["intrinsics", "--images", str(imgs), "--board", BOARD, "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "--force" in r.stderr


def test_poor_set_refused_and_a_dataset_is_never_rewritten(tmp_path):
    from station.dataset import load_dataset
    from station.simdata import make_sim_dataset

    make_sim_dataset(tmp_path / "ds", n_shots=3)
    before = load_dataset(tmp_path / "ds").fingerprint()
    listing = sorted(p.name for p in (tmp_path / "ds").rglob("*"))
    r = subprocess.run(STATION + ["intrinsics", "--images", str(tmp_path / "ds"), "--board", BOARD,
                                  "--out", str(tmp_path / "ds" / "camera.toml")], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "never rewritten" in r.stderr and r.stderr.count("\n") == 1
    r = subprocess.run(STATION + ["intrinsics", "--images", str(tmp_path / "ds"), "--board", BOARD],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1
    assert "poor intrinsics image set" in r.stderr and "add" in r.stderr
    assert load_dataset(tmp_path / "ds").fingerprint() == before
    assert sorted(p.name for p in (tmp_path / "ds").rglob("*")) == listing
