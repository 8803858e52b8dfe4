"""Diagnostics on a world model's clock: with ``frame_skip = k`` histories and horizons count world-model steps,
windows take every ``k``-th frame of an episode and the action of the step ``t -> t + k`` is ``a_t``.

Checked on a throw-away linear model (``factories.heat_world_model``) whose outputs are worked out by hand
from its equations, on synthetic frames whose actions encode their row (``a_t = [t / 100, 0]``).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import heat_world_model

from lerobot_safety.diagnostics.pipeline import (
    SafetyFrames,
    WorldModel,
    diagnose_rollout,
    filter_and_imagine,
    latent_state_predictions,
    make_windows,
    model_windows,
    wm_actions,
)

LENGTHS = (11, 6)  # two episodes


def synthetic_frames() -> SafetyFrames:
    n = sum(LENGTHS)
    ep = np.concatenate([np.full(m, e) for e, m in enumerate(LENGTHS)]).astype(np.int64)
    fr = np.concatenate([np.arange(m) for m in LENGTHS]).astype(np.int64)
    brightness = (np.arange(n) * 7 % 200 + 20).astype(np.uint8)  # distinct per row
    ir = np.broadcast_to(brightness[:, None, None, None], (n, 16, 16, 3)).copy()
    action = np.stack([np.arange(n) / 100.0, np.zeros(n)], 1).astype(np.float32)
    return SafetyFrames(episode_index=ep, frame_index=fr, unsafe=(np.arange(n) % 3 == 0), action=action, state=None,
                        images={"ir": ir})


def e(frames: SafetyFrames, row: int) -> float:
    return float(frames.images["ir"][row].astype(np.float32).mean() / 255.0)


def test_windows_take_every_kth_frame_of_one_episode():
    frames = synthetic_frames()
    w = make_windows(frames, 3, frame_skip=2)
    # episode 0 (rows 0..10): starts 0..6 (s + 4 <= 10); episode 1 (rows 11..16): starts 11, 12
    expected = [[s, s + 2, s + 4] for s in [*range(7), 11, 12]]
    np.testing.assert_array_equal(w, expected)
    np.testing.assert_array_equal(make_windows(frames, 3, stride=3, frame_skip=2), [[0, 2, 4], [3, 5, 7], [6, 8, 10],
                                                                                 [11, 13, 15]])
    np.testing.assert_array_equal(make_windows(frames, 3), [[s, s + 1, s + 2] for s in [*range(9), *range(11, 15)]])
    assert make_windows(frames, 4, frame_skip=4).shape == (0, 4)  # 13 frames needed, longest episode 11
    wm = WorldModel(heat_world_model(frame_skip=2), name="k2")
    np.testing.assert_array_equal(model_windows(wm, frames, 3), w)


def test_world_model_actions_are_the_actions_at_the_kept_frames():
    frames = synthetic_frames()
    wm = WorldModel(heat_world_model(frame_skip=2), name="k2")
    rows = np.array([[0, 2, 4], [6, 8, 10], [12, 14, 16]])  # the last row of each episode ends its last step
    got = wm_actions(wm, frames, rows)
    np.testing.assert_allclose(got[..., 0].numpy(), rows / 100.0, rtol=1e-6)


def test_open_loop_and_latent_state_check_of_a_k2_model_by_hand():
    frames = synthetic_frames()
    model = heat_world_model(frame_skip=2, rate=0.1)
    wm = WorldModel(model, name="k2")
    history, horizon = 2, 2
    windows = make_windows(frames, history + horizon, frame_skip=2)  # frames s, s+2, s+4, s+6
    roll = filter_and_imagine(wm, frames, windows, history, horizon, progress=False)
    assert roll["margin"].shape == (len(windows), horizon)
    for w, (s, s2, s4, s6) in enumerate(windows.tolist()):
        a = frames.action[:, 0]
        z1 = 0.5 * (e(frames, s) + a[s]) + 0.5 * e(frames, s2)  # filtered: the step s -> s+2 under a_s
        z2 = z1 + 0.1 + a[s2]  # imagined s+2 -> s+4 under a_{s+2}
        z3 = z2 + 0.1 + a[s4]  # s+4 -> s+6 under a_{s+4}
        np.testing.assert_allclose(roll["margin"][w], [0.8 - z2, 0.8 - z3], rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(roll["true_unsafe"][w], frames.unsafe[[s4, s6]])
    lat_windows = make_windows(frames, 3, frame_skip=2)
    lat = latent_state_predictions(wm, frames, lat_windows, progress=False)
    for w, (s, s2, s4) in enumerate(lat_windows.tolist()):
        a = frames.action[:, 0]
        z1 = 0.5 * (e(frames, s) + a[s]) + 0.5 * e(frames, s2)
        z2 = 0.5 * (z1 + a[s2]) + 0.5 * e(frames, s4)
        assert lat["margin"][w] == pytest.approx(0.8 - z2, abs=1e-6)
        assert lat["true_unsafe"][w] == frames.unsafe[s4]


def test_rollout_refuses_two_models_on_different_clocks(tiny_unicycle_dataset, tmp_path):
    models = [WorldModel(heat_world_model(frame_skip=k), name=f"k{k}") for k in (1, 2)]
    for wm in models:
        wm.held_out_episodes = [0, 1]
    with pytest.raises(ValueError, match="different clocks"):
        diagnose_rollout(tiny_unicycle_dataset, models, tmp_path / "out", history=2, horizon=2, progress=False)
    assert not (tmp_path / "out").exists()


def test_rollout_of_a_k2_model_on_a_recorded_dataset(tiny_unicycle_dataset, tmp_path):
    wm = WorldModel(heat_world_model(frame_skip=2), name="k2")
    wm.held_out_episodes = [0, 1, 2, 3]
    res = diagnose_rollout(tiny_unicycle_dataset, [wm], tmp_path / "out", history=2, horizon=3, latent_history=2,
                           n_strips=0, progress=False)
    assert res["frame_skip"] == 2
    from lerobot_safety.diagnostics.frames import load_safety_frames

    frames = load_safety_frames(tiny_unicycle_dataset, episodes=[0, 1, 2, 3], modalities=["ir"], progress=False)
    # every window of 5 world-model steps = 9 frames of one episode
    expected = sum(max(0, b - a - 8) for a, b in frames.episode_slices().values())
    assert res["n_windows"] == expected > 0
    assert res["models"]["k2"]["open_loop"]["n"] == expected * 3
    with torch.no_grad():  # and the table counts them as the hand-made windows predict
        windows = make_windows(frames, 5, frame_skip=2)
        roll = filter_and_imagine(wm, frames, windows, 2, 3, progress=False)
    assert res["models"]["k2"]["open_loop"]["tu"] == pytest.approx(float((roll["pred_unsafe"] & roll["true_unsafe"]).mean()))
