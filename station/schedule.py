"""Unattended runs: a systemd timer + service (or a cron line where systemd is absent) that run
``station recalibrate --station DIR --yes --json`` and append its one-line-per-run JSON outcome to
DIR/schedule.log. What was installed is recorded in DIR/schedule.json for ``show`` and ``remove``.

--every: ``Nh`` (every N hours, at minute MM of --at), ``1d`` (daily at --at), ``Nd`` (days
1, 1+N, ... of each month at --at: calendar timers restart every month), ``7d`` / ``1w`` (weekly,
Sundays at --at). Timers are Persistent: a run missed while the machine was off happens at boot.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from drivers.protocols import JsonObject
from station.errors import StationError
from station.stationdir import StationDir, atomic_write, read_json, write_json

SCHEDULE_JSON = "schedule.json"
LOG = "schedule.log"
CRON_TAG = "# station-schedule:"


@dataclass(frozen=True)
class Every:
    """How often: n units of "h" | "d" | "w" (7d is 1w)."""

    n: int
    unit: str

    @property
    def text(self) -> str:
        return f"{self.n}{self.unit}"


def parse_every(s: str) -> Every:
    m = re.fullmatch(r"\s*(\d+)\s*([hdw])\s*", s or "")
    if not m:
        raise StationError(f"--every {s!r}: expected Nh, Nd or 1w (e.g. 7d, 1d, 12h)")
    n, unit = int(m.group(1)), m.group(2)
    if unit == "d" and n == 7:
        n, unit = 1, "w"
    if n < 1 or (unit == "h" and n > 24) or (unit == "d" and n > 31) or (unit == "w" and n != 1):
        raise StationError(f"--every {s!r}: supported are 1h..24h, 1d..31d and 7d / 1w")
    return Every(n, unit)


def parse_at(s: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d{1,2}):(\d{2})\s*", s or "")
    if not m or int(m.group(1)) > 23 or int(m.group(2)) > 59:
        raise StationError(f"--at {s!r}: expected HH:MM (24 h), e.g. 02:00")
    return int(m.group(1)), int(m.group(2))


def on_calendar(every: Every, at: tuple[int, int]) -> str:
    h, mi = at
    if every.unit == "h":
        return f"*-*-* 00/{every.n}:{mi:02d}:00"
    if every.unit == "w":
        return f"Sun *-*-* {h:02d}:{mi:02d}:00"
    if every.n == 1:
        return f"*-*-* {h:02d}:{mi:02d}:00"
    return f"*-*-01/{every.n} {h:02d}:{mi:02d}:00"


def cron_schedule(every: Every, at: tuple[int, int]) -> str:
    h, mi = at
    if every.unit == "h":
        return f"{mi} */{every.n} * * *"
    if every.unit == "w":
        return f"{mi} {h} * * 0"
    return f"{mi} {h} {'*' if every.n == 1 else f'*/{every.n}'} * *"


def station_command() -> list[str]:
    """The absolute command that runs this installation's ``station``."""
    exe = Path(sys.executable).parent / "station"
    if exe.is_file() and os.access(exe, os.X_OK):
        return [str(exe)]
    found = shutil.which("station")
    if found:
        return [str(Path(found).resolve())]
    return [sys.executable, "-m", "station.cli"]


def unit_name(sd: StationDir) -> str:
    """station-recalibrate-<folder name>-<hash of its path>: one unit per folder, a valid unit name."""
    slug = re.sub(r"[^A-Za-z0-9_-]+", "-", sd.root.name).strip("-")[:40] or "station"
    h = hashlib.sha256(str(sd.root).encode()).hexdigest()[:8]
    return f"station-recalibrate-{slug}-{h}"


def _quote(arg: str) -> str:
    """An argument for a systemd Exec line (double quotes when it has spaces or specials)."""
    if re.fullmatch(r"[A-Za-z0-9_@%+=:,./-]+", arg):
        return arg
    return '"' + arg.replace("\\", "\\\\").replace('"', '\\"') + '"'


def recalibrate_args(sd: StationDir) -> list[str]:
    return station_command() + ["recalibrate", "--station", str(sd.root), "--yes", "--json"]


def service_text(sd: StationDir) -> str:
    cmd = " ".join(_quote(a) for a in recalibrate_args(sd))
    return (
        "[Unit]\n"
        f"Description=Calibration station: scheduled recalibration of {sd.root}\n"
        "Documentation=man:systemd.service(5)\n"
        "\n"
        "[Service]\n"
        "Type=oneshot\n"
        f"WorkingDirectory={sd.root}\n"  # a plain path: quotes would be part of it
        f"ExecStart={cmd}\n"
        f"StandardOutput=append:{sd.root / LOG}\n"
        "StandardError=journal\n"
        "# exit 3: the cell needs attention (drift not fixed, model rejected): shown as failed on purpose\n"
    )


def timer_text(sd: StationDir, every: Every, at: tuple[int, int], name: str) -> str:
    return (
        "[Unit]\n"
        f"Description=Calibration station: recalibrate {sd.root} every {every.text}\n"
        "\n"
        "[Timer]\n"
        f"OnCalendar={on_calendar(every, at)}\n"
        "Persistent=true\n"
        f"Unit={name}.service\n"
        "\n"
        "[Install]\n"
        "WantedBy=timers.target\n"
    )


def cron_line(sd: StationDir, every: Every, at: tuple[int, int]) -> str:
    import shlex

    cmd = " ".join(shlex.quote(a) for a in recalibrate_args(sd))
    return f"{cron_schedule(every, at)} {cmd} >> {shlex.quote(str(sd.root / LOG))} 2>&1 {CRON_TAG}{sd.root}"


def systemd_running() -> bool:
    return Path("/run/systemd/system").is_dir() and shutil.which("systemctl") is not None


def unit_dir(user: bool) -> Path:
    if user:
        base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
        return Path(base) / "systemd" / "user"
    return Path("/etc/systemd/system")


@dataclass(frozen=True)
class Plan:
    """What ``install`` writes and runs: backend "systemd" | "cron"; files {path: text};
    commands to run; the cron line (cron)."""

    backend: str
    name: str
    every: Every
    at: tuple[int, int]
    files: dict[str, str]
    commands: list[list[str]]
    cron: str = ""
    user: bool = False

    def to_dict(self) -> JsonObject:
        return {"backend": self.backend, "name": self.name, "every": self.every.text,
                "at": f"{self.at[0]:02d}:{self.at[1]:02d}", "files": [*sorted(self.files)],
                "commands": [[*c] for c in self.commands],
                "cron": self.cron, "user": self.user}


def plan_install(sd: StationDir, every: str, at: str, *, user: bool, backend: str = "auto",
                 units_in: Path | None = None) -> Plan:
    ev, hm = parse_every(every), parse_at(at)
    name = unit_name(sd)
    if backend == "auto":
        backend = "systemd" if (systemd_running() or units_in is not None) else "cron"
    if backend == "systemd":
        d = units_in or unit_dir(user)
        files = {str(d / f"{name}.service"): service_text(sd), str(d / f"{name}.timer"): timer_text(sd, ev, hm, name)}
        ctl = ["systemctl"] + (["--user"] if user else [])
        cmds = [] if units_in is not None else [ctl + ["daemon-reload"], ctl + ["enable", "--now", f"{name}.timer"]]
        return Plan("systemd", name, ev, hm, files, cmds, user=user)
    if backend == "cron":
        return Plan("cron", name, ev, hm, {}, [["crontab", "-"]], cron=cron_line(sd, ev, hm), user=user)
    raise StationError(f"--backend {backend!r}: choose auto, systemd or cron")


def _run(cmd: list[str], stdin: str | None = None) -> str:
    try:
        p = subprocess.run(cmd, input=stdin, capture_output=True, text=True, timeout=60)
    except FileNotFoundError as e:
        raise StationError(f"{cmd[0]} not found: {e}") from e
    if p.returncode != 0:
        raise StationError(f"`{' '.join(cmd)}` failed (exit {p.returncode}): {(p.stderr or p.stdout).strip()[:300]}")
    return p.stdout


def _crontab_without(tag: str) -> list[str]:
    p = subprocess.run(["crontab", "-l"], capture_output=True, text=True)
    lines = p.stdout.splitlines() if p.returncode == 0 else []
    return [ln for ln in lines if not ln.endswith(tag)]


def install(sd: StationDir, plan: Plan) -> JsonObject:
    """Write the units and enable the timer (or add the cron line); record it in schedule.json."""
    if plan.backend == "systemd":
        for path, text in plan.files.items():
            p = Path(path)
            try:
                p.parent.mkdir(parents=True, exist_ok=True)
                atomic_write(p, text)
            except OSError as e:
                raise StationError(f"{p}: cannot write the unit ({e}); as a normal user pass --user") from e
        for cmd in plan.commands:
            _run(cmd)
    else:
        if shutil.which("crontab") is None:
            raise StationError("neither systemd nor crontab is available here; add this line to your scheduler: "
                               + plan.cron)
        tag = f"{CRON_TAG}{sd.root}"
        lines = _crontab_without(tag) + [plan.cron]
        _run(["crontab", "-"], "\n".join(lines) + "\n")
    rec = plan.to_dict()
    write_json(sd.root / SCHEDULE_JSON, rec)
    sd.log_event({"event": "schedule", "action": "install", **rec})
    return rec


def show(sd: StationDir) -> JsonObject | None:
    """schedule.json's record (``Plan.to_dict``) with the timer's status and the last 5 outcomes
    of schedule.log; None when nothing is installed."""
    p = sd.root / SCHEDULE_JSON
    if not p.exists():
        return None
    rec = read_json(p, "schedule record")
    if rec.get("backend") == "systemd" and systemd_running():
        ctl = ["systemctl"] + (["--user"] if rec.get("user") else [])
        try:
            rec["status"] = _run(ctl + ["list-timers", "--all", f"{rec['name']}.timer"]).strip()
        except StationError as e:
            rec["status"] = str(e)
    log = sd.root / LOG
    if log.exists():
        rec["last_outcomes"] = [*log.read_text().strip().splitlines()[-5:]]
    return rec


def record_strings(rec: JsonObject, key: str) -> list[str]:
    """A list field of a schedule record (files, last_outcomes) as strings; [] when absent."""
    v = rec.get(key)
    return [str(x) for x in v] if isinstance(v, list) else []


def remove(sd: StationDir) -> JsonObject | None:
    rec = show(sd)
    if rec is None:
        return None
    if rec.get("backend") == "systemd":
        ctl = ["systemctl"] + (["--user"] if rec.get("user") else [])
        if rec.get("commands") and systemd_running():
            _run(ctl + ["disable", "--now", f"{rec['name']}.timer"])
        for f in record_strings(rec, "files"):
            Path(f).unlink(missing_ok=True)
        if rec.get("commands") and systemd_running():
            _run(ctl + ["daemon-reload"])
    elif shutil.which("crontab") is not None:
        _run(["crontab", "-"], "\n".join(_crontab_without(f"{CRON_TAG}{sd.root}")) + "\n")
    (sd.root / SCHEDULE_JSON).unlink(missing_ok=True)
    sd.log_event({"event": "schedule", "action": "remove", "name": rec.get("name")})
    return rec


__all__ = ["Every", "Plan", "cron_line", "install", "on_calendar", "parse_at", "parse_every", "plan_install",
           "record_strings", "remove", "service_text", "show", "timer_text", "unit_name"]
