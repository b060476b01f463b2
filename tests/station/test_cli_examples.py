"""Every example command printed in every ``--help`` and in the README works when copied.

Each example is parsed by the real command line (options exist, values convert, required ones
are given) and its lines fit an 80-column terminal, so none wraps inside a quoted argument. Those
that are safe to run here are run, in a fast form: the simulated station with 8 views at time
scale 50, files under a temporary folder. Examples that need hardware (station.toml, ur://, oak://)
or start a standalone simulator (run by test_cli_hardware_path.py) are parsed only."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
import typer

from station import cli

ROOT = Path(__file__).resolve().parents[2]
WIDTH = 80


def _commands():
    """(path words, click command) of every command and group, depth first."""
    root = typer.main.get_command(cli.app)
    out = []

    def walk(words, cmd):
        out.append((words, cmd))
        for name, sub in sorted(getattr(cmd, "commands", {}).items()):
            walk(words + [name], sub)

    walk([], root)
    return out


def _help(words, capsys) -> str:
    assert cli.run(words + ["--help"]) == 0
    return capsys.readouterr().out


def _examples_in_help(text: str) -> list[str]:
    """The Examples: block's commands, continuation lines (ending in a backslash) joined."""
    m = re.search(r"\n( *)Examples?:\n((?:\1  .*\n)+)", text)
    assert m, f"no Examples: block in\n{text}"
    lines = m.group(2).splitlines()
    for ln in lines:
        assert len(ln) <= WIDTH, f"example line wider than {WIDTH} columns (wraps in a terminal): {ln!r}"
    joined, cur = [], ""
    for ln in lines:
        cur += " " + ln.strip()
        if cur.endswith("\\"):
            cur = cur[:-1]
            continue
        joined.append(cur.strip())
        cur = ""
    return joined


def _examples_in_readme() -> list[str]:
    text = (ROOT / "README.md").read_text()
    out = []
    for block in re.findall(r"```\n(.*?)```", text, flags=re.S):
        for ln in block.splitlines():
            ln = ln.strip()
            if ln.startswith(("station ", "make ")) or ln == "station":
                out.append(ln.removesuffix("&").strip())
    return out


def _argv(example: str) -> list[str]:
    argv = shlex.split(example, comments=True)
    if argv and argv[-1] == "&":
        argv = argv[:-1]
    return argv


def _parse(argv: list[str]) -> None:
    """The command line of argv parses (no run): click's own parsing and conversion."""
    assert argv[0] == "station", argv
    cmd = typer.main.get_command(cli.app)
    args = argv[1:]
    path = ["station"]
    while hasattr(cmd, "commands") and args and args[0] in cmd.commands:
        path.append(args[0])
        cmd = cmd.commands[args[0]]
        args = args[1:]
    if args and args[0] in ("--help", "--version"):
        return
    try:
        with cmd.make_context(" ".join(path), list(args), resilient_parsing=False):
            pass
    except Exception as e:  # click's usage errors: the example does not parse
        if type(e).__name__ == "Exit":
            return
        msg = e.format_message() if hasattr(e, "format_message") else str(e)
        raise AssertionError(f"{' '.join(argv)}: {msg}") from e


def test_every_example_parses_fits_and_the_safe_ones_run(tmp_path, capsys, monkeypatch):  # noqa: C901 -- one branch per example kind (skipped, safe, parse-only); split pending (issue 10)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    examples: list[tuple[str, str]] = []
    for words, _cmd in _commands():
        for ex in _examples_in_help(_help(words, capsys)):
            examples.append((f"station {' '.join(words)} --help".replace("  ", " "), ex))
    for ex in _examples_in_readme():
        examples.append(("README.md", ex))
    assert len(examples) > 40

    makefile = (ROOT / "Makefile").read_text()
    demo = tmp_path / "demo"
    ds = demo / "dataset"

    def fast(argv: list[str]) -> list[str] | None:
        """The runnable, fast form of an example, or None to parse it only."""
        sub = [a.replace("/tmp/", f"{tmp_path}/") for a in argv]
        sub = [str(ds) if a in ("DATASET", "runs/2026-12-14") else a for a in sub]
        sub = [str(demo / "verification") if a == "VERIFY_DATASET" else a for a in sub]  # the demo's independent views
        words = sub[1:3]
        if sub[1:] in (["--version"], ["version"]) or sub[-1] == "--help":
            return sub
        if words[:1] == ["demo"] and len(sub) == 2:
            return sub + ["--dir", str(demo), "--views", "8", "--time-scale", "50"]
        if words[:1] == ["acquire"] and "--sim" in sub and "--robot" not in sub:
            return sub + ["--views", "8", "--time-scale", "50"]
        if words[:1] == ["calibrate"] and sub[2] in (str(ds), f"{tmp_path}/ds"):
            return sub + ["--no-compare"]  # the example's own options; only the comparison skipped
        if words[:1] == ["report"] and sub[2] == str(ds):
            return sub  # the demo's dataset: its calibration/ rebuilt, or made
        if words[:1] in (["robot"], ["camera"]) and any("fixtures/stations/sim.toml" in a or a.startswith("sim://") for a in sub):
            return [f"{tmp_path}/{a}" if a.endswith(".png") else a for a in sub]
        return None

    ran, parsed, done = [], [], set()
    # The demo first: its dataset serves the calibrate examples.
    order = sorted(examples, key=lambda e: (0 if e[1] == "station demo" else 1 if "acquire --sim" in e[1] else 2))
    for where, ex in order:
        argv = _argv(ex)
        ex = shlex.join(argv)  # without its comment
        if argv[0] == "make":
            assert re.search(rf"^{re.escape(argv[1])}:", makefile, flags=re.M), f"{where}: {ex}: no such make target"
            continue
        _parse(argv)
        run = fast(argv)
        if run is None:
            parsed.append(ex)
            continue
        if run[1] == "calibrate" and not Path(run[2]).is_dir():
            pytest.fail(f"{where}: {ex}: its dataset was not made by an earlier example")
        if tuple(run) in done:  # the same command in the README and a --help
            ran.append(ex)
            continue
        done.add(tuple(run))
        rc = cli.run(run[1:])
        _out, err = capsys.readouterr()
        # A --sim-fault example rehearses a fault: it ends with the fault's exit code (4: the
        # arm's stop confirmed) and one error line, and leaves a dataset that can be resumed.
        want = 4 if "--sim-fault" in run else 0
        assert rc == want, f"{where}: {ex!r} (run as {' '.join(run)}) exit {rc}, expected {want}: {err[-1500:]}"
        if want:
            assert "resume with: station acquire --resume" in err
        assert "Traceback" not in err
        ran.append(ex)
    assert {"station demo", "station acquire --sim --out /tmp/ds", "station calibrate /tmp/ds"} <= set(ran)
    assert any("--sim-fault pstop@4" in e for e in ran)
    assert any(e.startswith("station calibrate DATASET -p weighted") for e in ran)
    assert "station report runs/2026-12-14" in ran
    assert any("robot move --config fixtures/stations/sim.toml" in e for e in ran)
    assert len(ran) >= 15, ran
