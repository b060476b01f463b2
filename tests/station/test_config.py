"""Station config: the fixtures load, units convert at the edge, every mistake names file and key."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from station.config import Pose, R_to_rpy, load_config, parse_config, rpy_to_R
from station.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
STATIONS = ROOT / "fixtures" / "stations"


def _write(tmp_path: Path, text: str, name: str = "station.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = f"""
[robot]
address = "ur://192.168.1.10"
urdf = "{ROOT / 'fixtures' / 'robots' / 'ur5e.urdf'}"
speed_deg = 30
accel_deg = 60
[camera]
address = "oak://"
[camera.mount]
xyz_mm = [0, -60, 45]
rpy_deg = [0, 0, 90]
[board]
squares = [11, 8]
square_mm = 20
marker_mm = 15
dictionary = "DICT_5X5_100"
[board.pose]
xyz_m = [0.4, 0.0, 0.0]
rpy_deg = [180, 0, 0]
[plan]
views = 15
standoff_mm = 250
cone_deg = 30
[workspace]
min_m = [-1, -1, 0.05]
max_m = [1, 1, 1.2]
"""


def test_fixtures_load():
    ex = load_config(STATIONS / "ur5e_example.toml")
    assert ex.robot.address == "ur://192.168.1.10" and not ex.simulated
    assert ex.robot.urdf == (ROOT / "fixtures" / "robots" / "ur5e.urdf").resolve()
    assert ex.board.spec.squares == (11, 8) and ex.board.source.endswith("charuco_a4.json")
    assert math.isclose(ex.settle.velocity_threshold, math.radians(0.1))
    sim = load_config(STATIONS / "sim.toml")
    assert sim.simulated and sim.robot.address.startswith("sim://ur5e")


def test_units_convert_at_the_edge(tmp_path):
    c = load_config(_write(tmp_path, BASE))
    assert math.isclose(c.robot.speed, math.radians(30)) and math.isclose(c.robot.accel, math.radians(60))
    assert c.camera.mount.xyz_m == pytest.approx((0.0, -0.060, 0.045))
    assert c.camera.mount.rpy == pytest.approx((0.0, 0.0, math.pi / 2))
    assert c.board.spec.square_m == pytest.approx(0.020) and c.board.spec.marker_m == pytest.approx(0.015)
    assert c.plan.standoff_m == pytest.approx(0.25) and c.plan.cone == pytest.approx(math.radians(30))
    # Defaults where the file says nothing.
    assert c.settle.dwell_s == 0.2 and c.retries.capture == 1 and c.instrument is None
    # The mount's rpy is URDF-style: yaw 90 deg turns flange x into y.
    assert np.allclose(c.camera.mount.T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_to_dict_round_trips(tmp_path):
    c = load_config(_write(tmp_path, BASE + '[instrument]\naddress = "serial:///dev/ttyUSB0"\n'))
    d = c.to_dict()
    c2 = parse_config(d, "<saved>")
    assert c2.robot == c.robot and c2.plan == c.plan and c2.workspace == c.workspace
    assert c2.instrument == c.instrument and c2.board.spec == c.board.spec
    assert np.allclose(c2.camera.mount.T, c.camera.mount.T, atol=1e-12)
    assert np.allclose(c2.board.pose.T, c.board.pose.T, atol=1e-12)


def test_rpy_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        rpy = rng.uniform([-math.pi, -1.5, -math.pi], [math.pi, 1.5, math.pi])
        assert np.allclose(R_to_rpy(rpy_to_R(rpy)), rpy, atol=1e-12)
    T = Pose((0.1, 0.2, 0.3), (0.3, -0.2, 1.0)).T
    assert np.allclose(Pose.from_T(T).T, T, atol=1e-12)


@pytest.mark.parametrize(
    "edit, match",
    [
        (("speed_deg = 30", "speed_deg = 30\nspeed = 0.5"), r"\[robot\] gives both speed and speed_deg"),
        (("views = 15", "veiws = 15"), r"\[plan\] unknown key 'veiws'"),
        (('address = "oak://"', 'address = "oak"'), r"\[camera\] address: 'oak' has no scheme"),
        (("squares = [11, 8]", "squares = [11]"), r"\[board\] squares: expected \[columns, rows\]"),
        (("marker_mm = 15", "marker_mm = 25"), r"\[board\] need 0 < marker_m < square_m"),
        (('dictionary = "DICT_5X5_100"', 'dictionary = "DICT_5X5"'), r"unknown ArUco dictionary"),
        (("min_m = [-1, -1, 0.05]", "min_m = [-1, 2, 0.05]"), r"\[workspace\] min_m.y = 2.0 must be below max_m.y"),
        (("speed_deg = 30", "speed_deg = 400"), r"\[robot\] speed: .* above the station's hard cap"),
        (("speed_deg = 30", "speed_deg = -3"), r"\[robot\] speed_deg: must be > 0"),
        (("views = 15", "views = 0"), r"\[plan\] views: must be >= 1"),
        (("views = 15", 'views = "many"'), r"\[plan\] views: expected an integer"),
        (("cone_deg = 30", "cone_deg = 95"), r"\[plan\] cone must be below 90 deg"),
        (("xyz_m = [0.4, 0.0, 0.0]", "xyz_m = [0.4, 0.0]"), r"\[board.pose\] xyz_m: expected a list of 3 numbers"),
        (("[workspace]\nmin_m = [-1, -1, 0.05]\nmax_m = [1, 1, 1.2]\n", ""), r"\[workspace\] missing \(required\)"),
    ],
)
def test_mistakes_name_file_and_key(tmp_path, edit, match):
    old, new = edit
    assert old in BASE
    p = _write(tmp_path, BASE.replace(old, new))
    with pytest.raises(ConfigError, match=match) as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_file_problems(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(_write(tmp_path, "[robot\naddress = 1"))
    p = _write(tmp_path, BASE.replace(str(ROOT / "fixtures" / "robots" / "ur5e.urdf"), "missing.urdf"))
    with pytest.raises(ConfigError, match=r"\[robot\] urdf: file .*missing.urdf' does not exist"):
        load_config(p)


def test_board_file_relative_to_the_config(tmp_path):
    (tmp_path / "boards").mkdir()
    (tmp_path / "boards" / "b.toml").write_text('squares = [6, 5]\nsquare_mm = 30\nmarker_mm = 22\ndictionary = "DICT_4X4_50"\n')
    inline = "squares = [11, 8]\nsquare_mm = 20\nmarker_mm = 15\ndictionary = \"DICT_5X5_100\"\n"
    p = _write(tmp_path, BASE.replace(inline, 'file = "boards/b.toml"\n'))
    c = load_config(p)
    assert c.board.spec.squares == (6, 5) and c.board.spec.square_m == pytest.approx(0.03)
    p = _write(tmp_path, BASE.replace(inline, 'file = "boards/b.toml"\nsquares = [3, 3]\n'))
    with pytest.raises(ConfigError, match=r"\[board\] gives both file and inline key 'squares'"):
        load_config(p)


def test_inline_intrinsics(tmp_path):
    text = BASE.replace("[camera.mount]", "[camera.intrinsics]\nwidth = 640\nheight = 480\nfx = 500\nfy = 501\n"
                                          "cx = 319.5\ncy = 239.5\ndist = [0.1, 0, 0, 0, 0]\n[camera.mount]")
    c = load_config(_write(tmp_path, text))
    m = c.camera.intrinsics
    assert m is not None and m.width == 640 and m.K[1, 1] == 501 and m.dist[0] == 0.1
    bad = text.replace("dist = [0.1, 0, 0, 0, 0]", "dist = [0.1, 0, 0]")
    with pytest.raises(ConfigError, match=r"\[camera.intrinsics\] dist must have 4, 5, 8, 12 or 14"):
        load_config(_write(tmp_path, bad))


@pytest.mark.parametrize(
    "edit, match",
    [
        # metres written where millimetres were meant, and the other way round
        (("standoff_mm = 250", "standoff_m = 250"), r"\[plan\] standoff_m = 250: 250 m is not a plausible camera-board "
         r"distance .* were millimetres meant\? write standoff_mm = 250 \(or standoff_m = 0.25\)"),
        (("standoff_mm = 250", "standoff = 250"), r"write standoff_mm = 250"),
        (("standoff_mm = 250", "standoff_mm = 0.25"), r"were metres meant\? write standoff_m = 0.25"),
        (("square_mm = 20\nmarker_mm = 15", "square_m = 20\nmarker_m = 15"), r"\[board\] square_m = 20: .* write square_mm = 20"),
        (("square_mm = 20", "square_mm = 0.02"), r"\[board\] square_mm = 0.02: .* were metres meant\? write square_m = 0.02"),
        (("xyz_mm = [0, -60, 45]", "xyz_m = [0, -60, 45]"), r"\[camera.mount\] xyz_m = \[0, -60, 45\]: .* write xyz_mm = \[0, -60, 45\]"),
        (("xyz_m = [0.4, 0.0, 0.0]", "xyz_m = [400, 0, 0]"), r"\[board.pose\] xyz_m = \[400, 0, 0\]: .* write xyz_mm"),
        (("max_m = [1, 1, 1.2]", "max_m = [1000, 1000, 1200]"), r"\[workspace\] max_m = .* write max_mm = \[1000, 1000, 1200\]"),
        # radians written where degrees were meant, and the other way round
        (("rpy_deg = [180, 0, 0]", "rpy_deg = [3.1416, 0, 0]"), r"\[board.pose\] rpy_deg = \[3.1416, 0, 0\]: 3.1416 looks like "
         r"radians .* write rpy = \[3.1416, 0, 0\] or rpy_deg = \[180, 0, 0\]"),
        (("rpy_deg = [180, 0, 0]", "rpy = [180, 0, 0]"), r"\[board.pose\] rpy = \[180, 0, 0\]: .* were degrees meant\? write rpy_deg"),
        (("cone_deg = 30", "cone = 30"), r"\[plan\] cone must be below 90 deg, got 1718.9 deg; were deg meant\? write cone_deg = 30"),
        (("cone_deg = 30", "cone_deg = 0.5"), r"\[plan\] cone_deg = 0.5: .* were radians meant\? write cone = 0.5 \(rad\)"),
        (("speed_deg = 30", "speed = 30"), r"\[robot\] speed: .* hard cap of pi rad/s; were deg/s meant\? write speed_deg = 30"),
        (("[camera]", "[camera]\n"), None),  # unchanged: plausible values pass
    ],
)
def test_values_plausible_only_in_other_units_say_what_was_meant(tmp_path, edit, match):
    old, new = edit
    assert old in BASE
    p = _write(tmp_path, BASE.replace(old, new))
    if match is None:
        load_config(p)
        return
    with pytest.raises(ConfigError, match=match) as e:
        load_config(p)
    assert str(p) in str(e.value)


def test_one_place_for_the_defaults(tmp_path):
    """What the file leaves out is the dataclass default (no second copy in the parser)."""
    from station.config import DEFAULT_VIEWS, PlanConfig, RobotConfig, SettleConfig

    text = BASE.replace("views = 15\nstandoff_mm = 250\ncone_deg = 30\n", "").replace("speed_deg = 30\naccel_deg = 60\n", "")
    c = load_config(_write(tmp_path, text))
    assert c.plan == PlanConfig() and c.plan.views == DEFAULT_VIEWS == 20
    assert (c.robot.speed, c.robot.accel, c.robot.joint_margin) == (RobotConfig.speed, RobotConfig.accel, RobotConfig.joint_margin)
    assert c.settle == SettleConfig()


def test_the_planner_says_when_the_board_does_not_fit_the_image():
    """A board size in the wrong unit is not helped by "raise standoff_m" or "lower min_corners"."""
    from dataclasses import replace

    from calib.board import BoardSpec
    from mocks.world import SimWorld
    from station.acquire import plan_acquisition

    cfg = load_config(STATIONS / "sim.toml")
    big = BoardSpec((11, 8), 0.2, 0.15, "DICT_5X5_100", False)
    cfg = replace(cfg, board=replace(cfg.board, spec=big), plan=replace(cfg.plan, views=2))
    plan = plan_acquisition(cfg, SimWorld.create("ur5e", 0).camera, None)
    assert not plan.views
    assert "is larger than the image at standoff_m = 0.2 m" in plan.message and "check the board's size" in plan.message


def test_every_simulated_station_config_parses():
    """The simulated station's config (its rough board pose and camera mount) passes the config's
    unit checks for every world seed: seeds 4, 5, 8 and 12 once wrote a mount in degrees that the
    radians-in-rpy_deg check refused (`station acquire --sim --seed 4` failed)."""
    from mocks.sim_station import station_config, world_for
    from station.config import parse_config

    for seed in range(16):
        world = world_for("ur5e", seed)
        cfg = parse_config(station_config(world, f"sim://ur5e?seed={seed}", f"sim://ur5e?seed={seed}"),
                           source=f"seed {seed}")
        assert np.allclose(cfg.camera.mount.T, world.T_flange_camera_rough, atol=1e-9), seed
