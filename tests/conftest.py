import pytest


def pytest_configure(config):
    """A shell starts a background job (`make test &`, a CI step run with `&`) with SIGINT
    ignored, and children inherit that: the Ctrl-C tests (and `station sim` stopped by SIGINT)
    would then test nothing. Give this process Python's own handler, which children do not inherit
    as "ignored"."""
    import signal

    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_addoption(parser):
    parser.addoption("--hardware", action="store_true", help="run tests that need real devices")


# Modules whose tests run a controller simulator with a real-time cycle (UR RTDE at 500 Hz, KUKA
# RSI every 4 ms) against the real client on loopback. On a loaded 2-core machine a process can
# miss a cycle and a timing-sensitive test then fails for a reason outside the code under test;
# those tests are re-run up to twice, so only a failure that repeats fails the suite.
REALTIME_MODULES = (
    "tests/drivers/test_ur.py",
    "tests/drivers/test_kuka_rsi.py",
    "tests/mocks/test_ur_controller.py",
    "tests/mocks/test_kuka_rsi_sim.py",
    "tests/mocks/test_sim_station.py",
)


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid.split("::")[0] in REALTIME_MODULES:
            item.add_marker(pytest.mark.realtime)
            item.add_marker(pytest.mark.flaky(reruns=2, reruns_delay=1))
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs real hardware (pass --hardware)")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


# -- shared fixtures ------------------------------------------------------------------------------
# Frozen values, so one instance serves the whole session; a test module that needs another
# camera or board defines its own fixture of the same name, which takes precedence.


@pytest.fixture(scope="session")
def board():
    """The fixture ChArUco board (fixtures/boards/charuco_a4.json), as the simulated world uses it."""
    from mocks.world import default_board

    return default_board()


@pytest.fixture(scope="session")
def camera():
    """An ideal (distortion-free) 1920 x 1080 camera with a 60 deg horizontal field of view."""
    from calib.camera import CameraModel

    return CameraModel.ideal(1920, 1080, 60.0)


@pytest.fixture(autouse=True)
def _private_state_home(tmp_path_factory, monkeypatch):
    """Commands run by a test that works on no dataset or station folder log to
    $XDG_STATE_HOME/station/station.log: a per-session folder, never the user's own log (child
    processes inherit it). A test that sets XDG_STATE_HOME itself overrides this."""
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path_factory.getbasetemp() / "xdg-state"))
