"""One rehearsed fault of the simulated station, run as an operator would (issue 8), and what it
showed: shared by tests/station/test_sim_faults.py (one fast case per kind) and
tests/benchmarks/bench_faults.py (every kind on every robot it applies to).

``run_case(kind, robot, folder)`` (kind "none": no fault, the baseline) runs ``station acquire --sim --robot ROBOT --sim-fault SPEC``
(the console script, so the terminal output is what an operator sees, ur_rtde's own included),
checks the dataset it left, resumes it (``station acquire --resume``), checks every planned view
was recorded exactly once and runs ``station calibrate`` on it. ``EXPECT[kind]`` says what each
kind must end with: the exit code (4: the arm's stop confirmed; 5: not confirmed; 0: recovered)
and a pattern the one error line must match (the device and the real cause).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
STATION = [sys.executable, "-m", "station.cli"]
VIEWS = 6
FAULT_VIEW = 3  # counted from 1: two shots before the fault, three or four after it on --resume

# Spec (with its argument) of each kind as the cases fire it.
SPECS = {
    "pstop": f"pstop@{FAULT_VIEW}",
    "drop": f"drop@{FAULT_VIEW}:10",  # down longer than the stop's confirmation: nothing to confirm
    "stall": f"stall@{FAULT_VIEW}:10",
    "slow": f"slow@{FAULT_VIEW}:5",  # beyond the driver's 3 s command deadline
    "kill": f"kill@{FAULT_VIEW}",
    "camera": f"camera@{FAULT_VIEW}",
    "camera-stuck": f"camera-stuck@{FAULT_VIEW}",
    "rsi-loss": f"rsi-loss@{FAULT_VIEW}:300",  # 1.2 s of RSI cycles: beyond the driver's 0.5 s
    "rsi-off": f"rsi-off@{FAULT_VIEW}",
    "rsi-late": f"rsi-late@{FAULT_VIEW}",
    "serial-garbage": f"serial-garbage@{FAULT_VIEW}",
    "serial-silent": f"serial-silent@{FAULT_VIEW}",
    "serial-disconnect": f"serial-disconnect@{FAULT_VIEW}",
    "board-bump": f"board-bump@{FAULT_VIEW}:2",
}

_UR = r"UR ur://127\.\d+\.\d+\.\d+"
_SIM = r"robot sim://\w+\?seed=0&time_scale=[\d.]+"
_CAM = r"camera sim://\w+\?seed=0"
_RSI = r"KUKA RSI controller 127\.0\.0\.1:\d+ stopped sending to kuka-rsi://127\.0\.0\.1:\d+: no packet for \d+ ms"
_INST = r"instrument /dev/pts/\d+"


@dataclass(frozen=True)
class Expect:
    """codes: the exit codes the kind may end with (two when whether the stop is confirmed depends
    on timing: the message must then say which); line: {robot: pattern} of the error line;
    retried: the summary's retry note of a recovered run."""

    codes: tuple[int, ...]
    line: dict[str, str] = field(default_factory=dict)
    retried: str = ""


EXPECT: dict[str, Expect] = {
    "pstop": Expect((4,), {"ur": _UR + r": protective stop \(safety mode PROTECTIVE_STOP, safety_status_bits 0x[0-9a-f]+\) "
                                  r"during the move to \[",
                           "sim": _SIM + r": protective stop at 50% of move \d+"}),
    "drop": Expect((4, 5), {"ur": _UR + r": (connection lost: the RTDE connection to 127\.[\d.]+:30004 closed|the control "
                                 r"connection to 127\.[\d.]+:30004 was lost during the move)",
                            "sim": _SIM + r": connection lost during the move"}),
    "stall": Expect((4, 5), {"ur": _UR + r": (the controller stopped answering during the move to \[.*\(no RTDE data "
                                  r"from 127\.[\d.]+:30004 for|the controller is not answering: no RTDE data from 127\.[\d.]+:30004)"}),
    "slow": Expect((4, 5), {"ur": _UR + r": the controller did not acknowledge moveJ within 3 s \(slow or unresponsive "
                                 r"controller\)"}),
    "kill": Expect((5,), {"ur": _UR + r": connection lost: the RTDE connection to 127\.[\d.]+:30004 closed; connecting "
                                 r"again failed",
                          "kuka": _RSI}),
    "camera": Expect((0,), retried="1 capture"),
    "camera-stuck": Expect((4,), {r: _CAM + r": it returned a frame no newer than view \d+'s \(a frozen or stale frame\); "
                                     r"stopped after 2 capture\(s\)" for r in ("sim", "ur", "kuka")}),
    "rsi-loss": Expect((5,), {"kuka": _RSI}),
    "rsi-off": Expect((5,), {"kuka": _RSI}),
    "rsi-late": Expect((5,), {"kuka": _RSI + r" after IPOC \d+; our last \d+ replies were late for it"}),
    "serial-garbage": Expect((0,), retried="1 instrument"),
    "serial-silent": Expect((0,), retried="1 instrument"),
    "serial-disconnect": Expect((4,), {r: _INST + r": connection lost (writing command|awaiting reply to) 'MEAS:TEMP\?'"
                                          for r in ("sim", "ur", "kuka")}),
    "board-bump": Expect((0,)),
}

# What ur_rtde prints on its own when a link fails: none of it may reach the operator's terminal.
RTDE_NOISE = re.compile(r"RTDE|Reconnecting|Connection refused|End of file|boost|asio|Exception", re.IGNORECASE)
# Lines of a run's stderr that are not about the fault: progress, the plan, warnings, notes.
_OTHER = re.compile(r"^(warning: |plan: |planning within |view \d+ \(\d+\)|acquiring|\s*$)")


@dataclass
class CaseResult:
    kind: str
    robot: str
    folder: Path  # the dataset
    code: int
    error_line: str  # the one error line ("" when none)
    problems: list[str]  # every check that failed, in words (empty: the case passed)
    told_after_s: float | None  # wall s from the fault's view beginning to the error line in station.log
    resume_ok: bool
    calibrate_ok: bool
    seconds: float
    note: str = ""  # a recovered run's retry note ("retried (policy [retries]): 1 capture")


def _station(args: list[str], timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "COLUMNS": "200"}
    return subprocess.run(STATION + args, cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)


def dataset_problems(folder: Path) -> list[str]:
    """What is wrong with a dataset as files: a line of shots.jsonl that does not parse, a shot id
    twice, an image missing or not decodable (empty: nothing)."""
    import cv2

    problems: list[str] = []
    ids: list[int] = []
    for n, line in enumerate((folder / "shots.jsonl").read_text().splitlines(), 1):
        try:
            shot = json.loads(line)
        except ValueError as e:
            problems.append(f"shots.jsonl line {n} does not parse: {e}")
            continue
        ids.append(int(shot["id"]))
        img = folder / shot["image"]
        if not img.is_file():
            problems.append(f"shot {shot['id']}: {img} missing")
        elif cv2.imread(str(img), cv2.IMREAD_UNCHANGED) is None:
            problems.append(f"shot {shot['id']}: {img} does not decode")
    if len(ids) != len(set(ids)):
        problems.append(f"duplicate shot ids: {sorted(ids)}")
    return problems


def shot_ids(folder: Path) -> list[int]:
    return sorted(int(json.loads(x)["id"]) for x in (folder / "shots.jsonl").read_text().splitlines() if x.strip())


def _told_after(folder: Path) -> float | None:
    """From station.log: wall s from 'simulated fault ... armed' to the acquisition's fault line."""
    log = folder / "station.log"
    if not log.is_file():
        return None
    armed = told = None
    for line in log.read_text().splitlines():
        stamp = line.split(" ", 1)[0]
        if "simulated fault" in line and " armed " in line and armed is None:
            armed = stamp
        elif "acquisition fault:" in line and told is None:
            told = stamp
    if armed is None or told is None:
        return None
    from datetime import datetime

    def t(s: str) -> float:
        return datetime.fromisoformat(s.replace("Z", "+00:00")).timestamp()

    return t(told) - t(armed)


def run_case(kind: str, robot: str, folder: Path, *, time_scale: float | None = None, spec: str | None = None,  # noqa: C901 -- one expectation branch per fault kind and robot; split pending (issue 10)
             calibrate: bool = True) -> CaseResult:
    """Rehearse one fault kind on one simulated robot into folder/ds and check everything the issue
    asks (see the module docstring); the failed checks are in ``problems``."""
    t0 = time.monotonic()
    exp = EXPECT.get(kind, Expect((0,)))  # kind "none": a run without a fault (the baseline)
    spec = spec or SPECS.get(kind, "")
    ds = folder / "ds"
    args = ["acquire", "--sim", "--robot", robot, "--views", str(VIEWS), "--out", str(ds)]
    if spec:
        args += ["--sim-fault", spec]
    if time_scale is not None:
        args += ["--time-scale", f"{time_scale:g}"]
    r = _station(args)
    problems: list[str] = []
    lines = r.stderr.splitlines()
    errors = [x for x in lines if x.startswith("error: ")]
    line = errors[0][len("error: "):] if errors else ""
    if r.returncode not in exp.codes:
        problems.append(f"exit code {r.returncode}, expected {' or '.join(map(str, exp.codes))}: {r.stderr[-600:]!r}")
    if len(errors) > 1:
        problems.append(f"{len(errors)} error lines: {errors!r}")
    others = [x for x in lines if not x.startswith("error: ") and not _OTHER.match(x)]
    if others:
        problems.append(f"other lines on stderr: {others!r}")
    noise = [x for x in lines if RTDE_NOISE.search(x) and not x.startswith("error: ")]
    noise += [x for x in r.stdout.splitlines() if RTDE_NOISE.search(x)]
    if noise:
        problems.append(f"ur_rtde's console output on the terminal: {noise!r}")
    if r.returncode == 0:
        if errors:
            problems.append(f"exit 0 with an error line: {errors!r}")
        if exp.retried and f"retried (policy [retries]): {exp.retried}" not in r.stdout:
            problems.append(f"the retry is not reported ({exp.retried!r}): {r.stdout!r}")
    else:
        pattern = exp.line.get(robot)
        if not errors:
            problems.append(f"no error line: {r.stderr[-600:]!r}")
        elif pattern is not None and not re.match(pattern, line):
            problems.append(f"the line does not name the device and the cause ({pattern!r}): {line!r}")
        told = {4: "; the arm is stopped; ", 5: "; could not confirm the arm stopped: "}.get(r.returncode)
        if told is None or told not in line:
            problems.append(f"exit {r.returncode} but the line says {line!r} about the arm")
        if r.returncode == 5 and robot != "sim":
            if not re.search(r"could not confirm the arm stopped: (no link to|robot) (ur|kuka-rsi)://\S+.*; check the cell;", line):
                problems.append(f"an unconfirmed stop not told as such: {line!r}")
        if line.count("; the arm is stopped") + line.count("could not confirm the arm stopped") != 1:
            problems.append(f"the arm's state told other than once: {line!r}")
        head = re.split(r"; the arm is stopped|; could not confirm the arm stopped", line)[0]
        for name in set(re.findall(r"\b[a-z][a-z-]*://[^\s:;,)]+|/dev/pts/\d+", head)):
            if head.count(name) != 1:
                problems.append(f"the device {name} named {head.count(name)} times: {line!r}")
        if not line.endswith(f"resume with: station acquire --resume {ds}"):
            problems.append(f"no resume hint: {line!r}")
    told_after = _told_after(ds) if r.returncode != 0 else None
    if (ds / "shots.jsonl").is_file():
        problems += dataset_problems(ds)
    else:
        problems.append("no dataset")
        return CaseResult(kind, robot, ds, r.returncode, line, problems, told_after, False, False, time.monotonic() - t0)

    # Resume once the fault has cleared (it does not fire again), then calibrate.
    resume_ok = True
    if r.returncode != 0:
        rr = _station(["acquire", "--resume", str(ds)])
        if rr.returncode != 0:
            resume_ok = False
            problems.append(f"--resume exit {rr.returncode}: {rr.stderr[-600:]!r}")
    ids = shot_ids(ds)
    if ids != list(range(VIEWS)):
        resume_ok = False
        problems.append(f"views recorded after --resume: {ids}, expected each of 0..{VIEWS - 1} once")
    problems += dataset_problems(ds)
    calibrate_ok = False
    if calibrate and resume_ok:
        # Six views: all of them identify (the default holds a quarter out, too few for 30 parameters).
        rc = _station(["calibrate", str(ds), "--verify-fraction", "0", "--report", "md"])
        calibrate_ok = rc.returncode == 0 and (ds / "calibration" / "calibration.json").is_file()
        if not calibrate_ok:
            problems.append(f"calibrate exit {rc.returncode}: {rc.stderr[-600:]!r}")
    note = next((x for x in r.stdout.splitlines() if x.startswith("retried")), "")
    return CaseResult(kind, robot, ds, r.returncode, line, problems, told_after, resume_ok, calibrate_ok,
                      time.monotonic() - t0, note)
