"""Plain chessboards through the station: config and dataset blocks (with the board's detection
parameters), and a whole calibration on rendered chessboard views against the simulator's truth."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest

from calib.board import BoardSpec
from station.calibrate import CalibrateOptions, calibrate_dataset
from station.config import load_config
from station.dataset import load_dataset
from station.errors import ConfigError, DatasetError
from station.simdata import make_sim_dataset

STATIONS = Path(__file__).resolve().parents[2] / "fixtures" / "stations"
SIM = (STATIONS / "sim.toml").read_text()
BOARD = re.search(r"\[board\]\n(.*?)\n\n", SIM, re.S)


def _config(tmp_path, board_toml: str) -> Path:
    text = SIM.replace(BOARD.group(0), board_toml + "\n\n")
    text = text.replace('urdf = "../robots/', f'urdf = "{STATIONS.parent}/robots/')
    p = tmp_path / "station.toml"
    p.write_text(text)
    return p


def test_config_takes_a_chessboard_and_detection_parameters(tmp_path):
    c = load_config(_config(tmp_path, '[board]\nkind = "chessboard"\nsquares = [11, 8]\nsquare_mm = 20\n\n'
                                      '[board.detection]\nfast_check = false\nsb_fallback = true'))
    assert c.board.spec == BoardSpec.chessboard((11, 8), 0.02, {"fast_check": False, "sb_fallback": True})
    assert c.to_dict()["board"]["kind"] == "chessboard"
    c = load_config(_config(tmp_path, '[board]\nsquares = [11, 8]\nsquare_m = 0.02\nmarker_m = 0.015\n'
                                      'dictionary = "DICT_5X5_100"\n\n[board.detection]\nadaptiveThreshWinSizeMax = 35'))
    assert c.board.spec.detection == (("adaptiveThreshWinSizeMax", 35),) and "kind" not in c.to_dict()["board"]
    with pytest.raises(ConfigError, match=r"\[board.detection\] unknown chessboard detection option 'quick'"):
        load_config(_config(tmp_path, '[board]\nkind = "chessboard"\nsquares = [11, 8]\nsquare_m = 0.02\n\n'
                                      '[board.detection]\nquick = true'))
    with pytest.raises(ConfigError, match=r"\[board\] a chessboard needs an odd number"):
        load_config(_config(tmp_path, '[board]\nkind = "chessboard"\nsquares = [10, 8]\nsquare_m = 0.02'))
    with pytest.raises(ConfigError, match=r"\[board\] kind: unknown board kind 'dots'"):
        load_config(_config(tmp_path, '[board]\nkind = "dots"\nsquares = [11, 8]\nsquare_m = 0.02'))


@pytest.fixture(scope="module")
def chess_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("chess")
    board = BoardSpec.chessboard((11, 8), 0.02)
    world = make_sim_dataset(root / "ds", robot="ur5e", seed=6, n_shots=16, standoff_m=0.36, board=board)
    return root, world, calibrate_dataset(root / "ds", CalibrateOptions(compare=False, workers=1))


def test_chessboard_dataset_calibrates_against_the_truth(chess_run):
    root, world, run = chess_run
    ds = load_dataset(root / "ds")
    assert ds.board == world.board and ds.board.is_chessboard
    assert len(run.used) == 16 and not run.excluded  # every view shows the whole board
    shah, comb = run.methods[0].truth, run.chosen.truth
    assert shah.position_m / comb.position_m >= 20, (shah.position_m, comb.position_m)
    assert comb.position_m < 20e-6 and run.chosen.verification.reprojection_px < 0.05


def test_dataset_board_block_refusals(chess_run, tmp_path):
    root, _, _ = chess_run
    meta = json.loads((root / "ds" / "dataset.json").read_text())
    assert meta["board"] == {"kind": "chessboard", "squares": [11, 8], "square_m": 0.02}
    for change, match in (
        ({"detection": {"fast_check": "yes"}}, r"field board.detection: .*expected true or false"),
        ({"detection": [1]}, r"field board.detection: expected an object"),
        ({"squares": [10, 8]}, r"field board: a chessboard needs an odd number"),
    ):
        d = tmp_path / f"ds{len(match)}"
        shutil.copytree(root / "ds", d)
        m = dict(meta)
        m["board"] = {**meta["board"], **change}
        (d / "dataset.json").write_text(json.dumps(m))
        with pytest.raises(DatasetError, match=match):
            load_dataset(d)
