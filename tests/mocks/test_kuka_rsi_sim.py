"""The KUKA RSI controller simulator on its own, driven by a hand-written UDP "driver"."""

from __future__ import annotations

import math
import socket
import time
import uuid
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from mocks.kuka_rsi import SerialChain, start_kuka_simulator

DEG = math.pi / 180.0


class RawDriver:
    """Answers every RSI packet with the AK values ``ak`` (deg) or with ``raw`` bytes."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.port = self.sock.getsockname()[1]
        self.packets: list[bytes] = []

    def serve(self, cycles: int, ak=(0.0,) * 6, raw: bytes | None = None) -> None:
        for _ in range(cycles):
            pkt, peer = self.sock.recvfrom(4096)
            self.packets.append(pkt)
            ipoc = ET.fromstring(pkt).find("IPOC").text
            body = raw if raw is not None else (
                '<Sen Type="ImFree"><AK ' + " ".join(f'A{i + 1}="{v:.4f}"' for i, v in enumerate(ak))
                + f"/><IPOC>{ipoc}</IPOC></Sen>"
            ).encode()
            self.sock.sendto(body, peer)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw():
    d = RawDriver()
    yield d
    d.close()


def test_packets_are_well_formed_rsi_xml_at_the_cycle(raw):
    sim = start_kuka_simulator(f"127.0.0.1:{raw.port}", seed=2, ipoc_start=5000)
    try:
        raw.serve(50)
    finally:
        sim.close()
    roots = [ET.fromstring(p) for p in raw.packets]
    assert all(r.tag == "Rob" and r.get("Type") == "KUKA" for r in roots)
    ipocs = [int(r.find("IPOC").text) for r in roots]
    assert ipocs == list(range(5000, 5000 + 4 * 50, 4))  # ms stamp, +4 per 4 ms cycle
    aspos = [float(roots[0].find("ASPos").get(f"A{i}")) for i in range(1, 7)]
    assert aspos == [0.0, -90.0, 90.0, 0.0, 90.0, 0.0]
    aipos = np.array([[float(r.find("AIPos").get(f"A{i}")) for i in range(1, 7)] for r in roots])
    assert 1e-4 < aipos.std(axis=0).mean() < 2e-3  # encoder noise of 5e-4 deg, 4 decimals on the wire
    assert all(r.find("Delay").get("D") == "0" for r in roots)


def test_nominal_chain_matches_the_fixture_urdf():
    pin = pytest.importorskip("pinocchio")
    from mocks.world import ROBOTS_DIR

    path = ROBOTS_DIR / "kr6_r900.urdf"
    model = pin.buildModelFromUrdf(str(path))
    data = model.createData()
    fid = model.getFrameId("tool0")
    chain = SerialChain.from_urdf(path)
    for q in np.random.default_rng(0).uniform(-1.5, 1.5, (10, 6)):
        pin.framesForwardKinematics(model, data, q)
        assert np.allclose(chain.fk(q), data.oMf[fid].homogeneous, atol=1e-12)
        assert np.allclose(SerialChain.kr6_nominal().fk(q), data.oMf[fid].homogeneous, atol=1e-12)


def test_corrections_move_the_axes_within_speed_and_software_limits(raw):
    sim = start_kuka_simulator(f"127.0.0.1:{raw.port}", seed=2, q_start_deg=(0.0, 0.0, 90.0, 0.0, 90.0, 0.0))
    try:
        raw.serve(5, ak=(3.0, 0, 0, 0, 0, 0))  # A1 +3 deg at once: 360 deg/s allows 1.44 deg per cycle
        time.sleep(0.02)
        assert sim.stats().overspeed >= 1
        raw.serve(20, ak=(3.0, 50.0, 0, 0, 0, 0))  # A2 to +50 deg: beyond its +45 deg software limit
        assert sim.wait_stopped(1.0)
        s = sim.stats()
        assert "software limit switch A2" in s.stop_reason
        q = sim.true_joints() / DEG
        assert q[0] == pytest.approx(3.0) and q[1] == pytest.approx(45.0)
    finally:
        sim.close()


def test_malformed_replies_count_as_late_and_stop_rsi(raw):
    sim = start_kuka_simulator(f"127.0.0.1:{raw.port}", seed=2, max_late_packets=10)
    try:
        with pytest.raises((socket.timeout, TimeoutError)):
            raw.serve(100, raw=b"<Sen Type='ImFree'><AK A1='1'")  # not XML: never applied
        s = sim.stats()
        assert s.bad_replies == 10 and s.late == 10 and "10 late replies in a row" in s.stop_reason
        assert np.allclose(sim.true_joints() / DEG, [0.0, -90.0, 90.0, 0.0, 90.0, 0.0])
    finally:
        sim.close()


def test_true_joints_are_published_to_shared_state(raw):
    from mocks.shared_state import SharedJointState

    name = f"rsi_test_{uuid.uuid4().hex[:8]}"
    sim = start_kuka_simulator(f"127.0.0.1:{raw.port}", seed=2, shared_state=name)
    try:
        raw.serve(10, ak=(1.0, 0, 0, 0, 0, 0))
        time.sleep(0.02)
        with SharedJointState.attach(name) as shm:
            q, _ = shm.read()
        assert np.allclose(q, sim.true_joints(), atol=1.5 * DEG)
        assert q[0] == pytest.approx(1.0 * DEG)
    finally:
        sim.close()


@pytest.mark.parametrize("process", [False, True], ids=["thread", "process"])
def test_set_faults_takes_effect_in_a_running_session(raw, process):
    """Issue 8: faults set while RSI runs change the next cycles, not only the next session."""
    from mocks.kuka_rsi import RsiFaults

    sim = start_kuka_simulator(f"127.0.0.1:{raw.port}", seed=2, process=process)
    try:
        raw.serve(20)
        before = sim.stats()
        assert before.running and before.lost_to_driver == 0
        sim.set_faults(RsiFaults(drop_to_driver=1.0))  # every packet to the driver lost from now on
        with pytest.raises((socket.timeout, TimeoutError)):
            raw.serve(1000)
        s = sim.stats()
        assert s.sessions == before.sessions  # the same session, now without packets
        assert s.lost_to_driver > 0
    finally:
        sim.close()
