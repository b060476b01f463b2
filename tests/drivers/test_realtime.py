"""``[robot] realtime_priority`` (issue 10, "the RSI reply budget"): the KUKA RSI loop runs under
SCHED_FIFO with its memory locked when the station may set that up, and the station says plainly
when it may not.

Each case runs in a child process (SCHED_FIFO and mlockall must not touch the test runner): the
RSI driver's own process (backend "process", as the station uses it) against the simulated
controller, and what the kernel reports about it (/proc: the scheduling policy of each of its
threads, its locked memory) is checked against what the driver and the station say. The refused
case runs the same child without the privileges (CAP_SYS_NICE, CAP_IPC_LOCK dropped; no rtprio
limit, an 8 MiB memlock limit), as an operator's account has them.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import json, os, sys
from pathlib import Path
from drivers.kuka_rsi import KukaRsiRobot
from mocks.kuka_rsi import start_kuka_simulator
from station.acquire import realtime_note
from station.config import load_config
from dataclasses import replace

prio = int(sys.argv[1])
robot = KukaRsiRobot("kuka-rsi://127.0.0.1:0", backend="process", realtime_priority=prio, loss_timeout_s=1.0)
port = robot.listen()
sim = start_kuka_simulator(f"127.0.0.1:{port}", seed=1)
try:
    robot.connect()
    status = robot.realtime_status()
    pid = robot._core._proc.pid  # the RSI server's own process
    fifo, cpus = [], {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        fifo.append(os.sched_getscheduler(int(tid)) == os.SCHED_FIFO)
        cpus[os.sched_getparam(int(tid)).sched_priority] = sorted(os.sched_getaffinity(int(tid)))
    vmlck = [l for l in Path(f"/proc/{pid}/status").read_text().splitlines() if l.startswith("VmLck:")][0]
    cfg = load_config(sys.argv[2])  # the KUKA simulator's station config, with this priority
    cfg = replace(cfg, robot=replace(cfg.robot, address=robot.address, realtime_priority=prio))
    note = realtime_note(cfg, robot)
    print(json.dumps({"granted": status.granted, "scheduler": status.scheduler, "locked": status.memory_locked,
                      "detail": status.detail, "fifo_threads": sum(fifo), "threads": len(fifo),
                      "vmlck_kb": int(vmlck.split()[1]), "note": note, "cpus": cpus}))
finally:
    robot.close()
    sim.close()
"""


def _drop_realtime_privileges() -> None:
    """In the child before exec: what an operator's account has - neither CAP_SYS_NICE nor
    CAP_IPC_LOCK (dropped from the bounding set, so exec does not give them back to root), no
    rtprio limit, the usual 8 MiB memlock limit."""
    import ctypes
    import resource

    libc = ctypes.CDLL(None, use_errno=True)
    for cap in (_CAP_SYS_NICE, _CAP_IPC_LOCK):
        if libc.prctl(_PR_CAPBSET_DROP, cap, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    resource.setrlimit(resource.RLIMIT_MEMLOCK, (8 << 20, 8 << 20))


_PR_CAPBSET_DROP, _CAP_IPC_LOCK, _CAP_SYS_NICE = 24, 14, 23


def _child(priority: int, unprivileged: bool = False) -> dict:
    config = ROOT / "fixtures" / "stations" / "kuka_sim.toml"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HOME": "/tmp"}
    r = subprocess.run([sys.executable, "-c", CHILD, str(priority), str(config)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120, env=env, preexec_fn=_drop_realtime_privileges if unprivileged else None)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


def _may_set_fifo() -> bool:
    try:
        os.sched_getparam(0)
        pid = os.fork()
        if pid == 0:  # try in a throw-away child
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
                os._exit(0)
            except OSError:
                os._exit(1)
        return os.waitpid(pid, 0)[1] == 0
    except OSError:
        return False


@pytest.mark.skipif(not _may_set_fifo(), reason="this machine does not permit SCHED_FIFO (run as root)")
def test_rsi_loop_runs_sched_fifo_with_memory_locked_when_permitted():
    out = _child(20)
    assert out["granted"] and out["scheduler"] and out["locked"], out
    assert out["fifo_threads"] >= 1  # the kernel agrees: the receive thread is SCHED_FIFO ...
    assert out["fifo_threads"] < out["threads"]  # ... that thread only (the process's others are not)
    assert out["vmlck_kb"] > 1000  # ... and the process's memory is locked (MiB of it)
    assert "real-time, SCHED_FIFO priority 20, memory locked" in out["detail"]
    assert out["note"] == out["detail"]  # what the station prints at the start of the acquisition
    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) > 1:  # the receive thread pinned to the last CPU, the process's others kept off it
        assert out["cpus"]["20"] == [allowed[-1]], out["cpus"]
        assert all(allowed[-1] not in c for prio, c in out["cpus"].items() if prio != "20"), out["cpus"]
        assert f", pinned to CPU {allowed[-1]}" in out["detail"]


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop the privileges for the child")
def test_station_says_plainly_when_real_time_is_refused():
    out = _child(20, unprivileged=True)
    assert not out["granted"] and not out["scheduler"] and not out["locked"], out
    assert out["fifo_threads"] == 0 and out["vmlck_kb"] == 0  # nothing was set up, as it says
    assert out["note"].startswith("the KUKA RSI loop on kuka-rsi://127.0.0.1:")
    assert ": NOT real-time: SCHED_FIFO priority 20 refused (not permitted); memory locking refused" in out["note"]
    assert "run the station as root, or give its user an rtprio and memlock limit" in out["note"]


def test_normal_priority_is_the_default_and_said_so():
    out = _child(0)
    assert not out["granted"] and out["fifo_threads"] == 0 and out["vmlck_kb"] == 0
    assert out["note"] is None  # nothing asked, nothing to say
    assert out["detail"].endswith("runs at normal priority (realtime_priority = 0)")
