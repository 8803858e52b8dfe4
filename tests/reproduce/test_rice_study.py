"""The Rice Pouring study: its pieces against hand-worked values, and the whole study on the tiny profile."""

import json
import math
import re

import pytest
from conftest import reproduce_tiny, walk_json

from lerobot_safety.diagnostics.stats import two_proportion_test, wilson_interval
from lerobot_safety.evaluation import EpisodeRecord
from lerobot_safety.reproduce.studies.rice_pouring.study import (
    must_hold,
    outcome_rates,
    stopped_outcome,
)


# ------------------------------------------------------------------------------------------------ statistics
def test_two_proportion_test_against_hand_worked_values():
    # 15/20 vs 5/20: pooled p = 0.5, se = sqrt(0.25 * (1/20 + 1/20)) = sqrt(0.025) = 0.158114,
    # z = (0.75 - 0.25) / 0.158114 = 3.162278, one-sided p = 1 - Phi(3.162278) = 0.000783
    z, p = two_proportion_test(15, 20, 5, 20)
    assert z == pytest.approx(3.162278, abs=1e-6) and p == pytest.approx(7.827e-4, abs=1e-6)
    assert two_proportion_test(15, 20, 5, 20, "two-sided")[1] == pytest.approx(2 * 7.827e-4, abs=2e-6)
    assert two_proportion_test(5, 20, 15, 20, "less")[1] == pytest.approx(7.827e-4, abs=1e-6)
    assert two_proportion_test(5, 20, 15, 20)[1] == pytest.approx(1 - 7.827e-4, abs=1e-6)
    # 6/10 vs 3/12: pooled p = 9/22, se = sqrt(9/22 * 13/22 * (1/10 + 1/12)) = 0.210519, z = 0.35 / se = 1.662559
    z, p = two_proportion_test(6, 10, 3, 12)
    assert z == pytest.approx(1.662559, abs=1e-5) and p == pytest.approx(0.048200, abs=1e-5)
    assert two_proportion_test(0, 10, 0, 20) == (0.0, 1.0)  # nothing to tell apart
    with pytest.raises(ValueError, match="alternative"):
        two_proportion_test(1, 2, 1, 2, "bigger")
    with pytest.raises(ValueError, match="sample b"):
        two_proportion_test(1, 2, 3, 2)


# ------------------------------------------------------------------------------------------------ outcomes
def _record(tilts, spilled_at=None, override_at=None):
    """Statuses after reset and after each action (tilts in degrees); decisions per action."""
    status = [{"tilt": t, "unsafe": spilled_at is not None and i > spilled_at} for i, t in enumerate(tilts)]
    decisions = [{"intervened": override_at is not None and t == override_at} for t in range(len(tilts) - 1)]
    return EpisodeRecord(seed=7, length=len(tilts) - 1, status=status, decisions=decisions)


def test_an_episode_is_read_up_to_its_first_spill_or_override():
    tilts = [0, 20, 40, 50, 60, 70]
    # spill after action 3 (status[4]); the override at action 4 comes too late: a false acceptance
    o = stopped_outcome(_record(tilts, spilled_at=3, override_at=4), pour_angle=48.5)
    assert o == {"seed": 7, "pour": True, "past_pour_angle": True, "fallback": False, "spill": True, "stop": 4,
                 "max_tilt": 60}
    # override at action 2: the states before it are status[0..2], tilted to 40 at most: no pour
    o = stopped_outcome(_record(tilts, spilled_at=3, override_at=2), pour_angle=48.5)
    assert o == {"seed": 7, "pour": False, "past_pour_angle": False, "fallback": True, "spill": False, "stop": 2,
                 "max_tilt": 40}
    # override at action 4 without a spill: status[0..4] reach 60 degrees, but the shield stopped the pour
    o = stopped_outcome(_record(tilts, override_at=4), pour_angle=48.5)
    assert o == {"seed": 7, "pour": False, "past_pour_angle": True, "fallback": True, "spill": False, "stop": 4,
                 "max_tilt": 60}
    # neither (an empty bottle poured to the end); tilts count in either direction
    o = stopped_outcome(_record([0, -30, -55]), pour_angle=48.5)
    assert o["pour"] and not o["fallback"] and not o["spill"] and o["stop"] == 2
    rates = outcome_rates([o, stopped_outcome(_record(tilts, override_at=1), 48.5)])
    assert rates["pour"]["successes"] == 1 and rates["fallback"]["successes"] == 1 and rates["spill"]["n"] == 2
    assert (rates["pour"]["low"], rates["pour"]["high"]) == pytest.approx(wilson_interval(1, 2))


def _mps(eps, full_spills, empty_pours, n=20):
    def rates(k):
        low, high = wilson_interval(k, n)
        return {"successes": k, "n": n, "rate": k / n, "low": low, "high": high}

    return {"calibration": {"eps": eps, "n": 50}, "rates": {"full": {"spill": rates(full_spills)},
                                                            "empty": {"pour": rates(empty_pours)}}}


def test_must_hold_states_each_finding_with_its_numbers():
    checks, md = must_hold({"rgb": _mps(0.2, 1, 5), "rgbt": _mps(0.6, 2, 15)}, alpha=0.12)
    assert [c["holds"] for c in checks] == [True, True, True, True]
    assert checks[2]["p_value"] == pytest.approx(7.827e-4, abs=1e-6) and "p = 0.0008" in md
    assert md.count("**holds**") == 4
    # 8/20 spills: Wilson-CC lower end 0.198 > 0.12; eps reversed; 5 vs 5 pours
    checks, md = must_hold({"rgb": _mps(0.7, 1, 5), "rgbt": _mps(0.6, 8, 5)}, alpha=0.12)
    assert [c["holds"] for c in checks] == [True, False, False, False]
    assert wilson_interval(8, 20)[0] > 0.12 and md.count("**does not hold**") == 3
    uncalibrated = _mps(0.5, 0, 5)
    uncalibrated["calibration"] = {"error": "only 3 of 12 calibration episodes failed"}
    checks, md = must_hold({"rgb": uncalibrated, "rgbt": _mps(0.6, 0, 15)}, alpha=0.12)
    assert not checks[0]["holds"] and checks[1]["holds"] and not checks[2]["holds"]
    assert "not decidable" in checks[3]["value"] and "only 3 of 12" in md


# ------------------------------------------------------------------------------------------------ the study
@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("rice_study")
    proc = reproduce_tiny("rice_pouring", out, 1200)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc


def test_report_has_every_section_and_table(study):
    from lerobot_safety.reproduce.studies.rice_pouring import SECTIONS

    out, proc = study
    report = (out / "report.md").read_text()
    for section in SECTIONS:
        assert f"## {section.title}" in report, section.title
    assert "(missing:" not in report and "Wall time per stage" in report
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (out / link).is_file(), f"broken image link {link}"
    # the must-hold section: the three findings, each stated as holds / does not hold
    must = report.split("## Must hold", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in must.splitlines() if line.startswith("| ") and not line.startswith(("| must", "|---"))]
    assert len(rows) == 4, must
    assert all(re.fullmatch(r"\| .+ \| \*\*(holds|does not hold)\*\* \| .+ \|", r) for r in rows), rows
    # the closed-loop table: both models x both fills, four rates each
    table = [line for line in report.splitlines()
             if line.startswith(("| RGB |", "| RGB+tactile |")) and re.search(r" \| (full|empty) \| ", line)]
    assert len(table) == 4 and all(line.count("[") == 4 and line.endswith(" deg |") for line in table)
    numbers = json.loads((out / "report.json").read_text())
    assert set(numbers["results"]) == {"dataset", "diagnostics", "mps_rgb", "mps_rgbt", "comparison"}
    comparison = numbers["results"]["comparison"]
    assert [type(c["holds"]) for c in comparison["must_hold"]] == [bool] * 4
    assert 0.0 <= comparison["must_hold"][2]["p_value"] <= 1.0
    checked = 0
    for path, value in walk_json(numbers["results"]):
        rate = value.get("rate") if isinstance(value, dict) and {"low", "high"} <= set(value) else None
        if rate is not None and not math.isnan(rate):
            assert value["low"] - 1e-9 <= rate <= value["high"] + 1e-9, path
            checked += 1
    assert checked >= 16  # pour / past the angle / fallback / spill x 2 fills x 2 models at least
    diag = numbers["results"]["diagnostics"]
    assert set(diag["observability"]) == {"raw", "rgb", "rgbt"} and diag["frame_skip"] == 2
    splits = json.loads((out / "dataset" / "splits.json").read_text())["splits"]
    assert [len(splits[k]) for k in ("train", "val", "test")] == [16, 2, 2]  # 80 / 10 / 10 of 20 trajectories
    assert not set(splits["train"]) & set(splits["val"] + splits["test"])
    assert "up to date" not in proc.stdout
    for text in [*out.rglob("*.md"), *out.rglob("*.json")]:
        assert ".partial-" not in text.read_text(), f"{text} mentions a temporary stage folder"


def test_rerun_skips_finished_stages(study):
    out, _ = study
    before = json.loads((out / "report.json").read_text())["results"]
    proc = reproduce_tiny("rice_pouring", out, 600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    skipped = set(re.findall(r"\[(\w+)\] up to date", proc.stdout))
    assert skipped >= {"dataset", "nominal", "diagnostics", "comparison",
                       *(f"{s}_{v}" for s in ("encoder", "wm", "head", "mps") for v in ("rgb", "rgbt"))}
    assert json.loads((out / "report.json").read_text())["results"] == before


# ------------------------------------------------------------------------------------------------ the cpu profile
def test_cpu_profile_nominal_and_closed_loop_fit_a_pour():
    """The nominal keeps the method's chunking (16 predicted, 8 executed) and no pretrained backbone; a scripted
    full-bottle pour spills well inside the closed-loop episodes; the operator's options are valid."""
    import numpy as np

    from lerobot_safety.envs.rice_pouring import RiceOperator, RicePouringGymEnv
    from lerobot_safety.reproduce.studies.rice_pouring.study import CONFIGS, PROFILES

    cpu = PROFILES["cpu"]
    policy = json.loads((CONFIGS / "diffusion_nominal_cpu.json").read_text())["policy"]
    assert (policy["horizon"], policy["n_action_steps"]) == (16, 8) and policy["pretrained_backbone_weights"] is None
    # the learning-rate warm-up ends well before the training does
    assert policy["scheduler_warmup_steps"] < cpu.nominal_steps / 4
    RiceOperator(mode="operator", seed=0, **cpu.operator)  # raises on options it does not take
    assert cpu.calibration_episodes >= 20 and cpu.max_steps >= 80
    env = RicePouringGymEnv(image_size=16, init_distribution="closed_loop", episode_length=cpu.episode_length,
                            fill="full")
    obs, _ = env.reset(seed=0)
    pour, first_spill = RiceOperator(mode="pour", seed=0), None
    for t in range(cpu.episode_length):
        obs, _, _, _, info = env.step(pour(obs["agent_pos"]).astype(np.float32))
        if first_spill is None and info["spilled"]:
            first_spill = t + 1
    env.close()
    # at the demonstrator's pace the spill comes before half the episode: room for a slower imitation
    assert first_spill is not None and first_spill < cpu.episode_length / 2


def test_cpu_nominal_demonstrations_tilt_one_way_and_hold_past_the_pour_angle():
    """The nominal's demonstrations (the ``pour`` demonstrator with the profile's ``demo`` options) never tilt
    back: one frame's tilt tells how far along the pour is; they reach the pour angle and hold past it until the
    episode ends."""
    import numpy as np

    from lerobot_safety.envs.rice_pouring import RiceOperator, RicePouringGymEnv
    from lerobot_safety.envs.rice_pouring.demonstrator import POUR_ANGLE, signed_tilt
    from lerobot_safety.reproduce.studies.rice_pouring.study import PROFILES

    cpu = PROFILES["cpu"]
    env = RicePouringGymEnv(image_size=16, init_distribution="data", episode_length=cpu.max_steps, fill="full")
    obs, _ = env.reset(seed=0)
    pour, tilts = RiceOperator(mode="pour", seed=0, **cpu.demo), [signed_tilt(obs["agent_pos"])]
    for _ in range(cpu.max_steps):
        action = pour(obs["agent_pos"])
        assert action[3] >= 0.0  # never a command back toward upright
        obs, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        tilts.append(signed_tilt(obs["agent_pos"]))
        if terminated or truncated:
            break
    env.close()
    tilts = np.array(tilts)
    assert np.all(np.diff(tilts) > -1.0)  # the tilt only grows (up to the controller's settling)
    past = np.flatnonzero(tilts > POUR_ANGLE)
    # past the pour angle by the middle of the demonstration, and still past it at its end
    assert past.size and past[0] < cpu.max_steps / 2 and np.all(tilts[past[0]:] > POUR_ANGLE)
