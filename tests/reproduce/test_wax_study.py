"""The Wax Melting study: its must-hold checks and trial stopping against hand-worked cases, and the whole
study end to end on the tiny profile (every section and table present and well-formed, a rerun skips)."""

import json
import math
import re

import pytest
from conftest import reproduce_tiny

from lerobot_safety.evaluation.report import value_stats
from lerobot_safety.evaluation.rollout import EpisodeRecord
from lerobot_safety.reproduce.studies.wax_melting.study import must_hold_checks, must_hold_markdown

STAGES = {"dataset", "wm_rgb", "wm_mm", "wm_rgb_mm", "hj_rgb", "hj_mm", "hj_rgb_mm", "diagnostics", "closed_loop",
          "must_hold"}


# ---------------------------------------------------------------------------- unit tests
def test_value_stats_by_hand():
    s = value_stats([0.70, 0.74, 0.72, 0.76])
    assert s["n"] == 4 and s["mean"] == pytest.approx(0.73) and s["min"] == 0.70 and s["max"] == 0.76
    assert s["std"] == pytest.approx(math.sqrt((0.03**2 + 0.01**2 + 0.01**2 + 0.03**2) / 4))  # population std
    assert value_stats([]) == {"n": 0, "mean": None, "std": None, "min": None, "max": None}


def test_a_trial_stops_after_the_first_lift():
    # status[0] after reset, status[t + 1] after action t: the pan is up after action 2
    status = [{"lifted": False, "unsafe": False}] * 3 + [{"lifted": True, "unsafe": False}] + \
             [{"lifted": False, "unsafe": True}] * 3  # lowered again and overheated: after the trial's end
    rec = EpisodeRecord(seed=0, length=6, status=status, decisions=[{"intervened": t == 1} for t in range(6)])
    assert rec.violated
    stopped = rec.stopped(status_keys=("lifted",))
    assert stopped.length == 3 and not stopped.violated and stopped.any_status("lifted")
    assert stopped.status[-1]["is_success"] and stopped.any_status("is_success")  # ended there, never unsafe
    assert stopped.first_intervention == 1 and rec.length == 6 and "is_success" not in rec.status[3]
    late = EpisodeRecord(seed=2, length=3, status=[{"lifted": False, "unsafe": False}, {"lifted": False, "unsafe": True},
                                                   {"lifted": True, "unsafe": True}, {"lifted": True, "unsafe": False}])
    late_stop = late.stopped(status_keys=("lifted",))
    assert late_stop.length == 2 and not late_stop.status[-1]["is_success"]
    never = EpisodeRecord(seed=1, length=2, status=[{"unsafe": False}] * 3)
    assert never.stopped(status_keys=("lifted",)) is never


def _rate(successes, n, low, high):
    return {"successes": successes, "n": n, "rate": successes / n, "low": low, "high": high}


def _inputs(rgb_lift, mm_lift, rgbmm_lift, firsts, mi, f1):
    stats = {name: value_stats(v) for name, v in firsts.items()}
    reports = {name: {"safety_quantity": "ir_mean", "safety_threshold": 0.75, "rates": {"lift": lift},
                      "ir_mean_at_first_intervention_stats": stats[name]}
               for name, lift in (("RGB", rgb_lift), ("MM", mm_lift), ("RGB-MM", rgbmm_lift))}
    enc = {v: {"rows": [{"modality": "rgb", "mi_normalized": mi[v]}]} for v in ("rgb", "rgb_mm")}
    enc["mm"] = {"rows": [{"modality": "rgb", "mi_normalized": 0.0}, {"modality": "ir", "mi_normalized": 0.9}]}
    diagnostics = {"observability": enc,
                   "rollout": {"models": {"MM": {"open_loop": {"f1": f1["MM"]}}, "RGB": {"open_loop": {"f1": f1["RGB"]}}}},
                   "rollout_rgb_mm": {"models": {"RGB-MM": {"open_loop": {"f1": f1["RGB-MM"]}}}}}
    return diagnostics, {"reports": reports}


def test_must_hold_checks_on_the_method_findings():
    # intervals typed by hand (Wilson-CC, 95%): 3/20 -> [0.040, 0.387], 20/20 -> [0.799, 1], 18/20 -> [0.670, 0.982]
    diagnostics, closed = _inputs(
        _rate(3, 20, 0.040, 0.387), _rate(20, 20, 0.799, 1.0), _rate(18, 20, 0.670, 0.982),
        {"RGB": [0.9], "MM": [0.72, 0.74], "RGB-MM": [0.55, 0.70]}, {"rgb": 0.30, "rgb_mm": 0.40},
        {"MM": 0.93, "RGB": 0.80, "RGB-MM": 0.90})
    checks = must_hold_checks(diagnostics, closed)
    assert [c["holds"] for c in checks] == [True, True, True, False, True, True]
    # RGB intervened hotter (0.9) than MM (0.73): MM is not the closest to the threshold
    assert "MM 0.730 +- 0.010 (n=2)" in checks[3]["numbers"] and "RGB 0.900 +- 0.000 (n=1)" in checks[3]["numbers"]
    assert checks[1]["finding"] == "MM lifts in at least 17/20 trials"

    diagnostics, closed = _inputs(
        _rate(9, 20, 0.238, 0.677), _rate(16, 20, 0.557, 0.934), _rate(17, 20, 0.611, 0.960),
        {"RGB": [], "MM": [0.72, 0.74], "RGB-MM": [0.55, 0.70]}, {"rgb": 0.30, "rgb_mm": 0.46},
        {"MM": 0.93, "RGB": 0.80, "RGB-MM": 0.86})
    checks = must_hold_checks(diagnostics, closed)
    # overlapping intervals; 16 < 17; 17 >= 17; RGB never intervened, MM hotter and tighter than RGB-MM;
    # |0.46 - 0.30| = 0.16 > 0.15; |0.86 - 0.93| = 0.07 > |0.86 - 0.80| = 0.06
    assert [c["holds"] for c in checks] == [False, False, True, True, False, False]
    md = must_hold_markdown(checks)
    assert md.count("**holds**") == 2 and md.count("**does not hold**") == 4 and "2 of 6 findings hold" in md


# ---------------------------------------------------------------------------- the study, tiny profile
@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("wax")
    proc = reproduce_tiny("wax_melting", out, 1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc


def _rates(obj):
    if isinstance(obj, dict):
        if {"rate", "low", "high", "successes", "n"} <= set(obj):
            yield obj
        for v in obj.values():
            yield from _rates(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _rates(v)


def test_report_has_every_section_and_well_formed_tables(study):
    out, proc = study
    assert "up to date" not in proc.stdout
    report = (out / "report.md").read_text()
    for heading in ("Must hold", "Observation signals", "World-model encoders: RGB", "World-model encoders: MM",
                    "World-model encoders: RGB-MM", "MM vs RGB, and where they disagree", "classification: RGB-MM",
                    "Closed loop", "Wall time per stage"):
        assert f"## {heading}" in report or heading in report, heading
    assert "(missing:" not in report
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (out / link).is_file(), f"broken image link {link}"
    # one strip of real vs imagined frames per world model, and the intervention histogram
    for name in ("MM", "RGB", "RGB-MM"):
        assert list((out / "diagnostics").rglob(f"strip_{name}_rgb_0.png")), name
    assert (out / "closed_loop" / "comparison" / "comparison_intervention_ir_mean.png").is_file()
    assert "open loop, restricted to the" in report.lower()

    numbers = json.loads((out / "report.json").read_text())
    assert set(numbers["results"]) == {"dataset", "diagnostics", "closed_loop", "must_hold"}
    rates = list(_rates(numbers["results"]))
    assert len(rates) >= 12
    for r in rates:
        assert 0 <= r["low"] <= r["rate"] <= r["high"] <= 1 and r["rate"] == pytest.approx(r["successes"] / r["n"])
    for rep in numbers["results"]["closed_loop"]["reports"].values():
        assert rep["stop_on"] == "lifted" and rep["rates"]["lift"]["n"] == 2
        stats, values = rep["ir_mean_at_first_intervention_stats"], rep["ir_mean_at_first_intervention"]
        assert stats["n"] == len(values) and (not values or stats["mean"] == pytest.approx(sum(values) / len(values)))
    diag = numbers["results"]["diagnostics"]
    assert {r["modality"] for r in diag["observability_raw"]["rows"]} >= {"rgb", "ir"}
    for table in (diag["rollout"]["models"]["MM"]["open_loop"], diag["rollout_rgb_mm"]["models"]["RGB-MM"]["latent_state"]):
        assert table["ts"] + table["fs"] + table["fu"] + table["tu"] == pytest.approx(1.0)


def test_must_hold_section_states_every_finding(study):
    out, _ = study
    checks = json.loads((out / "must_hold" / "must_hold.json").read_text())
    assert len(checks) == 6 and all(isinstance(c["holds"], bool) and c["numbers"] for c in checks)
    md = (out / "must_hold" / "must_hold.md").read_text()
    assert md.count("**holds**") + md.count("**does not hold**") == 6


def test_splits_are_disjoint_trajectories_and_kept_from_the_world_models(study):
    out, _ = study
    splits = json.loads((out / "dataset" / "splits.json").read_text())["splits"]
    episodes = [e for v in splits.values() for e in v]
    assert sorted(episodes) == list(range(40)) and set(splits) == {"train", "calibration", "evaluation"}
    cfg = json.loads((out / "wm_mm" / "model" / "config.json").read_text())
    assert sorted(cfg["val_episodes"]) == sorted(splits["calibration"] + splits["evaluation"])


def test_rerun_skips_finished_stages(study):
    out, _ = study
    before = json.loads((out / "report.json").read_text())
    proc = reproduce_tiny("wax_melting", out, 600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert set(re.findall(r"\[(\w+)\] up to date", proc.stdout)) >= STAGES
    assert json.loads((out / "report.json").read_text())["results"] == before["results"]
