"""The acceptance gates of a new model take their thresholds from [acceptance] (issue "Keeping a
cell calibrated"): each gate reports its value and threshold, and tightening a threshold past the
value makes exactly that gate fail. Two image datasets of the same simulated cell: a current
model from 14 shots, a new one from 12 others."""

from __future__ import annotations

from dataclasses import replace

import pytest

from station.calibadapter import calibrate_into, facts
from station.config import AcceptanceConfig
from station.history import load_model, model_record, publish_model
from station.lifecycle import evaluate_gates
from station.stationdir import init_station


@pytest.fixture(scope="module")
def two_fits(tmp_path_factory):
    from station.simdata import make_sim_dataset

    tmp = tmp_path_factory.mktemp("gates")
    fits = []
    for name, n in (("a", 14), ("b", 12)):
        make_sim_dataset(tmp / name, seed=0, n_shots=n)  # rendered images: PnP covariances, sigma^2 ~ 1
        fits.append(facts(*calibrate_into(tmp / name, tmp / f"{name}-cal")))
    sd = init_station(tmp / "cell", "[sim]\n")
    rec = model_record(fits[0], "m1", "runs/r1", "runs/r1/acquisition")
    publish_model(sd, "m1", rec, {"verdict": "accepted", "reason": "test"}, fits[0].dataset.urdf_text())
    return fits[1], load_model(sd, "m1")


def _gates(f, acc, current):
    return {g.name: g for g in evaluate_gates(f, acc, current, None)}


def test_default_thresholds_accept_and_report_value_and_threshold(two_fits):
    f, current = two_fits
    g = _gates(f, AcceptanceConfig(), current)
    assert list(g) == ["solver", "usable_shots", "residual_variance", "joint_noise", "step_change",
                      "parameter_change", "held_out"]
    assert all(x.passed for n, x in g.items() if n != "held_out"), [x.detail for x in g.values() if not x.passed]
    assert g["usable_shots"].value == len(f.identification_ids) and g["usable_shots"].threshold == 6
    assert g["residual_variance"].threshold == [0.2, 5.0] and 0.5 < g["residual_variance"].value < 2
    assert 5e-6 < g["joint_noise"].value < 2e-5 and g["joint_noise"].threshold == 2e-4  # truth: 10 urad
    ch = g["parameter_change"].value
    assert 0 < ch["translation_m"] < 1e-3 and 0 < ch["rotation_rad"] < 1e-3  # the same cell, refitted


def test_each_threshold_tightened_past_its_value_fails_its_gate(two_fits):
    f, current = two_fits
    base = AcceptanceConfig()
    ch = _gates(f, base, current)["parameter_change"].value
    s2 = f.sigma2
    cases = {
        "usable_shots": replace(base, min_shots=len(f.identification_ids) + 1),
        "residual_variance": replace(base, sigma2_band=(s2 * 1.5, s2 * 3.0)),
        "parameter_change": replace(base, max_change_m=0.5 * ch["translation_m"]),
        "joint_noise": replace(base, max_encoder_sigma_rad=0.5 * float(f.encoder_sigma_rad)),
    }
    for name, acc in cases.items():
        g = _gates(f, acc, current)
        failed = [n for n, x in g.items() if not x.passed and n != "held_out"]
        assert failed == [name], (name, failed)
    g = _gates(f, replace(base, max_change_rad=0.5 * ch["rotation_rad"]), current)
    assert not g["parameter_change"].passed and "largest change from model m1" in g["parameter_change"].detail


def test_gate_json_has_the_common_fields_first_then_its_own(two_fits):
    """verdict.json's gate objects: name, passed, value, threshold, detail, then the gate's extras
    in the order it gave them (step_change: split_after_shot, cause, unit; parameter_change: parts)."""
    f, current = two_fits
    g = _gates(f, AcceptanceConfig(), current)
    step = g["step_change"].to_json()
    assert list(step) == ["name", "passed", "value", "threshold", "detail", "split_after_shot", "cause", "unit"]
    assert step["unit"] == "p" and step["threshold"] == AcceptanceConfig().step_alpha
    parts = g["parameter_change"].to_json()["parts"]
    assert parts[0]["part"] == "board->base" and parts[-1]["part"] == "flange->camera"
    assert max(p["translation_m"] for p in parts) == g["parameter_change"].value["translation_m"]
