"""`station plan` (random or optimal views into the acquisition's plan format) and
`station acquire --optimize`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from calib.planning import Plan

ROOT = Path(__file__).resolve().parents[2]
STATION = [sys.executable, "-m", "station.cli"]
SIM = str(ROOT / "fixtures" / "stations" / "sim.toml")


def test_plan_command_writes_an_optimal_plan_in_the_acquisition_format(tmp_path):
    out = tmp_path / "plan.json"
    r = subprocess.run(STATION + ["plan", "--config", SIM, "--out", str(out), "--views", "6", "--optimize", "d",
                                  "--pool", "30"], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "D-optimally from a pool of 30" in r.stdout and str(out) in r.stdout
    plan = Plan.from_json(out.read_text())
    assert len(plan.views) == 6 and plan.design["index"] > plan.design["random_median"]
    # refuses to overwrite, one line, usage exit code
    r = subprocess.run(STATION + ["plan", "--config", SIM, "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--force" in r.stderr
    r = subprocess.run(STATION + ["plan", "--config", SIM, "--out", str(tmp_path / "x.json"), "--optimize", "e"],
                       cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 2 and "--optimize must be d or o1" in r.stderr


def test_plan_help_and_acquire_optimize_checks(tmp_path):
    from typer.testing import CliRunner

    from station.cli import app

    r = CliRunner().invoke(app, ["plan", "--help"])
    assert r.exit_code == 0 and "Examples" in r.output and "station plan --config" in r.output
    r = subprocess.run(STATION + ["acquire", "--sim", "--optimize", "e", "--out", str(tmp_path / "ds")], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--optimize must be d or o1" in r.stderr and not (tmp_path / "ds").exists()


def test_acquire_sim_optimize_records_the_design_and_resume_refuses_it(tmp_path):
    """`station acquire --sim --optimize d`: the simulated acquisition runs on the chosen views and
    its dataset's plan carries the design record; a resume keeps its plan (no --optimize)."""
    ds = tmp_path / "ds"
    r = subprocess.run(STATION + ["acquire", "--sim", "--optimize", "d", "--views", "4", "--time-scale", "200",
                                  "--out", str(ds)], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "D-optimally from a pool of" in r.stderr + r.stdout
    meta = json.loads((ds / "dataset.json").read_text())
    design = meta["plan"]["design"]
    assert design["criterion"] == "d" and design["index"] > design["random_median"]
    assert len(meta["plan"]["views"]) == 4 and len((ds / "shots.jsonl").read_text().splitlines()) == 4
    r = subprocess.run(STATION + ["acquire", "--resume", str(ds), "--optimize", "d"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "keeps the plan saved" in r.stderr


def test_acquire_optimize_plans_from_the_pool(tmp_path, monkeypatch):
    """The acquisition's planning step with optimize: the saved plan carries the design record."""
    from station.acquire import plan_acquisition
    from station.commands.plan import camera_model_of
    from station.config import load_config

    cfg = load_config(SIM)
    from dataclasses import replace

    cfg = replace(cfg, plan=replace(cfg.plan, views=5))
    plan = plan_acquisition(cfg, camera_model_of(cfg), None, optimize="o1", pool_size=25)
    assert len(plan.views) == 5 and plan.design["criterion"] == "o1"
    d = json.loads(json.dumps(plan.to_dict()))
    assert np.allclose(Plan.from_dict(d).joint_array(), plan.joint_array())
