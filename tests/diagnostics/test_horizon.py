"""``diagnose horizon``: imagined vs true time to failure, against hand-worked expectations.

* the metrics of made-up times to failure, worked by hand;
* imagination: a throw-away linear "heat" world model (``factories.heat_world_model``: the margin
  ``0.8 - z`` falls by ``rate`` per imagined step, so from ``z`` it turns negative after
  ``floor((0.8 - z) / rate) + 1`` steps) at frame_skip 2;
* the truth: the Thermal Unicycle parked inside the hot disk heats by ``alpha dt = 0.0015`` per env step, so
  from heat ``h`` it exceeds 0.8 after ``floor((0.8 - h) / 0.0015) + 1`` steps; on a recorded dataset, the
  env's pure dynamics (``dynamics_step``) iterated from each recorded state; under full acceleration from rest
  at the disk's centre (``constant:0,2``), the speed after ``n`` steps is ``0.1 n`` (up to 1) and the position
  the sum of the earlier speeds times ``dt``, worked out in the test.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from factories import heat_world_model

from lerobot_safety.cli.diagnose import add_parsers
from lerobot_safety.diagnostics.horizon import default_reset_options, imagined_steps_to_failure, true_rollouts
from lerobot_safety.diagnostics.pipeline import SafetyFrames, WorldModel, diagnose_horizon, horizon_metrics
from lerobot_safety.registry import get_env

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_metrics_by_hand():
    true = np.array([10, 10, 5, -1, -1, 7])
    run = np.array([40, 40, 40, 40, 20, 40])  # start 4 ended after 20 env steps without crossing: censored
    pred = np.array([12, 8, -1, 16, -1, 8])
    m = horizon_metrics(true, run, pred, frame_skip=4, span=40)
    assert (m["n_crossing"], m["n_safe"], m["n_censored"]) == (4, 1, 1)
    # predicted crossings: (12 - 10) / 10, (8 - 10) / 10, (8 - 7) / 7
    assert m["median_rel_error"] == pytest.approx(1 / 7)
    assert m["median_abs_rel_error"] == pytest.approx(0.2)
    # k = 4: the first world-model steps at/after the true crossings are 3, 3, 2, 2; predicted 3, 2, never, 2
    assert m["too_late"] == pytest.approx(1 / 4) and m["never"] == pytest.approx(1 / 4)
    assert m["false_alarm"] == pytest.approx(1.0)  # start 3 stays safe, predicted to fail at 16
    assert m["alarm_at_start"] == 0.0
    m0 = horizon_metrics(np.array([3, -1, -1]), np.array([8, 8, 2]), np.array([0, 0, 0]), frame_skip=1, span=8)
    assert m0["alarm_at_start"] == 1.0 and m0["n_censored"] == 1  # starts 0 and 1 (start 2 is censored)
    assert m0["too_late"] == 0.0 and m0["median_rel_error"] == -1.0
    # at k = 1 the predictions 12 for a crossing at 10 and 8 for one at 7 are late too (and 5: never)
    assert horizon_metrics(true, run, pred, frame_skip=1, span=40)["too_late"] == pytest.approx(3 / 4)
    # a crossing beyond the span is not a crossing of this model: 10 > 8
    m8 = horizon_metrics(np.array([10]), np.array([10]), np.array([-1]), frame_skip=2, span=8)
    assert (m8["n_crossing"], m8["n_safe"], m8["false_alarm"]) == (0, 1, 0.0)


def frames_with_brightness(values: list[int], length: int = 6) -> SafetyFrames:
    """One episode per value, every frame of it that IR brightness (mean e(o) = value / 255)."""
    n = len(values) * length
    ep = np.repeat(np.arange(len(values)), length)
    ir = np.repeat(np.asarray(values, dtype=np.uint8), length)[:, None, None, None] * np.ones((1, 16, 16, 3), np.uint8)
    return SafetyFrames(episode_index=ep, frame_index=np.tile(np.arange(length), len(values)),
                        unsafe=np.zeros(n, bool), action=np.zeros((n, 2), np.float32), state=None, images={"ir": ir})


def test_imagined_steps_of_a_k2_linear_model_by_hand():
    values = [140, 200, 230, 140]  # e = 0.549, 0.784, 0.902 (unsafe already), 0.549
    frames = frames_with_brightness(values)
    wm = WorldModel(heat_world_model(frame_skip=2, rate=0.1), name="heat")
    rows = np.array([0, 6, 12, 18]) + 4  # frame 4 of each episode: history 1 filters it alone, z = e(o)
    actions = np.zeros((4, 10, 2), np.float32)  # 10 env steps = 5 imagined world-model steps
    actions[3, 0::2, 0] = -0.1  # cancels the model's heating at its world-model steps ...
    actions[3, 1::2, 0] = 5.0  # ... while the actions in between are never seen
    steps, margins = imagined_steps_to_failure(wm, frames, rows, actions, history=1)
    z = np.asarray(values) / 255.0
    j = [math.floor((0.8 - z[0]) / 0.1) + 1, math.floor((0.8 - z[1]) / 0.1) + 1]  # 3 and 1 world-model steps
    assert steps.tolist() == [2 * j[0], 2 * j[1], 0, -1]  # env steps; 0: the filtered latent is unsafe already
    np.testing.assert_allclose(margins[0], 0.8 - z[0] - 0.1 * np.arange(6), atol=1e-6)
    np.testing.assert_allclose(margins[3], np.full(6, 0.8 - z[3]), atol=1e-6)
    # history 2 at frame_skip 2 filters frames 2 and 4: z = 0.5 (e + a_2) + 0.5 e = e (zero actions)
    steps2, _ = imagined_steps_to_failure(wm, frames, rows, actions, history=2)
    assert steps2.tolist() == steps.tolist()
    with pytest.raises(ValueError, match="fewer than 4 world-model steps"):
        imagined_steps_to_failure(wm, frames, rows, actions, history=4)  # frames 4, 2, 0 and then -2


def parked_frames(heats: list[float]) -> SafetyFrames:
    """One frame per start: the vehicle at rest at the centre of the hot disk with the given heat."""
    n = len(heats)
    return SafetyFrames(episode_index=np.arange(n), frame_index=np.zeros(n, np.int64), unsafe=np.zeros(n, bool),
                        action=np.zeros((n, 2), np.float32), state=np.zeros((n, 4), np.float32),
                        images={}, env_state=np.asarray(heats, np.float32)[:, None])


def test_true_rollouts_of_a_parked_vehicle_by_hand():
    spec = get_env("thermal_unicycle")
    heats = [0.7703, 0.7, 0.5]
    truth = true_rollouts(spec, parked_frames(heats), [0, 1, 2], "zero", 100, progress=False)
    # 0.0015 per env step inside the disk: crossings after 20 and 67 steps; from 0.5 not within 100
    expected = [math.floor((0.8 - h) / 0.0015) + 1 for h in heats[:2]]
    assert expected == [20, 67]
    assert truth.steps_to_failure.tolist() == [*expected, -1]
    assert truth.steps_run.tolist() == [100, 100, 100] and not truth.actions.any()
    np.testing.assert_allclose(truth.quantity, heats, atol=1e-6)
    # the 'stay' demonstrator brakes a vehicle at rest: zero actions too, same crossings
    stay = true_rollouts(spec, parked_frames(heats), [0, 1], "demo:stay", 100, progress=False)
    assert stay.steps_to_failure.tolist() == expected
    with pytest.raises(ValueError, match="unknown action source"):
        true_rollouts(spec, parked_frames(heats), [0], "nothing", 5, progress=False)
    with pytest.raises(ValueError, match="reset_options do not restore"):  # a state layout the env misreads
        true_rollouts(spec, parked_frames(heats), [0], "zero", 5, progress=False,
                      reset_options=lambda state, env_state: default_reset_options(state, env_state * 0.5))


def test_true_rollouts_under_a_constant_action_by_hand():
    spec = get_env("thermal_unicycle")
    frames = parked_frames([0.79, 0.70])  # at rest at the centre, heading +x
    truth = true_rollouts(spec, frames, [0, 1], "constant:0,2", 100, progress=False)
    assert (truth.actions == np.array([0.0, 2.0], np.float32)).all()
    # x_n = dt * (v_0 + ... + v_{n-1}) with v_i = min(0.1 i, 1): x_7 = 0.05 * 2.1 = 0.105, still inside, so from
    # heat 0.79 the heat passes 0.8 after 7 steps (0.79 + 7 * 0.0015 = 0.8005)
    x = np.cumsum([0.0] + [0.05 * min(0.1 * i, 1.0) for i in range(100)])
    assert math.isclose(x[7], 0.105) and truth.steps_to_failure[0] == 7
    # from 0.70: inside (x < 0.5) for the steps from x_0 .. x_15, so the heat peaks at 0.70 + 16 * 0.0015 = 0.724;
    # the env ends the episode at the first x beyond the square's edge (|x| > 1): x_26 = 1.025
    assert x[15] < 0.5 <= x[16] and int(np.argmax(x > 1.0)) == 26
    assert truth.steps_to_failure[1] == -1 and truth.steps_run[1] == 26
    for bad, match in (("constant:0", "gives 1 value"), ("constant:0,fast", "one number per action"),
                       ("constant:0,nan", "2 finite numbers"), ("constant:0,3", "outside the env's action space")):
        with pytest.raises(ValueError, match=match):
            true_rollouts(spec, frames, [0], bad, 5, progress=False)
    zero = true_rollouts(spec, frames, [0, 1], "constant:0,0", 30, progress=False)
    same = true_rollouts(spec, frames, [0, 1], "zero", 30, progress=False)
    assert zero.steps_to_failure.tolist() == same.steps_to_failure.tolist() == [7, -1]


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="lerobot-safety")
    add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def test_diagnose_horizon_on_a_recorded_dataset(tiny_unicycle_dataset, tmp_path):
    """Two k = 1 / k = 2 heat models on the same starts; the truth checked against the env's pure dynamics."""
    from lerobot_safety.envs.thermal_unicycle import dynamics_step
    from lerobot_safety.envs.thermal_unicycle.env import in_valid_space

    models = [WorldModel(heat_world_model(frame_skip=k, rate=0.05), name=f"k{k}") for k in (1, 2)]
    for wm in models:
        wm.held_out_episodes = list(range(8))
    res = diagnose_horizon(tiny_unicycle_dataset, models, tmp_path / "out", actions="zero", history=2,
                           env_horizon=59, starts=12, quantity_range=(0.7, 0.8), seed=1, progress=False)
    assert res["env"] == "thermal_unicycle" and 1 <= len(res["starts"]["row"]) <= 12
    from lerobot_safety.diagnostics.frames import load_safety_frames

    frames = load_safety_frames(tiny_unicycle_dataset, episodes=range(8), modalities=["ir"], progress=False)
    assert min(res["starts"]["frame"]) >= 2  # history 2 at k = 2 needs 2 frames before the start
    for i, row in enumerate(res["starts"]["row"]):
        x = np.concatenate([frames.state[row], frames.env_state[row]]).astype(np.float64)
        assert 0.7 <= x[4] <= 0.8  # a safe start in the quantity range
        true = -1
        for n in range(1, 61):  # the longest span: ceil(59 / 2) * 2 = 60 env steps under the zero action
            x = dynamics_step(x, np.zeros(2))
            if x[4] > 0.8:
                true = n
                break
            if not in_valid_space(x):
                break
        assert res["starts"]["true_steps"][i] == true
    assert max(res["starts"]["true_steps"]) > 0, "precondition: a start crosses within the span"
    for wm in models:
        m = res["models"][wm.name]
        span = math.ceil(59 / wm.model.frame_skip) * wm.model.frame_skip
        again = horizon_metrics(np.array(res["starts"]["true_steps"]), np.array(res["starts"]["steps_run"]),
                                np.array(m["pred_steps"]), wm.model.frame_skip, span)
        assert {k: m[k] for k in again} == again
        assert all(p % wm.model.frame_skip == 0 for p in m["pred_steps"] if p >= 0)  # whole world-model steps
    out = tmp_path / "out"
    assert json.loads((out / "horizon.json").read_text())["models"]["k2"]["span_env_steps"] == 60
    assert "| k1 | 1 | 59 |" in (out / "horizon.md").read_text()
    assert (out / "horizon_scatter.png").read_bytes()[:8] == PNG_MAGIC


def test_diagnose_horizon_cli_on_a_saved_world_model_and_clear_errors(tiny_unicycle_dataset, tmp_path):
    from factories import save_with_processors, tiny_rssm_config

    cfg = tiny_rssm_config("mm", 16)
    cfg.frame_skip = 2
    wm = save_with_processors(cfg, tiny_unicycle_dataset, tmp_path / "rssm_k2")
    out = tmp_path / "cli"

    def argv(out, actions="demo:stay", quantity=("0.0", "0.8")):
        return ["diagnose", "horizon", "--dataset", str(tiny_unicycle_dataset), "--world-model", str(wm), "--out",
                str(out), "--episodes", "0-7", "--actions", actions, "--env-horizon", "6", "--starts", "5",
                "--quantity-range", *quantity, "--no-progress"]

    assert run_cli(argv(out)) == 0
    res = json.loads((out / "horizon.json").read_text())
    assert res["actions"] == "demo:stay" and res["models"]["rssm_k2"]["frame_skip"] == 2
    assert len(res["models"]["rssm_k2"]["pred_steps"]) == 5
    with pytest.raises(ValueError, match="no demonstrator 'fly'"):
        run_cli(argv(tmp_path / "bad", actions="demo:fly"))
    with pytest.raises(ValueError, match="no held-out frame is a usable start"):
        run_cli(argv(tmp_path / "bad", quantity=("0.9", "1.0")))  # heat above 0.8 is never a safe start
    assert not (tmp_path / "bad").exists()
