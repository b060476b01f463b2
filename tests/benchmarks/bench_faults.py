"""Benchmark: every fault kind of the simulated station on every robot it applies to (issue 8).

    .venv/bin/python tests/benchmarks/bench_faults.py                   # the whole matrix
    .venv/bin/python tests/benchmarks/bench_faults.py --kinds pstop,kill --robots ur

Each case is what tests/station/sim_fault_cases.py runs: ``station acquire --sim --robot R
--views 6 --sim-fault KIND@3[:ARG]`` through the console script (UR through the real ur_rtde
against the UR simulator, KUKA through the RSI driver, the instrument on a pty), then
``station acquire --resume`` and ``station calibrate``. Printed per case: the exit code, the
line the operator sees (its common tail "; DS: n of 6 views recorded; resume with: ..." cut),
"told after" (wall s from the fault's view beginning, as station.log has it, to the line:
the faults fire half-way through the move to the view, so this includes half a move), whether
--resume recorded every planned view exactly once, whether calibrate then worked, and the
case's wall time against the fault-free run of the same robot measured in the same run
(the baseline rows "none"). Exit status 1 when any case fails a check (listed below the table).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mocks.faults import KINDS  # noqa: E402
from tests.station.sim_fault_cases import CaseResult, run_case  # noqa: E402

ROBOTS = ("sim", "ur", "kuka")


def short(line: str) -> str:
    """The error line without the tail every fault shares (the dataset count and the resume hint)."""
    for end in ("; the arm is stopped", "; check the cell"):
        i = line.find(end)
        if i >= 0:
            return line[:i + len(end)]
    return line


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kinds", default="", help="comma-separated kinds (default: every kind)")
    ap.add_argument("--robots", default=",".join(ROBOTS), help="comma-separated robots (default: sim,ur,kuka)")
    ap.add_argument("--workers", type=int, default=2, help="cases run side by side (default 2)")
    ap.add_argument("--time-scale", type=float, default=None,
                    help="simulated s per wall s for sim and ur (default: the station's, 20; kuka keeps 2)")
    ap.add_argument("--no-calibrate", action="store_true", help="skip station calibrate after each case")
    a = ap.parse_args(argv)
    kinds = [k for k in (a.kinds.split(",") if a.kinds else KINDS) if k]
    robots = [r for r in a.robots.split(",") if r]
    cases = [("none", r) for r in robots] + [(k, r) for k in kinds for r in robots if r in KINDS[k].robots]
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        def one(case: tuple[str, str]) -> CaseResult:
            kind, robot = case
            folder = Path(tmp) / f"{kind}-{robot}"
            folder.mkdir()
            ts = a.time_scale if robot != "kuka" else None
            r = run_case(kind, robot, folder, time_scale=ts, calibrate=not a.no_calibrate)
            print(f"  {kind}@{robot}: exit {r.code} in {r.seconds:.1f} s{'' if not r.problems else ' (CHECKS FAILED)'}",
                  flush=True)
            return r

        with ThreadPoolExecutor(max(1, a.workers)) as pool:
            results = list(pool.map(one, cases))
    wall = time.monotonic() - t0
    base = {r.robot: r.seconds for r in results if r.kind == "none"}
    print()
    print(f"Fault matrix: {len(results) - len(base)} cases + {len(base)} baselines, 6 views, fault at view 3, "
          f"{a.workers} side by side, {wall:.0f} s wall")
    print()
    print("| kind | robot | exit | told after | resume | calibrate | time (x no fault) | the line |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        told = "" if r.told_after_s is None else f"{r.told_after_s:.2f} s"
        ratio = f"{r.seconds:.0f} s ({r.seconds / base[r.robot]:.1f}x)" if base.get(r.robot) else f"{r.seconds:.0f} s"
        line = (short(r.error_line) or r.note or "(none)").replace("|", "\\|")
        ok = lambda b: "ok" if b else "FAIL"  # noqa: E731
        print(f"| {r.kind} | {r.robot} | {r.code} | {told} | {ok(r.resume_ok)} | "
              f"{ok(r.calibrate_ok) if not a.no_calibrate else '-'} | {ratio} | {line} |")
    failed = [r for r in results if r.problems]
    for r in failed:
        print(f"\n{r.kind}@{r.robot}: " + "\n  ".join(r.problems))
    print(f"\n{len(results) - len(failed)} of {len(results)} cases passed every check")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
