"""Every fault kind of the simulated station, rehearsed through the command line (issue 8).

One fast case per kind (6 views, the fault at view 3, a high time scale), each on a robot it
applies to — the UR kinds through the real ur_rtde against the UR simulator, the RSI kinds through
the RSI driver, the serial kinds on a pty. Each case checks (tests/station/sim_fault_cases.py):
the exit code (4: the arm's stop confirmed, 5: not, 0: retried and recovered), ONE error line
naming the device and the real cause, the arm's state told only as confirmed, no ur_rtde console
output on the terminal, the dataset valid (every line parses, no duplicate ids, every image
decodes), ``station acquire --resume`` recording every planned view exactly once, and
``station calibrate`` then working. Every kind on every robot: tests/benchmarks/bench_faults.py.
"""

from __future__ import annotations

import io
import json
import warnings
from contextlib import redirect_stderr

import pytest

from tests.station.sim_fault_cases import EXPECT, SPECS, run_case

# (kind, robot, time scale): the UR and sim kinds at 50x, RSI at its default (2x: its 4 ms cycle
# is real time divided by the scale, and a loaded 2-core machine misses cycles beyond that).
CASES = [
    ("pstop", "ur", 50), ("drop", "ur", 50), ("stall", "ur", 50), ("slow", "ur", 50), ("kill", "ur", 50),
    ("camera", "sim", 50), ("camera-stuck", "sim", 50), ("rsi-loss", "kuka", None), ("rsi-off", "kuka", None),
    ("rsi-late", "kuka", None), ("serial-garbage", "sim", 50), ("serial-silent", "sim", 50),
    ("serial-disconnect", "sim", 50), ("board-bump", "sim", 50),
]


def test_every_kind_has_a_case():
    from station.simulated import _faults

    assert sorted(k for k, _, _ in CASES) == sorted(_faults.KINDS) == sorted(SPECS) == sorted(EXPECT)
    for kind, robot, _ in CASES:
        assert robot in _faults.KINDS[kind].robots


# Cases run side by side: most of a case's time is waiting (moves, settling, the stop's
# confirmation, reconnection delays, process start-up), so three at once keep the group short.
WORKERS = 3


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory):
    """Every case's CaseResult by kind. A case whose checks failed is run once more, alone: the
    simulators' real-time cycles (UR 500 Hz, RSI 4 ms / time scale) can miss on a loaded 2-core
    machine (tests/conftest.py re-runs such tests too); only a failure that repeats counts."""
    from concurrent.futures import ThreadPoolExecutor

    def one(case, attempt=0):
        kind, robot, ts = case
        folder = tmp_path_factory.mktemp(f"{kind}-{robot}-{attempt}")
        return run_case(kind, robot, folder, time_scale=ts)

    # The longest first (RSI runs in real time / 2, the UR cases start a simulator per run), so no
    # long case is left to run alone at the end.
    order = sorted(CASES, key=lambda c: {"kuka": 0, "ur": 1}.get(c[1], 2))
    with ThreadPoolExecutor(WORKERS) as pool:
        results = dict(zip([c[0] for c in order], pool.map(one, order), strict=True))
    for case in CASES:
        if results[case[0]].problems:
            first = results[case[0]].problems
            results[case[0]] = one(case, 1)
            if not results[case[0]].problems:
                warnings.warn(f"fault case {case[0]}@{case[1]} passed only when run again: {first}", stacklevel=1)
    return results


@pytest.mark.parametrize(("kind", "robot", "time_scale"), CASES, ids=[f"{k}-{r}" for k, r, _ in CASES])
def test_fault_is_told_truly_and_the_dataset_resumes_and_calibrates(outcomes, kind, robot, time_scale):
    r = outcomes[kind]
    assert not r.problems, "\n".join(r.problems)
    assert r.code in EXPECT[kind].codes and r.resume_ok and r.calibrate_ok
    ds = json.loads((r.folder / "dataset.json").read_text())
    runs = ds["acquisition"]["runs"]
    assert runs[0]["sim_faults_fired"] == [SPECS[kind]]  # the fault fired in the first run ...
    assert all(not x.get("sim_faults_fired") for x in runs[1:])  # ... and not again on --resume
    if r.code:
        assert runs[0]["stop_confirmed"] is (r.code == 4) and runs[0]["error"] in r.error_line
        assert [x["status"] for x in runs] == ["failed", "complete"]
    if robot == "ur" and kind in ("drop", "kill"):  # ur_rtde's own words on the lost link: in the log only
        assert "drivers.ur.rtde: " in (r.folder / "station.log").read_text()
    if EXPECT[kind].retried:  # the retry is recorded in the shot it saved and in the run
        what = EXPECT[kind].retried.split()[1]
        assert runs[0]["retries"] == {what: 1}
        shots = [json.loads(x) for x in (r.folder / "shots.jsonl").read_text().splitlines()]
        assert [s["id"] for s in shots if s.get("retries")] == [int(SPECS[kind].split("@")[1]) - 1]


INAPPLICABLE = [(k, r) for k in sorted(EXPECT) for r in ("sim", "ur", "kuka")
                if r not in __import__("mocks.faults", fromlist=["KINDS"]).KINDS[k].robots]


@pytest.mark.parametrize(("kind", "robot"), INAPPLICABLE, ids=[f"{k}-{r}" for k, r in INAPPLICABLE])
def test_inapplicable_kind_is_refused_in_one_line(tmp_path, kind, robot):
    from station.cli import run

    err = io.StringIO()
    with redirect_stderr(err):
        code = run(["acquire", "--sim", "--robot", robot, "--sim-fault", SPECS[kind], "--out", str(tmp_path / "ds")])
    assert code == 2
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: fault {SPECS[kind]} does not apply to the simulated "
                                                   f"robot {robot!r} ({kind} applies to --robot "), lines
    assert not (tmp_path / "ds").exists()  # refused before anything was made, started or moved
