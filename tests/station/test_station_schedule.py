"""station schedule: systemd units checked by systemd-analyze verify, the cron line, show/remove."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest
from typer.testing import CliRunner

from station.cli import app
from station.errors import StationError
from station.schedule import cron_schedule, on_calendar, parse_at, parse_every
from station.stationdir import StationDir, init_station


def cli(*args: str):
    r = CliRunner().invoke(app, list(args))
    return r.exit_code, r.stdout, r.stderr


def _folder(tmp_path):
    return init_station(tmp_path / "my cell", "[sim]\nrobot = \"sim\"\n")  # a space: quoting matters


def test_every_and_at():
    assert on_calendar(parse_every("7d"), parse_at("02:00")) == "Sun *-*-* 02:00:00"
    assert on_calendar(parse_every("1d"), parse_at("3:30")) == "*-*-* 03:30:00"
    assert on_calendar(parse_every("12h"), parse_at("00:15")) == "*-*-* 00/12:15:00"
    assert on_calendar(parse_every("3d"), parse_at("01:00")) == "*-*-01/3 01:00:00"
    assert cron_schedule(parse_every("1w"), parse_at("02:00")) == "0 2 * * 0"
    assert cron_schedule(parse_every("2d"), parse_at("02:05")) == "5 2 */2 * *"
    for bad in ("7", "0d", "2w", "25h", "weekly"):
        with pytest.raises(StationError, match="--every"):
            parse_every(bad)
    with pytest.raises(StationError, match="--at"):
        parse_at("25:00")


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (.ci/run installs it)")
def test_systemd_units_pass_systemd_analyze_verify(tmp_path):
    sd = _folder(tmp_path)
    units = tmp_path / "units"
    code, out, err = cli("schedule", "install", "--station", str(sd.root), "--every", "7d", "--at", "02:00",
                         "--backend", "systemd", "--unit-dir", str(units), "--json")
    assert code == 0, err
    rec = json.loads(out)
    files = sorted(units.iterdir())
    assert [f.suffix for f in files] == [".service", ".timer"] and rec["backend"] == "systemd"
    service = next(f for f in files if f.suffix == ".service").read_text()
    assert "recalibrate --station" in service and "--yes --json" in service and f'"{sd.root}"' in service
    assert f"StandardOutput=append:{sd.root}/schedule.log" in service
    timer = next(f for f in files if f.suffix == ".timer").read_text()
    assert "OnCalendar=Sun *-*-* 02:00:00" in timer and "Persistent=true" in timer
    p = subprocess.run(["systemd-analyze", "verify", *map(str, files)], capture_output=True, text=True, timeout=120)
    problems = [ln for ln in (p.stderr + p.stdout).splitlines() if "station-recalibrate" in ln]
    assert p.returncode == 0 and not problems, p.stderr + p.stdout
    # show and remove find what was installed
    code, out, _ = cli("schedule", "show", "--station", str(sd.root), "--json")
    assert code == 0 and json.loads(out)["installed"] and json.loads(out)["every"] == "1w"
    code, out, _ = cli("schedule", "remove", "--station", str(sd.root))
    assert code == 0 and not list(units.iterdir()) and not (sd.root / "schedule.json").exists()


def test_cron_line_where_systemd_is_absent_and_dry_run(tmp_path):
    sd = _folder(tmp_path)
    code, out, err = cli("schedule", "install", "--station", str(sd.root), "--every", "1d", "--at", "03:30",
                         "--backend", "cron", "--dry-run", "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["dry_run"] and d["cron"].startswith("30 3 * * * ")
    assert f"recalibrate --station '{sd.root}' --yes --json >> '{sd.root}/schedule.log' 2>&1" in d["cron"]
    assert not (sd.root / "schedule.json").exists()  # a dry run changes nothing
    code, out, _ = cli("schedule", "install", "--station", str(sd.root), "--every", "7d", "--dry-run")
    assert code == 0 and "would" in out


def test_schedule_refuses_a_missing_folder(tmp_path):
    code, _out, err = cli("schedule", "install", "--station", str(tmp_path / "none"), "--every", "7d")
    assert code == 2 and "no such station folder" in err
    assert StationDir  # the folder API the command uses
