"""Benchmark: KUKA RSI driver against the simulated controller, real time, with a loaded machine.

    .venv/bin/python tests/benchmarks/bench_rsi.py                 # 10,000 cycles at 4 ms (40 s)
    .venv/bin/python tests/benchmarks/bench_rsi.py --cycles 2500 --gil-load --backend thread
    .venv/bin/python tests/benchmarks/bench_rsi.py --compare-rt 20   # normal priority, then SCHED_FIFO 20

What it does, in one run:
1. starts a busy-loop process (the "other core loaded"), the driver (RSI server in its own
   process unless --backend thread) and the controller simulator in a process of its own;
2. runs --cycles RSI cycles while the station process commands back-and-forth joint moves
   (with --gil-load also a CPU-bound Python thread in the station process, as image processing
   or identification would be);
3. prints the reply-latency histogram measured by the controller (send -> matching reply), the
   late replies it counted (Delay) and the replies later than 1 ms;
4. measures the per-cycle processing time of the driver's hot path against a naive ElementTree
   parse + build of the same packets, in the same process and conditions, and prints the ratio.

With --compare-rt PRIO it runs the whole measurement twice in one go, at normal priority (the
baseline) and with the station's real-time set-up (``[robot] realtime_priority = PRIO``: the RSI
loop under SCHED_FIFO with its memory locked; the simulated controller likewise, as a real one
runs real-time), and ends with a two-row table of the replies later than 1 ms.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import statistics
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from drivers.kuka_rsi import KukaRsiRobot, RsiConfig, _attr_floats, _RsiCore  # noqa: E402
from mocks.kuka_rsi import start_kuka_simulator  # noqa: E402

DEG = math.pi / 180.0
HOME = np.array([0.0, -90.0, 90.0, 0.0, 90.0, 0.0])


def sim_packet(ipoc: int, q_deg: np.ndarray, delay: int = 0) -> bytes:
    """A controller datagram shaped like the simulator's (RIst, RSol, AIPos, ASPos, Delay, IPOC)."""
    ax = lambda v: " ".join(f'A{i + 1}="{x:.4f}"' for i, x in enumerate(v))  # noqa: E731
    cart = 'X="445.1234" Y="-12.5678" Z="810.4321" A="179.9876" B="0.1234" C="-179.8765"'
    return (
        f'<Rob Type="KUKA"><RIst {cart}/><RSol {cart}/><AIPos {ax(q_deg)}/><ASPos {ax(HOME)}/>'
        f'<Delay D="{delay}"/><IPOC>{ipoc}</IPOC></Rob>'
    ).encode()


def naive_cycle(pkt: bytes) -> bytes:
    """What a straightforward driver does per cycle: parse the whole tree, build the reply tree."""
    root = ET.fromstring(pkt)
    a = root.find("AIPos")
    q = [float(a.get(f"A{i}")) for i in range(1, 7)]
    c = root.find("RIst")
    _x = [float(c.get(k)) for k in "XYZABC"]
    _d = int(root.find("Delay").get("D"))
    ipoc = root.find("IPOC").text
    sen = ET.Element("Sen", Type="ImFree")
    ET.SubElement(sen, "AK", {f"A{i}": f"{v - h:.4f}" for i, (v, h) in enumerate(zip(q, HOME, strict=True), 1)})
    ET.SubElement(sen, "IPOC").text = ipoc
    return ET.tostring(sen)


def hot_path_core(moving: bool) -> _RsiCore:
    """A driver core fed directly (no socket), mid-move if ``moving``: the exact per-cycle code."""
    core = _RsiCore(RsiConfig(host="127.0.0.1", port=0))
    core._handle(sim_packet(1000, HOME), ("127.0.0.1", 1))
    core.enable()
    if moving:  # a slow, long move so every timed cycle evaluates the profile
        core.plan_move(list(HOME + [80.0, -30.0, 20.0, 40.0, -30.0, 60.0]), 0.004, 0.5)  # ~350 s long
    return core


def interleaved_times(variants: dict, items: list, rounds: int = 7) -> dict[str, float]:
    """Median over rounds of the mean time per call (s) of each variant; the variants take turns
    within every round, so a change of machine load hits all of them alike."""
    per: dict[str, list[float]] = {k: [] for k in variants}
    n = len(items) // rounds
    for r in range(rounds):
        chunk = items[r * n : (r + 1) * n]
        for name, fn in variants.items():
            t0 = time.perf_counter()
            for it in chunk:
                fn(it)
            per[name].append((time.perf_counter() - t0) / n)
    return {k: statistics.median(v) for k, v in per.items()}


def micro_benchmark(n: int) -> list[tuple[str, float]]:
    rng = np.random.default_rng(0)
    pkts = [sim_packet(1004 + 4 * i, HOME + rng.normal(0, 1e-3, 6)) for i in range(n)]
    peer = ("127.0.0.1", 1)
    idle, mv, mv2 = hot_path_core(False), hot_path_core(True), hot_path_core(True)
    names = [b"A1", b"A2", b"A3", b"A4", b"A5", b"A6"]
    cart = [b"X", b"Y", b"Z", b"A", b"B", b"C"]

    def full(p: bytes) -> bytes:  # hot path + scanning AIPos and RIst every cycle as well
        _attr_floats(p, b"AIPos", names)
        _attr_floats(p, b"RIst", cart)
        return mv2._handle(p, peer)

    labels = {
        "idle": "driver hot path, idle (IPOC + Delay + reply)",
        "move": "driver hot path, mid-move (+ profile, clamps)",
        "full": "  ... + scanning AIPos and RIst every cycle",
        "naive": "naive ElementTree parse + build",
    }
    t = interleaved_times(
        {"idle": lambda p: idle._handle(p, peer), "move": lambda p: mv._handle(p, peer), "full": full,
         "naive": naive_cycle},
        pkts,
    )
    assert mv._move is not None and mv2._move is not None, "the timed move ended early"
    return [(labels[k], t[k]) for k in ("idle", "move", "full", "naive")]


def report_kernel_view(a: argparse.Namespace, tim: dict, dstats, lat: np.ndarray, cycle_s: float, edges: list,
                       beyond: int, s, sim_kernel_ts: bool) -> dict:
    """Print the latency on kernel timestamps and its split by side (see kernel_view); returns it."""
    k = kernel_view(tim, dstats, lat, cycle_s)
    if a.dump:
        np.savez(a.dump, sim_latency=lat, **{f"sim_{n}": v for n, v in tim.items()},
                 drv_ipoc=np.frombuffer(dstats.cycle_ipoc, np.int64), drv_rx_kernel_ns=np.frombuffer(dstats.rx_kernel_ns, np.int64),
                 drv_rx_user_ns=np.frombuffer(dstats.rx_user_ns, np.int64), drv_sent_ns=np.frombuffer(dstats.sent_ns, np.int64))
    if not (sim_kernel_ts and dstats.kernel_timestamps):
        print("kernel receive timestamps (SO_TIMESTAMPNS) not available here: no split by side")
    else:
        print("on the kernel's receive timestamps (packet at the driver's socket -> reply at the controller's socket:")
        print("what a controller whose receive is real-time sees; the simulator's own stalls left out)")
        w = k["wire_ms"]
        for lo, hi in itertools.pairwise(edges):
            c = int(((w >= lo) & (w < hi)).sum())
            label = f"{lo:g} - {hi:g}" if hi < math.inf else f">= {lo:g}"
            print(f"  {label:<16}{c:>10}{c / len(lat):>10.2%}")
        print(f"  {'late (> cycle)':<16}{k['late']:>10}{k['late'] / len(lat):>10.2%}")
        print(f"  median {np.median(w):.3f} ms, p99 {np.percentile(w, 99):.3f} ms, p99.9 {np.percentile(w, 99.9):.3f} ms, "
              f"max {w.max():.3f} ms")
        print(f"  replies later than 1 ms: {k['beyond']} (target 0)")
        d, wk = k["driver_ms"], k["wake_ms"]
        print(f"  the driver's share (packet at its socket -> reply handed to the kernel): median {np.median(d) * 1e3:.0f} us, "
              f"p99.9 {np.percentile(d, 99.9) * 1e3:.0f} us, max {d.max():.3f} ms, {int((d >= 1.0).sum())} >= 1 ms; "
              f"of it the wake-up (socket -> thread): median {np.median(wk) * 1e3:.0f} us, max {wk.max():.3f} ms")
        print(f"  of the {beyond} replies the simulator saw later than 1 ms: {k['sim_side']} reached its socket within 1 ms "
              f"(the simulator's own stall), {beyond - k['sim_side']} did not; the simulator took "
              f"{s.seen_late_arrived_in_time} replies as on time that it read only after the deadline")
    print()
    return k


def kernel_view(tim: dict, dstats, lat: np.ndarray, cycle_s: float) -> dict:
    """Reply latency on kernel timestamps, per cycle: the reply's arrival at the controller's socket
    minus the packet's arrival at the driver's socket (joined on IPOC), the driver's share of it
    (reply handed to the kernel minus packet arrival) and its wake-up (thread has it minus arrival)."""
    if not dstats.kernel_timestamps or tim["ipoc"].size == 0:
        return {}
    d_ipoc = np.frombuffer(dstats.cycle_ipoc, np.int64)
    order = np.argsort(d_ipoc, kind="stable")
    pos = np.searchsorted(d_ipoc[order], tim["ipoc"])
    pos = np.minimum(pos, d_ipoc.size - 1)
    idx = order[pos]
    seen = d_ipoc[idx] == tim["ipoc"]  # cycles whose packet reached the driver
    rx = np.frombuffer(dstats.rx_kernel_ns, np.int64)[idx]
    woke = np.frombuffer(dstats.rx_user_ns, np.int64)[idx]
    sent = np.frombuffer(dstats.sent_ns, np.int64)[idx]
    arrived = tim["reply_kernel_ns"] > 0
    ok = seen & arrived
    wire = (tim["reply_kernel_ns"][ok] - rx[ok]) / 1e6
    sim_ms = lat * 1e3
    sim_beyond = ~(sim_ms < 1.0)  # nan (late) counts as beyond
    wire_all = np.full(lat.size, np.inf)
    wire_all[ok] = wire
    return {
        "wire_ms": wire, "late": int((~ok).sum()), "beyond": int((wire >= 1.0).sum()) + int((~ok).sum()),
        "driver_ms": (sent[seen] - rx[seen]) / 1e6, "wake_ms": (woke[seen] - rx[seen]) / 1e6,
        "sim_side": int((sim_beyond & (wire_all < 1.0)).sum()),
    }


def cpu_idle_share(t0: list[int], t1: list[int]) -> float:
    d = [b - a for a, b in zip(t0, t1, strict=True)]
    return (d[3] + d[4]) / max(1, sum(d))  # idle + iowait over all


def cpu_steal_share(t0: list[int], t1: list[int]) -> float:
    """Share of the CPU time the hypervisor gave to others (steal): in a VM, time when no priority
    inside it can run anything."""
    d = [b - a for a, b in zip(t0, t1, strict=True)]
    return d[7] / max(1, sum(d)) if len(d) > 7 else 0.0


def cpu_times() -> list[int]:
    with open("/proc/stat") as f:
        return [int(x) for x in f.readline().split()[1:]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=10_000)
    ap.add_argument("--cycle-ms", type=float, default=4.0)
    ap.add_argument("--backend", choices=("process", "thread"), default="process")
    ap.add_argument("--no-load", action="store_true", help="do not start the busy-loop process")
    ap.add_argument("--gil-load", action="store_true", help="also keep a CPU-bound Python thread busy in this process")
    ap.add_argument("--rt", type=int, default=0, help="SCHED_FIFO priority for the driver's receive thread (0: off)")
    ap.add_argument("--sim-rt", type=int, default=None, metavar="PRIO",
                    help="SCHED_FIFO priority of the simulated controller's cycle (default: --rt)")
    ap.add_argument("--rt-cpu", type=int, default=-1,
                    help="RsiConfig.rt_cpu: CPU for the real-time receive thread (-1: the last one, -2: not pinned)")
    ap.add_argument("--floor", type=int, default=0, metavar="PRIO",
                    help="only the machine's floor: a bare SCHED_FIFO PRIO thread's timer wake-ups every cycle")
    ap.add_argument("--idle", action="store_true", help="no moves: the station process makes no calls during the run")
    ap.add_argument("--dump", default="", help="write the per-cycle timestamps of both sides to this .npz file")
    ap.add_argument("--micro", type=int, default=35_000, help="packets per micro-benchmark variant")
    ap.add_argument("--compare-rt", type=int, default=0, metavar="PRIO",
                    help="run twice: normal priority, then SCHED_FIFO PRIO; print both and a summary table")
    a = ap.parse_args()
    if a.compare_rt:
        compare_rt(a)
        return
    if a.floor:
        floor(a)
        return
    cycle_s = a.cycle_ms / 1000.0

    load0, cpu0 = os.getloadavg()[0], cpu_times()
    busy = None if a.no_load else subprocess.Popen([sys.executable, "-c", "while True: pass"])
    stop_gil = threading.Event()
    gil_thread = None
    sim_rt = a.rt if a.sim_rt is None else a.sim_rt
    robot = KukaRsiRobot("kuka-rsi://127.0.0.1:0", backend=a.backend, cycle_s=cycle_s, rt_priority=a.rt,
                         rt_cpu=a.rt_cpu, loss_timeout_s=1.0)
    sim = None
    try:
        port = robot.listen()
        sim = start_kuka_simulator(f"127.0.0.1:{port}", cycle_s=cycle_s, process=True, seed=7,
                                   max_late_packets=10**9, record=a.cycles + 1000, rt_priority=sim_rt)
        robot.connect()
        robot.enable_motion()
        if a.gil_load:
            def spin() -> None:
                x = 0
                while not stop_gil.is_set():
                    x += 1
            gil_thread = threading.Thread(target=spin, daemon=True)
            gil_thread.start()
        # Back-and-forth moves until the cycle budget is spent.
        targets = [HOME + [25.0, -15.0, 20.0, 30.0, -25.0, 45.0], HOME]
        t0 = time.monotonic()
        moves = 0
        while a.idle and sim.stats().cycles < a.cycles:
            time.sleep(0.5)
        while sim.stats().cycles < a.cycles:
            try:
                robot.move_joints(targets[moves % 2] * DEG, speed=1.0, accel=4.0, timeout_s=10.0)
                moves += 1
            except Exception as e:  # report, keep measuring
                print(f"move failed: {e}")
                break
        run_s = time.monotonic() - t0
        cpu1 = cpu_times()
        stop_gil.set()
        s = sim.stats()
        lat = sim.latencies()[: a.cycles]
        tim = {k: v[: a.cycles] for k, v in sim.timings().items() if k != "kernel_timestamps"}
        sim_kernel_ts = bool(sim.timings()["kernel_timestamps"][0])
        dstats = robot.stats()
        rt_detail = robot.realtime_status().detail
        sim_rt_detail = str(sim.realtime_status()["detail"])
    finally:
        stop_gil.set()
        robot.close()
        if sim is not None:
            sim.close()
    micro = micro_benchmark(a.micro)  # same process, the busy loop still running
    if busy is not None:
        busy.terminate()
        busy.wait()

    ok = lat[~np.isnan(lat)] * 1e3
    n_late = int(np.isnan(lat).sum())
    edges = [0, 0.1, 0.2, 0.5, 1.0, 2.0, cycle_s * 1e3, math.inf]
    print()
    print(f"KUKA RSI benchmark: {len(lat)} cycles at {a.cycle_ms:g} ms in {run_s:.1f} s, {moves} moves; backend "
          f"{a.backend}; busy-loop process {'off' if a.no_load else 'on'}; GIL-load thread {'on' if a.gil_load else 'off'}"
          f"; SCHED_FIFO driver {a.rt or 'off'}, controller {sim_rt or 'off'}")
    print(f"real-time: {rt_detail}")
    print(f"controller: {sim_rt_detail}")
    print(f"machine: {os.cpu_count()} cores, load average {load0:.2f} before; {cpu_idle_share(cpu0, cpu1):.0%} CPU idle "
          "during the run (a quiet machine with the busy loop shows ~50%); "
          f"{cpu_steal_share(cpu0, cpu1):.1%} stolen by the hypervisor")
    print()
    print("reply latency (controller: send -> matching reply)")
    print(f"  {'bin (ms)':<16}{'replies':>10}{'share':>10}")
    for lo, hi in itertools.pairwise(edges):
        c = int(((ok >= lo) & (ok < hi)).sum())
        label = f"{lo:g} - {hi:g}" if hi < math.inf else f">= {lo:g} (sim overrun)"
        print(f"  {label:<16}{c:>10}{c / len(lat):>10.2%}")
    print(f"  {'late (> cycle)':<16}{n_late:>10}{n_late / len(lat):>10.2%}")
    print()
    print(f"  median {np.median(ok):.3f} ms, p99 {np.percentile(ok, 99):.3f} ms, p99.9 {np.percentile(ok, 99.9):.3f} ms, "
          f"max {ok.max():.3f} ms")
    beyond = int((ok >= 1.0).sum()) + n_late
    print(f"  replies later than 1 ms: {beyond} (target 0); late per the controller (Delay): {s.late}; "
          f"simulator overruns: {s.overruns}")
    pt = np.array(dstats.proc_times_s) * 1e6
    print(f"  driver receive->sent per cycle, in the loop: median {np.median(pt):.1f} us, p99 {np.percentile(pt, 99):.1f} us "
          f"(includes the sendto syscall)")
    print()
    k = report_kernel_view(a, tim, dstats, lat, cycle_s, edges, beyond, s, sim_kernel_ts)
    print("SUMMARY " + json.dumps({"beyond_sim": beyond, "late": s.late, "beyond_kernel": k.get("beyond", "?"),
                                   "driver_beyond": int((k["driver_ms"] >= 1.0).sum()) if "driver_ms" in k else "?",
                                   "max_kernel": round(float(k["wire_ms"].max()), 3) if "wire_ms" in k else "?",
                                   "p999_kernel": round(float(np.percentile(k["wire_ms"], 99.9)), 3) if "wire_ms" in k else "?",
                                   "max_sim": round(float(ok.max()), 3), "load": round(load0, 2),
                                   "steal": f"{cpu_steal_share(cpu0, cpu1):.1%}", "grant": rt_detail,
                                   "sim_stall": k.get("sim_side", "?"), "overruns": s.overruns}))
    print()
    print("per-cycle processing time (same packets, same process, busy loop running)")
    naive = micro[-1][1]
    print(f"  {'variant':<50}{'us/cycle':>10}{'vs naive':>10}")
    for name, t in micro:
        print(f"  {name:<50}{t * 1e6:>10.2f}{naive / t:>9.1f}x")


def floor(a: argparse.Namespace) -> None:
    """The baseline no driver can beat on this machine: a bare thread under SCHED_FIFO (memory
    locked, pinned like the driver's receive thread, no Python work, no sockets) sleeping one cycle
    at a time; how late its wake-ups come, with the same busy-loop process running."""
    from drivers import realtime

    busy = None if a.no_load else subprocess.Popen([sys.executable, "-c", "while True: pass"])
    load0, cpu0 = os.getloadavg()[0], cpu_times()
    try:
        cpus = sorted(os.sched_getaffinity(0))
        st = realtime.make_realtime(a.floor, "the floor probe", cpu=cpus[-1] if len(cpus) > 1 and a.rt_cpu != -2 else None)
        period = int(a.cycle_ms * 1e6)
        late = np.empty(a.cycles, np.int64)
        for i in range(a.cycles):
            t0 = time.monotonic_ns()
            time.sleep(period / 1e9)
            late[i] = time.monotonic_ns() - t0 - period
    finally:
        if busy is not None:
            busy.terminate()
            busy.wait()
    cpu1 = cpu_times()
    ms = late / 1e6
    print(f"floor: {st.detail}")
    print(f"  timer wake-ups later than 1 ms: {int((ms >= 1.0).sum())} of {a.cycles}; median {np.median(ms) * 1e3:.0f} us, "
          f"p99.9 {np.percentile(ms, 99.9):.3f} ms, max {ms.max():.3f} ms")
    print("SUMMARY " + json.dumps({"beyond_kernel": int((ms >= 1.0).sum()), "max_kernel": round(float(ms.max()), 3),
                                   "p999_kernel": round(float(np.percentile(ms, 99.9)), 3), "load": round(load0, 2),
                                   "steal": f"{cpu_steal_share(cpu0, cpu1):.1%}", "grant": st.detail}))


def compare_rt(a: argparse.Namespace) -> None:
    """The measurement at normal priority and with --rt a.compare_rt, one after the other (each in
    a process of its own, so the first one's scheduling cannot leak into the second)."""
    common = ["--cycles", str(a.cycles), "--cycle-ms", f"{a.cycle_ms:g}", "--backend", a.backend, "--micro", "2000"]
    common += (["--no-load"] if a.no_load else []) + (["--gil-load"] if a.gil_load else [])
    common += ["--rt-cpu", str(a.rt_cpu)]
    rows = []
    for rt in (0, a.compare_rt, -a.compare_rt):  # the last: the machine's floor at that priority
        args = ["--rt", str(rt)] if rt >= 0 else ["--floor", str(-rt)]
        r = subprocess.run([sys.executable, __file__, *common, *args], capture_output=True, text=True)
        print(r.stdout, end="")
        if r.returncode != 0:
            print(r.stderr, end="")
        got: dict = {}
        for line in r.stdout.splitlines():
            if line.startswith("SUMMARY "):
                got = json.loads(line[len("SUMMARY "):])
        rows.append((rt, got))
    print()
    print(f"RSI replies later than 1 ms over {a.cycles} cycles of {a.cycle_ms:g} ms, busy-loop process "
          f"{'off' if a.no_load else 'on'}")
    print()
    print("| set-up | > 1 ms, as the simulator saw them | > 1 ms, kernel timestamps | driver's share >= 1 ms | "
          "late (Delay) | simulator stalls | p99.9 ms | max ms | load before | CPU stolen | real-time granted |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for rt, g in rows:
        name = ("normal priority" if rt == 0 else f"realtime_priority = {rt}" if rt > 0 else
                f"floor: a bare SCHED_FIFO {-rt} thread's timer wake-ups")
        cells = [g.get(key, "?") for key in ("beyond_sim", "beyond_kernel", "driver_beyond", "late", "sim_stall",
                                              "p999_kernel", "max_kernel", "load", "steal", "grant")]
        print(f"| {name} | " + " | ".join(str(c) for c in cells) + " |")


if __name__ == "__main__":
    main()
