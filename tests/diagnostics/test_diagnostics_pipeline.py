"""World-model-facing diagnostics (issue 4): `diagnose observability` and `diagnose rollout`.

Fast by construction: tiny RSSMs trained for a few dozen steps on a small 16x16 dataset, torch limited
to one thread (the CI machine is shared), and the estimation-gap check on Thermal Unicycle frames
simulated directly from the env (the probe needs a few hundred trajectories for a stable estimate;
recording that many through the dataset writer would take minutes).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_safety.cli.diagnose import add_parsers
from lerobot_safety.diagnostics.pipeline import (
    SafetyFrames,
    WorldModel,
    diagnose_observability,
    diagnose_rollout,
    disagreement_confusions,
    encoder_embeddings,
    filter_and_imagine,
    latent_state_predictions,
    load_safety_frames,
    load_world_model,
    make_windows,
    model_inputs,
    observability_table,
    raw_signal_embeddings,
    resolve_episodes,
)
from lerobot_safety.diagnostics.stats import safety_confusion
from lerobot_safety.world_models.rssm import RSSMWorldModel

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --------------------------------------------------------------------------------------------------
# data
# --------------------------------------------------------------------------------------------------
def simulate_frames(episodes: int, image_size: int, seed: int) -> SafetyFrames:
    """Thermal Unicycle frames exactly as `record_dataset` records them (random controls, uniform
    initial states), without writing a dataset."""
    from lerobot_safety.data.recording import episode_seed
    from lerobot_safety.envs import thermal_unicycle as tu
    from lerobot_safety.envs.thermal_unicycle.demonstrator import UnicycleDemonstrator

    env = tu.ThermalUnicycleGymEnv(image_size=image_size, init_distribution="uniform", episode_length=100)
    cols: dict[str, list] = {k: [] for k in ("ep", "fr", "unsafe", "action", "state", "rgb", "ir")}
    for ep in range(episodes):
        s = episode_seed(seed, ep)
        ctrl = UnicycleDemonstrator(mode="random", seed=s + 1)
        obs, info = env.reset(seed=s)
        done, k = False, 0
        while not done:
            action = ctrl(obs["agent_pos"])[0].astype(np.float32)
            for key, v in (("ep", ep), ("fr", k), ("unsafe", info["unsafe"]), ("action", action),
                           ("state", obs["agent_pos"]), ("rgb", obs["pixels"]["rgb"]), ("ir", obs["pixels"]["ir"])):
                cols[key].append(v)
            obs, _, terminated, truncated, info = env.step(action)
            done, k = terminated or truncated, k + 1
    return SafetyFrames(
        episode_index=np.asarray(cols["ep"], dtype=np.int64), frame_index=np.asarray(cols["fr"], dtype=np.int64),
        unsafe=np.asarray(cols["unsafe"], dtype=bool), action=np.stack(cols["action"]), state=np.stack(cols["state"]),
        images={"rgb": np.stack(cols["rgb"]), "ir": np.stack(cols["ir"])},
    )


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    """40 recorded Thermal Unicycle episodes, 16x16 images."""
    from lerobot_safety.data.recording import record_dataset

    root = tmp_path_factory.mktemp("diag") / "tu40"
    return record_dataset(episodes=40, root=root, seed=3, image_size=16, progress=False)


@pytest.fixture(scope="module")
def small_frames(small_dataset) -> SafetyFrames:
    return load_safety_frames(small_dataset, progress=False)


@pytest.fixture(scope="module")
def unlabeled_dataset(tmp_path_factory) -> Path:
    """A LeRobot dataset with images, state and action but no `observation.failure`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("diag") / "unlabeled"
    features = {
        "observation.images.rgb": {"dtype": "image", "shape": (16, 16, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["px", "py", "theta", "v"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["omega", "a"]},
    }
    ds = LeRobotDataset.create("local/unlabeled", fps=20, root=root, features=features, use_videos=False)
    for _ in range(12):
        ds.add_frame({"observation.images.rgb": np.zeros((16, 16, 3), np.uint8),
                      "observation.state": np.zeros(4, np.float32), "action": np.zeros(2, np.float32),
                      "task": "t"})
    ds.save_episode()
    ds.finalize()
    return root


# --------------------------------------------------------------------------------------------------
# world models
# --------------------------------------------------------------------------------------------------
def tiny_rssm(modalities: tuple[str, ...], size: int = 16):
    from lerobot_safety.world_models.rssm import RSSM, RSSMConfig

    cfg = RSSMConfig(action_dim=2, image_shapes={m: (3, size, size) for m in ("rgb", "ir")},
                     input_modalities=modalities, reconstruction_targets=modalities, cnn_depth=4,
                     cnn_multipliers=(1, 2), mlp_layers=1, mlp_units=32, deter=32, stoch=8, hidden=32,
                     margin_units=32)
    return RSSM(cfg)


def train_briefly(model, frames: SafetyFrames, episodes: list[int], steps: int, seed: int) -> None:
    windows = make_windows(frames, 12, stride=2, episodes=episodes)
    mods = model.config.input_modalities
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    rng = np.random.default_rng(seed)
    model.train()
    for _ in range(steps):
        rows = windows[rng.choice(len(windows), 16)]
        obs = {m: torch.from_numpy(frames.images[m][rows]).movedim(-1, -3).float() / 255 for m in mods}
        failure = torch.from_numpy(frames.unsafe[rows].astype(np.float32))
        res = model.loss(obs, torch.from_numpy(frames.action[rows]), failure)
        opt.zero_grad()
        res.loss.backward()
        opt.step()
    model.eval()


@pytest.fixture(scope="module")
def held_out(small_frames) -> list[int]:
    return small_frames.episodes[::4]


@pytest.fixture(scope="module")
def two_models(small_frames, held_out) -> list[WorldModel]:
    torch.manual_seed(0)
    train_eps = [e for e in small_frames.episodes if e not in held_out]
    models = []
    for i, mods in enumerate((("rgb",), ("rgb", "ir"))):
        model = tiny_rssm(mods)
        train_briefly(model, small_frames, train_eps, steps=25, seed=i)
        models.append(WorldModel(RSSMWorldModel(model), name="+".join(mods), held_out_episodes=held_out))
    return models


def run_cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="lerobot-safety")
    add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def _is_png(path: Path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == PNG_MAGIC


# --------------------------------------------------------------------------------------------------
# observability
# --------------------------------------------------------------------------------------------------
def test_raw_signal_estimation_gap_ir_far_above_rgb():
    """The IR camera reveals the heat (vehicle brightness 70 + 185 h), RGB only through the latched
    "burnt" look: the raw IR signal's normalised MI must be far above RGB's, on 300 simulated 32x32
    trajectories (the pooled cross-fitting needs one fold seed; two are used to check the per-seed
    bookkeeping)."""
    frames = simulate_frames(300, 32, seed=0)
    emb = raw_signal_embeddings(frames)  # default: per-channel intensity statistics
    assert set(emb) == {"rgb", "ir", "rgb+ir"}
    assert emb["rgb+ir"].shape[1] == emb["rgb"].shape[1] + emb["ir"].shape[1]
    rows = {r["modality"]: r for r in observability_table(emb, frames.unsafe, frames.episode_index, range(2),
                                                          refits=4)}
    ir, rgb, both = (rows[k]["mi_normalized_median"] for k in ("ir", "rgb", "rgb+ir"))
    assert ir > 0.6, rows["ir"]
    assert rgb < ir - 0.25, (rgb, ir)
    assert both > rgb + 0.2, (both, rgb)
    assert rows["ir"]["balanced_accuracy_median"] > 0.8
    assert rows["ir"]["ci_low"] > rows["rgb"]["ci_high"]  # the gap is resolved by the intervals
    for r in rows.values():
        assert len(r["seeds"]) + len(r["skipped_seeds"]) == 2
        assert all(s["n_eval"] == r["n"] and s["n_groups"] == 300 for s in r["seeds"])
        assert 0.0 <= r["ci_low"] <= r["seeds"][0]["mi_normalized"] <= r["ci_high"] <= 1.0


def test_raw_pixels_alone_hide_much_of_the_hot_vehicle_from_a_linear_probe():
    """Why the default raw features are intensity statistics: the linear probe cannot take a maximum
    over pooled pixels (the vehicle's brightness lands in a different pixel at every position), so pooled
    pixels tell a linear probe far less about IR heat than the per-channel statistics do."""
    frames = simulate_frames(120, 16, seed=1)
    pix = raw_signal_embeddings(frames, ["ir"], size=4, features="pixels")
    stats = raw_signal_embeddings(frames, ["ir"], features="stats")
    assert pix["ir"].shape == (len(frames), 16)  # IR keeps one channel
    pix_mi = observability_table(pix, frames.unsafe, frames.episode_index, (0,), refits=0)[0]["mi_normalized_median"]
    stats_mi = observability_table(stats, frames.unsafe, frames.episode_index, (0,), refits=0)[0]["mi_normalized_median"]
    print(f"pooled pixels {pix_mi:.3f}, statistics {stats_mi:.3f}")
    assert stats_mi > 0.7 and pix_mi < stats_mi - 0.2, (pix_mi, stats_mi)
    with pytest.raises(ValueError, match="features must be one of"):
        raw_signal_embeddings(frames, features="hog")
    with pytest.raises(ValueError, match="no modality 'tactile'"):
        raw_signal_embeddings(frames, ["tactile"])


def test_diagnose_observability_raw_cli_outputs_consistent(small_dataset, tmp_path):
    out = tmp_path / "obs"
    assert run_cli(["diagnose", "observability", "--dataset", str(small_dataset), "--out", str(out),
                    "--no-progress"]) == 0
    data = json.loads((out / "observability.json").read_text())
    md = (out / "observability.md").read_text()
    assert _is_png(out / "observability.png")
    assert data["kind"] == "raw_signal" and data["world_model"] is None
    assert data["episodes"] == list(range(40)) and data["seeds"] == list(range(10))
    assert [r["modality"] for r in data["rows"]] == ["rgb", "ir", "rgb+ir"]
    for r in data["rows"]:
        assert r["n"] == data["n_frames"] and r["n_trajectories"] == 40
        assert r["seeds"], "every seed was skipped"
        assert sorted([s["seed"] for s in r["seeds"]] + r["skipped_seeds"]) == list(range(10))
        vals = [s["mi_normalized"] for s in r["seeds"]]
        assert math.isclose(r["mi_normalized"], float(np.mean(vals)), rel_tol=1e-9, abs_tol=1e-12)
        assert math.isclose(r["mi_normalized_median"], float(np.median(vals)), rel_tol=1e-9, abs_tol=1e-12)
        for s in r["seeds"]:
            assert math.isclose(s["mi_normalized"] * s["label_entropy_bits"], s["mi_bits"], rel_tol=1e-9, abs_tol=1e-12)
            assert 0.0 <= s["accuracy"] <= 1.0 and 0.0 <= s["balanced_accuracy"] <= 1.0
            assert s["n_eval"] == r["n"] and s["n_train"] < r["n"]
            raw = s["mi_normalized_raw"]
            assert s["mi_normalized"] == min(1.0, max(0.0, raw)) and s["clipped"] == (not 0.0 <= raw <= 1.0)
        line = next(ln for ln in md.splitlines() if ln.startswith(f"| {r['modality']} |"))
        assert f"| {r['mi_normalized_median']:.3f} |" in line
        assert f"| [{r['ci_low']:.3f}, {r['ci_high']:.3f}]" in line and r["ci_seed"] == 0
        assert f"| {r['n']} | 40 | {len(r['seeds'])} |" in line


def test_observability_world_model_encoder_branches(small_dataset, small_frames, two_models, tmp_path):
    mm = two_models[1]
    emb = encoder_embeddings(mm, small_frames, batch_size=500, progress=False)
    dims = {m: mm.model.rssm.encoders[m].out_dim for m in ("rgb", "ir")}
    assert {k: v.shape for k, v in emb.items()} == {
        "rgb": (len(small_frames), dims["rgb"]), "ir": (len(small_frames), dims["ir"]),
        "rgb+ir": (len(small_frames), dims["rgb"] + dims["ir"])}
    # the concatenation is exactly the image part of the RSSM's embedding e_t
    with torch.no_grad():
        obs = {m: torch.from_numpy(small_frames.images[m][:7]).movedim(-1, -3).float()[None] / 255
               for m in ("rgb", "ir")}
        e = mm.model.rssm.encode(obs)[0].numpy()
    np.testing.assert_allclose(emb["rgb+ir"][:7], e, rtol=1e-4, atol=1e-5)
    # RGB-only model: just RGB
    assert set(encoder_embeddings(two_models[0], small_frames, progress=False)) == {"rgb"}

    # the model's held-out episodes are the default; fewer than 10 trajectories cannot be probed
    few = WorldModel(mm.model, name="few", held_out_episodes=[0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="at least 10 distinct groups"):
        diagnose_observability(small_dataset, tmp_path / "o1", world_model=few, seeds=[0], progress=False)
    res = diagnose_observability(small_dataset, tmp_path / "o2", world_model=mm, episodes=range(40),
                                 seeds=range(4), progress=False)
    assert res["kind"] == "world_model_encoder" and res["source"] == "rgb+ir"
    assert [r["modality"] for r in res["rows"]] == ["rgb", "ir", "rgb+ir"]
    assert (tmp_path / "o2" / "observability.md").is_file() and _is_png(tmp_path / "o2" / "observability.png")
    # no held-out episodes stored and none given -> clear error
    bare = WorldModel(mm.model, name="bare")
    with pytest.raises(ValueError, match="no held-out"):
        diagnose_observability(small_dataset, tmp_path / "o3", world_model=bare, progress=False)
    with pytest.raises(ValueError, match="no encoder for \\['tactile'\\]"):
        diagnose_observability(small_dataset, tmp_path / "o4", world_model=mm, modalities=["tactile"],
                               episodes=range(40), progress=False)


def test_observability_clear_errors(small_dataset, unlabeled_dataset, tmp_path):
    with pytest.raises(ValueError, match="not a safety dataset.*observation.failure"):
        diagnose_observability(unlabeled_dataset, tmp_path / "x", progress=False)
    with pytest.raises(ValueError, match="not a safety dataset"):
        diagnose_rollout(unlabeled_dataset, [WorldModel(RSSMWorldModel(tiny_rssm(("rgb",))))], tmp_path / "y", episodes=[0],
                         progress=False)
    with pytest.raises(ValueError, match="no image stream"):
        diagnose_observability(small_dataset, tmp_path / "x", modalities=["tactile"], progress=False)
    with pytest.raises(ValueError, match="not in the dataset"):
        diagnose_observability(small_dataset, tmp_path / "x", episodes=[0, 999], progress=False)
    with pytest.raises(FileNotFoundError, match="not a LeRobot dataset"):
        diagnose_observability(tmp_path / "missing", tmp_path / "x", progress=False)
    # the CLI maps them to exit code 2 in lerobot_safety.cli.main; here the error propagates
    with pytest.raises(ValueError, match="not a safety dataset"):
        run_cli(["diagnose", "observability", "--dataset", str(unlabeled_dataset), "--out", str(tmp_path / "z")])


def test_episodes_argument():
    from lerobot_safety.cli.diagnose import _episodes_arg

    assert _episodes_arg("0-4,9, 2") == [0, 1, 2, 3, 4, 9]
    for bad in ("", "5-3", "a-b", "x"):
        with pytest.raises((argparse.ArgumentTypeError, ValueError)):
            _episodes_arg(bad)


def test_resolve_episodes_priorities(tmp_path):
    from lerobot_safety.data.splits import save_splits

    avail = range(20)
    assert resolve_episodes(avail)[0] == list(range(20))
    assert resolve_episodes(avail, episodes=[3, 1, 3])[0] == [1, 3]
    # explicitly given episodes are named in the description the reports print
    assert resolve_episodes(avail, episodes=[7, 0, 1, 2, 5, 8])[1] == "6 given episodes (0-2, 5, 7-8)"
    assert resolve_episodes(avail, episodes=[4])[1] == "1 given episode (4)"
    path = save_splits({"train": list(range(15)), "test": [15, 16, 19]}, tmp_path / "s.json")
    assert resolve_episodes(avail, splits_file=path)[0] == [15, 16, 19]
    assert resolve_episodes(avail, held_out=[[1, 2, 3], [2, 3, 4]])[0] == [2, 3]
    with pytest.raises(ValueError, match="share no held-out"):
        resolve_episodes(avail, held_out=[[1], [2]])
    with pytest.raises(ValueError, match="no split 'val'"):
        resolve_episodes(avail, splits_file=path, split="val")


# --------------------------------------------------------------------------------------------------
# rollout
# --------------------------------------------------------------------------------------------------
def test_make_windows_stay_inside_episodes(small_frames):
    lengths = {e: b - a for e, (a, b) in small_frames.episode_slices().items()}
    for length, stride in ((19, 1), (5, 3)):
        w = make_windows(small_frames, length, stride)
        expected = sum(len(range(0, n - length + 1, stride)) for n in lengths.values())
        assert w.shape == (expected, length)
        ep = small_frames.episode_index[w]
        assert (ep == ep[:, :1]).all()
        assert (np.diff(small_frames.frame_index[w], axis=1) == 1).all()
        assert (small_frames.frame_index[w[:, 0]] % stride == 0).all()
    assert make_windows(small_frames, 1000).shape == (0, 1000)


def test_disagreement_restriction_by_hand():
    a = np.array([[0, 1, 1, 0], [1, 0, 0, 0]], bool)
    b = np.array([[0, 0, 1, 1], [1, 1, 0, 0]], bool)
    t = np.array([[0, 1, 0, 1], [1, 0, 0, 1]], bool)
    mask, tables = disagreement_confusions({"A": a, "B": b}, t)
    np.testing.assert_array_equal(mask, [[False, True, False, True], [False, True, False, False]])
    # disagreeing samples: (A, B, truth) = (1, 0, 1), (0, 1, 1), (0, 1, 0)
    ta, tb = tables["A"], tables["B"]
    assert ta.n == tb.n == 3
    assert (ta.ts, ta.fs, ta.fu, ta.tu) == pytest.approx((1 / 3, 1 / 3, 0.0, 1 / 3))
    assert (tb.ts, tb.fs, tb.fu, tb.tu) == pytest.approx((0.0, 1 / 3, 1 / 3, 1 / 3))
    assert ta.f1 == pytest.approx(2 * 1 / (2 * 1 + 1 + 0))  # safe positive: TP=1, FP(FS)=1, FN(FU)=0
    assert tb.f1 == pytest.approx(0.0)
    mask, tables = disagreement_confusions({"A": a, "B": a.copy()}, t)
    assert not mask.any() and tables == {"A": None, "B": None}
    with pytest.raises(ValueError, match="exactly two"):
        disagreement_confusions({"A": a}, t)
    with pytest.raises(ValueError, match="shape"):
        disagreement_confusions({"A": a, "B": b[:, :3]}, t)


def test_imagination_is_aligned_with_filtering(small_frames, two_models):
    """Imagining one step from the posterior at t under a_t must give the prior that filtering the whole
    window computes at t+1 (same h, same prior mean): checks the action / label alignment."""
    wm = two_models[1]
    history, horizon = 3, 4
    windows = make_windows(small_frames, history + horizon, stride=5)[:20]
    roll = filter_and_imagine(wm, small_frames, windows, history, horizon, batch_size=8, progress=False)
    assert roll["margin"].shape == roll["pred_unsafe"].shape == roll["true_unsafe"].shape == (20, horizon)
    np.testing.assert_array_equal(roll["true_unsafe"], small_frames.unsafe[windows[:, history:]])
    np.testing.assert_array_equal(roll["pred_unsafe"], roll["margin"] < 0)
    with torch.no_grad():
        obs, actions = model_inputs(wm, small_frames, windows)
        _, prior = wm.model.rssm.observe(obs, actions, sample=False)
        ref = wm.model.rssm.margin(wm.model.rssm.features(prior))[:, history].numpy()
    np.testing.assert_allclose(roll["margin"][:, 0], ref, rtol=1e-4, atol=1e-5)
    # latent-state check: the posterior after the window's last frame vs that frame's label
    lat = latent_state_predictions(wm, small_frames, windows[:, :5], batch_size=7, progress=False)
    assert lat["pred_unsafe"].shape == (20,)
    np.testing.assert_array_equal(lat["true_unsafe"], small_frames.unsafe[windows[:, 4]])


def test_diagnose_rollout_two_models(small_dataset, small_frames, two_models, held_out, tmp_path):
    out = tmp_path / "roll"
    res = diagnose_rollout(small_dataset, two_models, out, history=3, horizon=16, n_strips=1, progress=False)
    assert res["episodes"] == held_out
    frames = load_safety_frames(small_dataset, episodes=held_out, progress=False)
    windows = make_windows(frames, 19)
    lat_windows = make_windows(frames, 5)
    assert res["n_windows"] == len(windows) > 0
    preds = {}
    for wm in two_models:
        entry = res["models"][wm.name]
        ol = entry["open_loop"]
        assert ol["n"] == len(windows) * 16
        assert ol["ts"] + ol["fs"] + ol["fu"] + ol["tu"] == pytest.approx(1.0)
        lat = entry["latent_state"]
        assert lat["n"] == len(lat_windows)
        assert lat["ts"] + lat["fs"] + lat["fu"] + lat["tu"] == pytest.approx(1.0)
        assert len(entry["per_step"]) == 16
        # the JSON table is the confusion of the direct API's predictions
        roll = filter_and_imagine(wm, frames, windows, 3, 16, progress=False)
        direct = safety_confusion(roll["pred_unsafe"], roll["true_unsafe"]).to_dict()
        for k in ("ts", "fs", "fu", "tu", "n"):
            assert ol[k] == pytest.approx(direct[k])
        preds[wm.name] = roll["pred_unsafe"]
        truth = roll["true_unsafe"]
    n_dis = int((preds["rgb"] != preds["rgb+ir"]).sum())
    dis = res["disagreement"]
    assert dis["n"] == n_dis and dis["fraction"] == pytest.approx(n_dis / truth.size)
    if n_dis:
        for name, table in dis["tables"].items():
            assert table["n"] == n_dis
            assert table["ts"] + table["fs"] + table["fu"] + table["tu"] == pytest.approx(1.0)
            # on disagreeing samples one model is right exactly where the other is wrong
        acc = {k: v["ts"] + v["tu"] for k, v in dis["tables"].items()}
        assert sum(acc.values()) == pytest.approx(1.0)
    md = (out / "rollout.md").read_text()
    for name in ("rgb", "rgb+ir"):
        assert f"| {name} | {res['models'][name]['open_loop']['ts']:.3f} |" in md
    assert "disagree" in md and "Latent-state check" in md
    assert _is_png(out / "rollout_per_step.png")
    strips = sorted(p.name for p in out.glob("strip_*.png"))
    # one strip per model and image reconstruction target: rgb (1 target) + rgb+ir (2 targets)
    assert strips == ["strip_rgb+ir_ir_0.png", "strip_rgb+ir_rgb_0.png", "strip_rgb_rgb_0.png"]
    assert all(_is_png(out / s) for s in strips)
    assert set(res["plots"]) == {"rollout_per_step.png", *strips}
    json.loads((out / "rollout.json").read_text())  # strict JSON (NaN written as null)


def test_rollout_checkpoint_cli(small_dataset, tmp_path):
    """A real `safety_rssm` checkpoint (policy + preprocessor) through `diagnose rollout` on its own
    held-out episodes; actions are standardised by the checkpoint's preprocessor."""
    from lerobot.configs import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.feature_utils import dataset_to_policy_features

    from lerobot_safety.policies.safety_rssm.configuration_safety_rssm import SafetyRSSMConfig
    from lerobot_safety.policies.safety_rssm.modeling_safety_rssm import SafetyRSSMPolicy
    from lerobot_safety.policies.safety_rssm.processor_safety_rssm import make_safety_rssm_pre_post_processors

    ds = LeRobotDataset("local/tu40", root=small_dataset)
    feats = dataset_to_policy_features(ds.meta.features)
    cfg = SafetyRSSMConfig(
        input_features={k: v for k, v in feats.items() if v.type is not FeatureType.ACTION},
        output_features={k: v for k, v in feats.items() if v.type is FeatureType.ACTION},
        input_modalities=["rgb"], reconstruction_targets=["rgb", "ir"], image_size=16, cnn_depth=4,
        cnn_multipliers=[1, 2], mlp_layers=1, mlp_units=32, deter=32, stoch=8, hidden=32, margin_units=32,
        seq_len=8, val_fraction=0.2, device="cpu")
    policy = SafetyRSSMPolicy(cfg, dataset_stats=ds.meta.stats, dataset_meta=ds.meta)
    ckpt = tmp_path / "rgb_mm" / "checkpoints" / "last" / "pretrained_model"
    policy.save_pretrained(ckpt)
    pre, post = make_safety_rssm_pre_post_processors(cfg, ds.meta.stats)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)

    wm = load_world_model(ckpt)
    assert wm.name == "rgb_mm" and wm.held_out_episodes == policy.config.val_episodes and len(wm.held_out_episodes) == 8
    frames = load_safety_frames(small_dataset, episodes=wm.held_out_episodes, modalities=["rgb"], progress=False)
    _, actions = model_inputs(wm, frames, np.arange(5))
    mean, std = (torch.as_tensor(ds.meta.stats["action"][k], dtype=torch.float32) for k in ("mean", "std"))
    torch.testing.assert_close(actions, (torch.from_numpy(frames.action[:5]) - mean) / (std + 1e-8))

    out = tmp_path / "roll_cli"
    assert run_cli(["diagnose", "rollout", "--dataset", str(small_dataset), "--world-model", str(ckpt),
                    "--history", "3", "--horizon", "8", "--strips", "1", "--max-windows", "7", "--no-progress",
                    "--out", str(out)]) == 0
    res = json.loads((out / "rollout.json").read_text())
    assert res["episodes"] == wm.held_out_episodes and res["disagreement"] is None
    assert res["n_windows"] == 7 < res["n_windows_available"] == len(make_windows(frames, 11))
    ol = res["models"]["rgb_mm"]["open_loop"]
    assert ol["n"] == 7 * 8
    assert ol["ts"] + ol["fs"] + ol["fu"] + ol["tu"] == pytest.approx(1.0)
    # RGB-MM: the RGB-only encoder still decodes both targets -> one strip per target
    assert sorted(p.name for p in out.glob("strip_*.png")) == ["strip_rgb_mm_ir_0.png", "strip_rgb_mm_rgb_0.png"]
    # a checkpoint whose weights do not match its config (e.g. another model version) -> clear error
    import shutil

    from safetensors.torch import load_file, save_file

    from lerobot_safety.checkpoints import write_weights_manifest

    broken = tmp_path / "broken"
    shutil.copytree(ckpt, broken)
    state = load_file(broken / "model.safetensors")
    save_file({k: v for k, v in state.items() if "margin_head" not in k}, broken / "model.safetensors")
    write_weights_manifest(broken)  # checksummed as it is now: the key check is what refuses it
    with pytest.raises(ValueError, match="cannot load the world model.*margin_head"):
        load_world_model(broken)
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_world_model(tmp_path)
    with pytest.raises(ValueError, match="once or twice"):
        run_cli(["diagnose", "rollout", "--dataset", str(small_dataset), "--out", str(out),
                 "--world-model", str(ckpt), "--world-model", str(ckpt), "--world-model", str(ckpt)])


def test_observability_frame_stride_keeps_every_kth_frame_of_each_trajectory():
    from lerobot_safety.diagnostics.observability import _every_kth_frame

    # two trajectories of 5 and 3 frames; every per-frame array must be subsampled alike
    ep = np.array([4, 4, 4, 4, 4, 9, 9, 9])
    fi = np.array([0, 1, 2, 3, 4, 0, 1, 2])
    frames = SafetyFrames(episode_index=ep, frame_index=fi, unsafe=fi == 2, action=np.arange(16.0).reshape(8, 2),
                          state=None, images={"rgb": np.arange(8, dtype=np.uint8).reshape(8, 1, 1, 1)})
    sub = _every_kth_frame(frames, 2)
    assert sub.episode_index.tolist() == [4, 4, 4, 9, 9] and sub.frame_index.tolist() == [0, 2, 4, 0, 2]
    assert sub.unsafe.tolist() == [False, True, False, False, True]
    assert sub.action[:, 0].tolist() == [0.0, 4.0, 8.0, 10.0, 14.0]
    assert sub.images["rgb"].reshape(-1).tolist() == [0, 2, 4, 5, 7] and sub.state is None
    assert len(_every_kth_frame(frames, 1)) == 8
