"""The UR simulator's RTDE timestamps, read through the real ur_rtde client, step by whole control
periods (as a real controller's do: they count its cycles), also when the machine is busy."""

from __future__ import annotations

import csv
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from tests.mocks.test_ur_controller import _start

pytest.importorskip("rtde_receive")

# ur_rtde in a process of its own (as the station runs it): it records every data package it
# receives, with the fields asked for, into a CSV file.
_CLIENT = textwrap.dedent('''
    import sys, time
    import rtde_receive
    host, freq, out, seconds = sys.argv[1], float(sys.argv[2]), sys.argv[3], float(sys.argv[4])
    r = rtde_receive.RTDEReceiveInterface(host, freq, ["timestamp", "actual_q"])
    assert r.startFileRecording(out, ["timestamp"])
    time.sleep(seconds)
    r.stopFileRecording()
    r.disconnect()
''')


def _timestamps(host: str, freq: float, tmp_path, seconds: float = 1.0) -> np.ndarray:
    out = tmp_path / f"rtde_{freq:g}.csv"
    r = subprocess.run([sys.executable, "-c", _CLIENT, host, str(freq), str(out), str(seconds)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    with out.open() as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["timestamp"]
    return np.array([float(v[0]) for v in rows[1:]])


@pytest.mark.parametrize("time_scale", [1.0, 2.0])
def test_rtde_timestamps_step_by_exactly_the_control_period(tmp_path, time_scale):
    sim = _start(time_scale=time_scale)
    try:
        for freq, cycles in ((500.0, 1), (125.0, 4)):
            ts = _timestamps(sim.host, freq, tmp_path)
            assert len(ts) > 0.3 * freq  # about a second of packages, even on a busy machine
            step = cycles * 0.002 * time_scale  # simulated seconds per package
            # ur_rtde's recorder samples the latest package on its own timer (repeats, skips), so
            # the distinct stamps are compared: each step a whole number of packages, and single
            # steps seen. (A wall-clock stamp jitters by the scheduling: 0.4-58 ms gaps under
            # load, not multiples of anything.) The raw-socket test checks every package.
            u = np.unique(ts)
            dt = np.diff(u) / step
            assert len(u) > 10
            assert np.max(np.abs(dt - np.round(dt))) < 1e-6, (freq, dt[np.abs(dt - np.round(dt)) >= 1e-6][:5])
            assert np.min(np.round(dt)) == 1
            # and the stamps are whole multiples of the cycle (the controller's cycle count)
            k = u / (0.002 * time_scale)
            assert np.max(np.abs(k - np.round(k))) < 1e-6
    finally:
        sim.stop()
