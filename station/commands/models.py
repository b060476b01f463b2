"""``station models``: the model history of a station folder; roll back."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

from station.exitcodes import EXIT_CODES_HELP

if TYPE_CHECKING:  # imported where used: the CLI starts fast
    import numpy as np
    from numpy.typing import NDArray

    from drivers.protocols import JsonObject, JsonValue
    from station.history import StoredModel
    from station.stationdir import StationDir

HELP = f"""The models of a station folder, accepted and rejected, each with its data and verdict.

\b
Examples:
  station models list --station cells/ur5e-1
  station models list --station cells/ur5e-1 --json
  station models show 20261214-020000 --station cells/ur5e-1
  station models diff 20261207-020000 20261214-020000 --station cells/ur5e-1
  station models use 20261207-020000 --station cells/ur5e-1       # roll back

{EXIT_CODES_HELP}
"""

models_app = typer.Typer(name="models", help=HELP, no_args_is_help=True, add_completion=False)

StationOpt = typer.Option(..., "--station", "-s", help="Station folder (station init).")
JsonOpt = typer.Option(False, "--json", help="Print one JSON object on stdout, nothing else.")


def _open(station: Path, as_json: bool) -> StationDir:
    from station.lifecycle_cli import outcome_handling
    from station.stationdir import StationDir

    with outcome_handling(as_json):
        sd = StationDir.open(station)
    return sd


def _milli(v: JsonValue) -> str:
    """A stored value in m or rad as mm or mrad with 4 decimals; "—" when it is not a number."""
    return f"{v * 1e3:.4f}" if isinstance(v, (int, float)) else "—"


@models_app.command("list", help=f"""Every model: id, verdict (accepted / rejected), reason, creation time,
whether it is current, held-out errors. A corrupted model folder is listed with its error.

\b
Examples:
  station models list --station cells/ur5e-1
  station models list --station cells/ur5e-1 --json

{EXIT_CODES_HELP}
""")
def list_cmd(station: Path = StationOpt, as_json: bool = JsonOpt) -> None:
    from station.history import list_models
    from station.lifecycle_cli import emit_json, outcome_handling

    sd = _open(station, as_json)
    with outcome_handling(as_json, sd):
        cur = sd.current_id()
        rows: list[JsonObject] = []
        for mid, m, err in list_models(sd):
            if m is None:
                rows.append({"id": mid, "verdict": "corrupt", "reason": err, "created": None, "current": mid == cur,
                             "held_out_position_m": None, "held_out_rotation_rad": None})
            else:
                rows.append(m.summary(cur))
    if as_json:
        emit_json({"station": str(sd.root), "current": cur, "models": rows})
        return
    if not rows:
        typer.echo(f"no models yet in {sd.models_dir}; make one with: station recalibrate --station {station}")
        return
    from rich.console import Console
    from rich.table import Table

    t = Table(title=f"models of {sd.root}", title_justify="left")
    for c in ("", "id", "verdict", "created", "held-out mm", "held-out mrad"):
        t.add_column(c, no_wrap=True)
    t.add_column("reason", overflow="ellipsis", no_wrap=True, max_width=70)
    for r in rows:
        t.add_row("*" if r["current"] else "", str(r["id"]), str(r["verdict"]), str(r.get("created") or "—")[:19],
                  _milli(r.get("held_out_position_m")), _milli(r.get("held_out_rotation_rad")),
                  str(r.get("reason") or ""))
    console = Console()
    console = console if console.is_terminal else Console(width=160)
    console.print(t)
    if cur is None:
        console.print("current: none")
    elif any(r["current"] for r in rows):
        console.print(f"current: {cur} (* above)")
    else:  # a hand-edited or damaged pointer: say so, and how to mend it
        console.print(f"current: {cur}, which is not a model of this folder; set one with "
                      f"`station models use ID --station {station}`")


@models_app.command("show", help=f"""One model: its record (model.json) and verdict (verdict.json).

\b
Examples:
  station models show 20261214-020000 --station cells/ur5e-1
  station models show 20261214-020000 --station cells/ur5e-1 --json

{EXIT_CODES_HELP}
""")
def show_cmd(model_id: str = typer.Argument(..., help="Model id (see station models list)."),
             station: Path = StationOpt, as_json: bool = JsonOpt) -> None:
    from station.history import load_model
    from station.lifecycle_cli import emit_json, outcome_handling

    sd = _open(station, as_json)
    with outcome_handling(as_json, sd):
        m = load_model(sd, model_id)
        cur = sd.current_id()
    obj = {"summary": m.summary(cur), "model": m.data, "verdict": m.verdict, "folder": str(m.folder)}
    if as_json:
        emit_json(obj)
        return
    s = m.summary(cur)
    typer.echo(f"model {m.id}{' (current)' if s['current'] else ''}: {s['verdict']} — {s['reason']}")
    typer.echo(f"  created {s['created']}, {m.data.get('method')}, run {s['run']}, folder {m.folder}")
    ho = m.held_out()
    if ho.get("position_m") is not None:
        typer.echo(f"  held-out error: {_milli(ho.get('position_m'))} mm, {_milli(ho.get('rotation_rad'))} mrad on "
                   f"{ho.get('n')} shots")
    gates = m.verdict.get("gates")
    for g in gates if isinstance(gates, list) else []:
        if isinstance(g, dict):
            typer.echo(f"  [{'pass' if g.get('passed') else 'FAIL'}] {g.get('name')}: {g.get('detail')}")


@models_app.command("diff", help=f"""Parameter changes from model A to model B with their uncertainties
(changes beyond 3 sigma flagged), the change of each part (board->base, each joint, flange->camera)
and the camera pose change at the latest check's views.

\b
Examples:
  station models diff 20261207-020000 20261214-020000 --station cells/ur5e-1
  station models diff A B --station cells/ur5e-1 --json

{EXIT_CODES_HELP}
""")
def diff_cmd(a: str = typer.Argument(..., help="Model id A (from)."), b: str = typer.Argument(..., help="Model id B (to)."),
             station: Path = StationOpt, as_json: bool = JsonOpt) -> None:
    from station.history import diff_models, load_model
    from station.lifecycle_cli import emit_json, outcome_handling

    sd = _open(station, as_json)
    with outcome_handling(as_json, sd):
        ma, mb = load_model(sd, a), load_model(sd, b)
        q, where = _check_views(sd, mb)
        d = diff_models(ma, mb, q)
        d["views_from"] = where
    if as_json:
        emit_json(d)
        return
    typer.echo(f"model {a} -> {b}")
    for r in d["parameters"]:
        scale, unit = (1e3, "mrad") if r["unit"] == "rad" else (1e3, "mm")
        flag = "  <-- beyond 3 sigma" if r["flag"] else ""
        typer.echo(f"  {r['name']:<28} {r['change'] * scale:+.4f} {unit} ± {r['std'] * scale:.4f}{flag}")
    for p in d["parts"]:
        typer.echo(f"  part {p['part']:<28} {p['translation_m'] * 1e3:.4f} mm, {p['rotation_rad'] * 1e3:.4f} mrad")
    c = d.get("camera_pose_change")
    if c:
        typer.echo(f"  camera pose change at {c['views']} views ({where}): mean {c['mean_position_m'] * 1e3:.4f} mm "
                   f"(max {c['max_position_m'] * 1e3:.4f}), {c['mean_rotation_rad'] * 1e3:.4f} mrad "
                   f"(max {c['max_rotation_rad'] * 1e3:.4f})")


def _check_views(sd: StationDir, model: StoredModel) -> tuple[NDArray[np.float64] | None, str]:
    """Joint readings of the latest check's shots (else of model's own dataset), and where from."""
    import numpy as np

    from station.dataset import load_dataset
    from station.errors import StationError

    for r in reversed(sd.runs()):
        ds_dir = r.path / "check"
        if (ds_dir / "shots.jsonl").is_file():
            try:
                ds = load_dataset(ds_dir, check_images=False)
            except StationError:
                continue
            if ds.shots:
                return np.stack([s.q for s in ds.shots]), f"check {r.id}"
    rel = model.dataset_field("folder")
    if rel:
        try:
            ds = load_dataset(sd.root / str(rel), check_images=False)
            return np.stack([s.q for s in ds.shots]), f"dataset of {model.id}"
        except StationError:
            pass
    return None, "none"


@models_app.command("use", help=f"""Make model ID current (roll back or forward), atomically; the switch is
logged in DIR/history.jsonl. A rejected model needs --force.

\b
Examples:
  station models use 20261207-020000 --station cells/ur5e-1
  station models use 20261214-020000 --station cells/ur5e-1 --json

{EXIT_CODES_HELP}
""")
def use_cmd(model_id: str = typer.Argument(..., help="Model id (see station models list)."),
            station: Path = StationOpt, force: bool = typer.Option(False, "--force", help="Also a rejected model."),
            as_json: bool = JsonOpt) -> None:
    from station.errors import StationError
    from station.history import load_model
    from station.lifecycle_cli import emit_json, outcome_handling

    sd = _open(station, as_json)
    with outcome_handling(as_json, sd):
        with sd.lock("station models use"):
            m = load_model(sd, model_id)
            m.kinematics()  # a model that cannot predict is not made current
            if not m.accepted and not force:
                raise StationError(f"model {model_id} was rejected ({m.verdict.get('reason')}); pass --force to use it anyway")
            prev = sd.current_id()
            sd.set_current(model_id, "station models use" + (" --force" if force else ""), previous=prev)
    if as_json:
        emit_json({"verdict": "current", "current": model_id, "previous": prev})
    else:
        typer.echo(f"current: {model_id} (was {prev or 'none'})")


def register(app: typer.Typer) -> None:
    app.add_typer(models_app, name="models", short_help="Model history: list, show, diff, use (roll back).")
