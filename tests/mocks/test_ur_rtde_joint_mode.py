"""The UR simulator's RTDE ``joint_mode``, read through the real ur_rtde client, has UR's numbers in
each robot mode: 253 (JOINT_MODE_RUNNING) with the brakes released, 255 (JOINT_MODE_IDLE) powered
with the brakes on, 239 (JOINT_MODE_POWER_OFF) powered off (UR's client-interface joint mode table;
the simulator once sent 254 for running)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from tests.mocks.test_ur_controller import _start

pytest.importorskip("rtde_receive")
pytest.importorskip("dashboard_client")

# ur_rtde in a process of its own (as the station runs it): robot and joint modes after each
# dashboard command, waiting (simulated time) for the robot mode the command leads to.
_CLIENT = textwrap.dedent('''
    import json, sys, time
    import dashboard_client, rtde_receive
    host = sys.argv[1]
    r = rtde_receive.RTDEReceiveInterface(host, 125.0, ["robot_mode", "joint_mode"])
    d = dashboard_client.DashboardClient(host)
    d.connect()
    def wait(mode):
        t = time.monotonic() + 20.0
        while r.getRobotMode() != mode and time.monotonic() < t:
            time.sleep(0.02)
        time.sleep(0.05)
        return [r.getRobotMode(), list(r.getJointMode())]
    out = {"running": wait(7)}
    d.powerOff()
    out["power_off"] = wait(3)
    d.powerOn()
    out["idle"] = wait(5)
    d.brakeRelease()
    out["released"] = wait(7)
    d.disconnect()
    r.disconnect()
    print(json.dumps(out))
''')


def test_joint_mode_numbers_through_ur_rtde():
    sim = _start()
    try:
        r = subprocess.run([sys.executable, "-c", _CLIENT, sim.host], capture_output=True, text=True, timeout=120)
    finally:
        sim.stop()
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert out["running"] == [7, [253] * 6]
    assert out["power_off"] == [3, [239] * 6]
    assert out["idle"] == [5, [255] * 6]
    assert out["released"] == [7, [253] * 6]
