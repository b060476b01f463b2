"""report.html and `station report`: an offline page whose numbers are calibration.json's, opened
in a real browser (headless Chromium) that must see no network request and no console error."""

from __future__ import annotations

import base64
import html.parser
import json
import os
import re
import shutil
import stat
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from station import cli
from station.simdata import make_sim_dataset

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(autouse=True)
def _state(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """A 16-view rendered dataset calibrated by the CLI with every default output."""
    root = tmp_path_factory.mktemp("html")
    make_sim_dataset(root / "ds", robot="ur5e", seed=3, n_shots=16)
    old = os.umask(0o027)
    try:
        assert cli.run(["calibrate", str(root / "ds"), "--no-compare"]) == 0
    finally:
        os.umask(old)
    return root / "ds", root / "ds" / "calibration"


class _Page(html.parser.HTMLParser):
    """Every tag with its attributes, and the rows of each table (cells' text) by enclosing id."""

    def __init__(self) -> None:
        super().__init__()
        self.tags: list[tuple[str, dict[str, str]]] = []
        self.rows: dict[str, list[list[str]]] = {}
        self._ids: list[str | None] = []  # one per open div: its id or None
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        a = {k: v or "" for k, v in attrs}
        self.tags.append((tag, a))
        if tag == "div":
            self._ids.append(a.get("id"))
        if tag == "tr":
            self._row = []
        if tag in ("td", "th") and self._row is not None:
            self._cell = []

    def handle_endtag(self, tag):
        if tag == "div" and self._ids:
            self._ids.pop()
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        if tag == "tr" and self._row is not None:
            where = next((i for i in reversed(self._ids) if i), "")
            self.rows.setdefault(where, []).append(self._row)
            self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)


def _parse(path: Path) -> _Page:
    p = _Page()
    p.feed(path.read_text())
    return p


def test_the_page_is_self_contained_and_its_verdict_is_calibration_json(calibrated):
    _, out = calibrated
    page = (out / "report.html").read_text()
    cj = json.loads((out / "calibration.json").read_text())
    parsed = _parse(out / "report.html")
    imgs = [a["src"] for t, a in parsed.tags if t == "img"]
    assert len(imgs) >= 4  # residuals, parameters, cameras, heat map
    for src in imgs:
        assert src.startswith("data:image/png;base64,"), src[:60]
        assert base64.b64decode(src.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    for t, a in parsed.tags:
        assert t not in ("script", "link", "iframe", "object", "embed"), t
        for k in ("src", "href", "action", "srcset"):
            assert not re.match(r"\s*(https?:)?//", a.get(k, "")), (t, k, a.get(k))
    assert not re.search(r"url\(|@import|https?://", page.split("<main>")[0])  # the CSS loads nothing
    ver = next(m for m in cj["methods"] if m["name"] == cj["exported_method"])["verification"]
    within = cj["acceptance"]["held_out_within_tolerance"]
    thr = cj["acceptance"]["thresholds"]
    verdict = page.split('id="verdict">', 1)[1].split("</div>", 1)[0]
    assert ("In tolerance" if within else "Out of tolerance") in verdict
    assert f"{ver['position_m'] * 1e3:.3f} mm" in verdict and f"{ver['rotation_rad'] * 1e3:.3f} mrad" in verdict
    assert f"{thr['max_position_error_m'] * 1e3:g} mm" in verdict
    assert (ver["position_m"] <= thr["max_position_error_m"] and ver["rotation_rad"] <= thr["max_rotation_error_rad"]) == within
    for words in ("Shah HEW", "Fitness", "T_base_board", "[board.pose]", "Per-shot residuals", "Parameter deltas",
                  "Where the camera was", "Corner reprojection error", "Model choice"):
        assert words in page, words
    assert "high correlation" in page or "None: enough shots" in page


def test_per_shot_residuals_are_in_calibration_json_and_the_report_shows_them(calibrated):
    _, out = calibrated
    cj = json.loads((out / "calibration.json").read_text())
    res = cj["residuals"]["exported"]
    assert {r["id"] for r in res["identification"]} == set(cj["shots"]["identification_ids"])
    assert {r["id"] for r in res["verification"]} == set(cj["shots"]["verification_ids"])
    # the per-shot errors average to the table's means (same model, same shots)
    chosen = next(m for m in cj["methods"] if m["name"] == cj["exported_method"])
    for split in ("identification", "verification"):
        assert np.mean([r["position_m"] for r in res[split]]) == pytest.approx(chosen[split]["position_m"], rel=1e-9)
        assert np.mean([r["rotation_rad"] for r in res[split]]) == pytest.approx(chosen[split]["rotation_rad"], rel=1e-9)
        rms = np.array([r["reprojection_px"] for r in res[split]])
        assert np.all(rms > 0) and np.all(rms < 1.0)
    shah = cj["residuals"]["shah_hew"]["verification"]
    assert np.mean([r["position_m"] for r in shah]) > 5 * np.mean([r["position_m"] for r in res["verification"]])
    rows = _parse(out / "report.html").rows["shot-table"][1:]
    by_id = {r["id"]: (split, r) for split in ("identification", "verification") for r in res[split]}
    assert len(rows) == len(by_id)
    for row in rows:
        split, r = by_id[int(row[0])]
        assert row[1] == split
        assert float(row[2]) == pytest.approx(r["position_m"] * 1e6, abs=0.006)
        assert float(row[3]) == pytest.approx(r["rotation_rad"] * 1e6, abs=0.06)
        assert float(row[4]) == pytest.approx(r["reprojection_px"], abs=0.0006)


def test_outputs_follow_the_umask(calibrated):
    _, out = calibrated
    for f in out.iterdir():
        mode = stat.S_IMODE(f.stat().st_mode)
        assert mode == (0o750 if f.suffix == ".sh" else 0o640), (f.name, oct(mode))


def test_report_md_states_the_board_pose_as_the_config_does(calibrated):
    from calib.export import T_to_urdf_origin
    from calib.se3 import inv

    _, out = calibrated
    md = (out / "report.md").read_text()
    cj = json.loads((out / "calibration.json").read_text())
    xyz, _ = T_to_urdf_origin(inv(np.array(cj["T_board_base"]["T"])))
    line = next(ln for ln in md.splitlines() if "T_base_board ([board.pose])" in ln)
    assert f"{xyz[0] * 1e3:.4f}" in line
    assert "inverse" in md and ("In tolerance" in md or "Out of tolerance" in md)


def test_station_report_rebuilds_the_same_reports_without_identifying(calibrated, tmp_path, monkeypatch, capsys):
    import station.calibrate as pipeline

    ds, out = calibrated
    before = {f.name: f.read_bytes() for f in out.iterdir()}

    def no_identify(*a, **k):
        raise AssertionError("station report identified again")

    monkeypatch.setattr(pipeline, "calibrate_dataset", no_identify)
    assert cli.run(["report", str(out), "--out", str(tmp_path / "again")]) == 0
    for name in ("report.html", "report.md", "errors.png"):
        assert (tmp_path / "again" / name).read_bytes() == before[name], name
    assert not (tmp_path / "again" / "calibration.json").exists()  # the reports alone
    assert cli.run(["report", str(ds), "--report", "html"]) == 0  # a dataset folder: its calibration/
    assert {f.name: f.read_bytes() for f in out.iterdir()} == before
    assert "wrote" in capsys.readouterr().out


def test_station_report_calibrates_a_dataset_that_has_none(tmp_path, capsys):
    make_sim_dataset(tmp_path / "ds", seed=1, n_shots=12, images=False)  # measured poses: no corners
    assert cli.run(["report", str(tmp_path / "ds")]) == 0
    out = tmp_path / "ds" / "calibration"
    assert "no calibration in" in capsys.readouterr().out
    for name in ("calibration.json", "corrected.urdf", "report.md", "report.html"):
        assert (out / name).is_file(), name
    page = (out / "report.html").read_text()
    assert "Corner reprojection error" not in page  # no image, no heat map
    cj = json.loads((out / "calibration.json").read_text())
    assert all(r["reprojection_px"] is None for r in cj["residuals"]["exported"]["verification"])


@pytest.mark.parametrize("argv_of, words", [
    (lambda t, ds: ["report", str(t / "nope")], "no such folder"),
    (lambda t, ds: ["report", str(t / "afile")], "not a folder"),
    (lambda t, ds: ["report", str(t)], "neither an output folder"),
    (lambda t, ds: ["report", str(ds), "--report", "pdf"], "--report must be one of"),
    (lambda t, ds: ["report", str(ds), "--dataset", str(t)], "not a dataset folder"),
])
def test_station_report_misuse_is_one_line(tmp_path, capsys, argv_of, words):
    (tmp_path / "afile").write_text("x\n")
    ds = tmp_path / "ds"
    ds.mkdir()
    (ds / "calibration.json").write_text("{}")
    assert cli.run(argv_of(tmp_path, ds)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_station_report_refuses_a_changed_dataset_and_an_old_output(calibrated, tmp_path, capsys):
    ds, _out = calibrated
    copy = tmp_path / "ds"
    shutil.copytree(ds, copy)
    img = next((copy / "images").iterdir())
    img.write_bytes(img.read_bytes() + b"\0")
    assert cli.run(["report", str(copy / "calibration"), "--dataset", str(copy), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "changed since" in err and len(err.strip().splitlines()) == 1
    old = json.loads((copy / "calibration" / "calibration.json").read_text())
    del old["residuals"]
    (copy / "calibration" / "calibration.json").write_text(json.dumps(old))
    assert cli.run(["report", str(copy / "calibration")]) == 2
    assert "older station" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_report_md_alone_builds_no_html(calibrated, tmp_path):
    ds, _ = calibrated
    assert cli.run(["calibrate", str(ds), "--out", str(tmp_path / "md"), "--report", "md", "--no-compare"]) == 0
    assert not (tmp_path / "md" / "report.html").exists() and (tmp_path / "md" / "report.md").is_file()
    assert cli.run(["report", str(tmp_path / "md"), "--report", "html"]) == 0
    assert (tmp_path / "md" / "report.html").is_file()


# --------------------------------------------------------------------------------------------------
# A real browser, through the DevTools protocol on a pipe


class Browser:
    """Headless Chromium driven over --remote-debugging-pipe (fd 3 in, fd 4 out, NUL-framed JSON),
    every host resolving to nothing and background networking off."""

    def __init__(self, profile: Path) -> None:
        r_in, self._w = os.pipe()   # we write commands -> chromium's fd 3
        self._r, w_out = os.pipe()  # chromium writes answers on fd 4 -> we read
        args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                '--host-resolver-rules=MAP * ~NOTFOUND', "--no-first-run", "--disable-extensions",
                "--hide-scrollbars", f"--user-data-dir={profile}", "--remote-debugging-pipe", "about:blank"]

        def fds() -> None:
            os.dup2(r_in, 3)
            os.dup2(w_out, 4)

        self.proc = subprocess.Popen(args, preexec_fn=fds, pass_fds=(3, 4), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        os.close(r_in)
        os.close(w_out)
        self._buf = b""
        self._id = 0
        self.events: list[dict] = []

    def _read(self) -> dict:
        while b"\0" not in self._buf:
            chunk = os.read(self._r, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buf += chunk
        msg, self._buf = self._buf.split(b"\0", 1)
        return json.loads(msg)

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        while True:
            m = self._read()
            if m.get("id") == self._id:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)

    def wait_for(self, method: str, session: str, timeout_s: float = 30.0) -> None:
        import select
        import time

        end = time.monotonic() + timeout_s
        while not any(e.get("method") == method and e.get("sessionId") == session for e in self.events):
            if b"\0" not in self._buf:
                ready, _, _ = select.select([self._r], [], [], max(0.0, end - time.monotonic()))
                if not ready:
                    raise TimeoutError(f"no {method} within {timeout_s} s")
            self.events.append(self._read())

    def open(self, url: str, width: int = 1280, height: int = 2000) -> tuple[bytes, list[dict]]:
        """Load url in a new tab; (screenshot PNG, the tab's events)."""
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        s = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Network", "Runtime", "Log"):
            self.send(f"{domain}.enable", session=s)
        self.send("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False}, session=s)
        start = len(self.events)
        self.send("Page.navigate", {"url": url}, session=s)
        self.wait_for("Page.loadEventFired", s)
        png = base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"}, session=s)["data"])
        events = [e for e in self.events[start:] if e.get("sessionId") == s]
        self.send("Target.closeTarget", {"targetId": target})
        return png, events

    def close(self) -> None:
        try:
            self.send("Browser.close")
        except (RuntimeError, OSError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self._w)
        os.close(self._r)


def _network(events: list[dict]) -> list[str]:
    """URLs the page asked for beyond its own file and data: URIs."""
    urls = [e["params"]["request"]["url"] for e in events if e.get("method") == "Network.requestWillBeSent"]
    return [u for u in urls if not u.startswith(("file:", "data:"))]


def _console_errors(events: list[dict]) -> list[str]:
    out = []
    for e in events:
        m, p = e.get("method"), e.get("params", {})
        if m == "Runtime.exceptionThrown":
            out.append(str(p.get("exceptionDetails", {}).get("text")))
        elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
            out.append(str(p.get("args")))
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
            out.append(str(p["entry"].get("text")))
        elif m == "Network.loadingFailed":
            out.append(f"failed to load: {p.get('errorText')}")
    return out


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs Debian's chromium)")
def test_chromium_shows_the_page_offline_without_console_errors(calibrated, tmp_path):
    from PIL import Image

    _, out = calibrated
    bad = tmp_path / "bad.html"  # the control: a page that does reach out, which the test must see
    bad.write_text('<!DOCTYPE html><html><body><img src="http://example.invalid/x.png">'
                   "<script>console.error('boom')</script></body></html>")
    browser = Browser(Path(tempfile.mkdtemp(prefix="chromium-", dir=tmp_path)))
    try:
        png, events = browser.open((out / "report.html").resolve().as_uri())
        _, bad_events = browser.open(bad.resolve().as_uri())
    finally:
        browser.close()
    shot = tmp_path / "report.png"
    shot.write_bytes(png)
    keep = os.environ.get("STATION_SCREENSHOT")  # where to keep it for a look (optional)
    if keep:
        shutil.copy(shot, keep)
    im = np.asarray(Image.open(shot).convert("L"), dtype=np.float64)
    assert im.shape == (2000, 1280)
    assert im.std() > 20  # not blank: text, tables and figures
    assert (im < 100).mean() > 0.01 and (im > 200).mean() > 0.3  # dark ink on a light page
    assert _network(events) == [], _network(events)
    assert _console_errors(events) == [], _console_errors(events)
    assert _network(bad_events) == ["http://example.invalid/x.png"]
    assert any("boom" in e for e in _console_errors(bad_events))
