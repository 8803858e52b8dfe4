"""Unit tests of the RSSM world model (``lerobot_safety.world_models.rssm``) and its ``safety_rssm`` policy.

Tiny sizes (16x16 images, widths <= 32) on synthetic batches laid out like ``lerobot-train`` batches.
"""

from __future__ import annotations

import json
from typing import ClassVar

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE
from safetensors.torch import load_file, save_file

from lerobot_safety.checkpoints import write_weights_manifest
from lerobot_safety.policies.safety_rssm.configuration_safety_rssm import SafetyRSSMConfig
from lerobot_safety.policies.safety_rssm.modeling_safety_rssm import (
    CheckpointMismatchError,
    SafetyRSSMPolicy,
    WorldModelIsNotAPolicyError,
)
from lerobot_safety.policies.safety_rssm.processor_safety_rssm import make_safety_rssm_pre_post_processors
from lerobot_safety.world_models import RSSM, LatentState, RSSMConfig, diag_gaussian_kl, hinge_margin_loss

RGB, IR, FAIL = "observation.images.rgb", "observation.images.ir", "observation.failure"
TERM = "observation.terminal"
SIZE, B, T = 16, 4, 6
VARIANTS = {"rgb": (["rgb"], ["rgb"]), "mm": (["rgb", "ir"], ["rgb", "ir"]), "rgb_mm": (["rgb"], ["rgb", "ir"])}


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """Small CPU kernels are fastest (and immune to a busy machine) on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def dataset_features() -> dict[str, PolicyFeature]:
    """What LeRobot puts in ``input_features`` for a safety dataset: every ``observation.*`` key."""
    img = PolicyFeature(type=FeatureType.VISUAL, shape=(3, SIZE, SIZE))
    return {
        RGB: img,
        IR: img,
        OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(4,)),
        OBS_ENV_STATE: PolicyFeature(type=FeatureType.ENV, shape=(1,)),
        FAIL: PolicyFeature(type=FeatureType.STATE, shape=(1,)),
    }


def make_config(variant: str = "rgb_mm", **overrides) -> SafetyRSSMConfig:
    inputs, targets = VARIANTS[variant]
    kwargs = {
        "device": "cpu", "push_to_hub": False, "input_modalities": inputs, "reconstruction_targets": targets,
        "image_size": SIZE, "seq_len": T, "cnn_depth": 4, "cnn_multipliers": [1, 2], "mlp_layers": 1,
        "mlp_units": 16, "deter": 16, "stoch": 8, "hidden": 16, "margin_units": 8, "val_fraction": 0.0,
        "input_features": dataset_features(),
        "output_features": {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,))},
    }
    kwargs.update(overrides)
    return SafetyRSSMConfig(**kwargs)


def make_batch(seed: int = 0, batch: int = B, steps: int = T, episodes: list[int] | None = None,
               ended: bool = False) -> dict:
    """A preprocessed lerobot-train batch: [B, T] windows, pad flags, labels and episode indices.

    ``ended``: with ``observation.terminal``, the episode of the last window (which runs past its end) was
    terminated by the env: its pad frames hold the last frame's flag, 1, as LeRobot pads them."""
    g = torch.Generator().manual_seed(seed)
    failure = (torch.rand(batch, steps, 1, generator=g) < 0.3).float()
    failure[0, :, 0] = torch.tensor([0, 1] * (steps // 2), dtype=torch.float32)  # both classes present
    pad = torch.zeros(batch, steps, dtype=torch.bool)
    pad[-1, steps - 2 :] = True  # the last window runs past its episode's end
    out = {
        RGB: torch.rand(batch, steps, 3, SIZE, SIZE, generator=g),
        IR: torch.rand(batch, steps, 3, SIZE, SIZE, generator=g),
        OBS_STATE: torch.randn(batch, steps, 4, generator=g),
        OBS_ENV_STATE: torch.rand(batch, steps, 1, generator=g),
        FAIL: failure,
        ACTION: torch.randn(batch, steps, 2, generator=g),
        "episode_index": torch.tensor(episodes if episodes is not None else list(range(batch))),
    }
    if ended:
        out[TERM] = torch.zeros(batch, steps, 1)
        out[TERM][-1, steps - 3 :] = 1.0  # the last real frame and, padded with it, the frames after it
    for key in (RGB, IR, OBS_STATE, OBS_ENV_STATE, FAIL, ACTION, *([TERM] if ended else [])):
        out[f"{key}_is_pad"] = pad
    return out


def tiny_rssm(**overrides) -> RSSM:
    kwargs = {"action_dim": 2, "image_shapes": {"rgb": (3, SIZE, SIZE), "ir": (3, SIZE, SIZE)},
              "vector_dims": {"state": 4}, "input_modalities": ("rgb",), "reconstruction_targets": ("rgb", "ir"),
              "cnn_depth": 4, "cnn_multipliers": (1, 2), "mlp_layers": 1, "mlp_units": 16, "deter": 16,
              "stoch": 8, "hidden": 16, "margin_units": 8}
    kwargs.update(overrides)
    return RSSM(RSSMConfig(**kwargs))


# ------------------------------------------------------------------------------------------ training
@pytest.mark.parametrize(
    "variant,overrides",
    [("rgb", {}), ("mm", {}), ("rgb_mm", {}),
     ("rgb_mm", {"use_state": True, "reconstruction_targets": ["rgb", "ir", "state"]}),
     ("mm", {"margin_input": "stoch"}), ("mm", {"cnn_intensity_skip": True}), ("mm", {"continue_head": True})],
)
def test_one_training_step_changes_every_parameter(variant, overrides):
    torch.manual_seed(0)
    config = make_config(variant, **overrides)
    policy = SafetyRSSMPolicy(config)
    policy.train()
    # exactly what lerobot-train does: the config's optimizer preset over get_optim_params()
    optimizer = config.get_optimizer_preset().build(policy.get_optim_params())
    groups = {id(p): g["lr"] for g in optimizer.param_groups for p in g["params"]}
    for p in policy.model.margin_head.parameters():
        assert groups[id(p)] == config.margin_lr
    n_trainable = sum(1 for p in policy.parameters() if p.requires_grad)
    assert len(groups) == n_trainable, "every trainable parameter must be in exactly one param group"

    before = {n: p.detach().clone() for n, p in policy.named_parameters()}
    loss, log = policy.forward(make_batch(ended=config.continue_head))
    assert log["kl"] > config.free_nats, "precondition: the KL exceeds the free bits, so the prior gets gradients"
    loss.backward()
    no_grad = [n for n, p in policy.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not no_grad, f"parameters without gradient: {no_grad}"
    optimizer.step()
    unchanged = [n for n, p in policy.named_parameters() if torch.equal(p.detach(), before[n])]
    assert not unchanged, f"parameters not updated by one training step: {unchanged}"
    assert any(n.startswith("model.margin_head.") for n in before)


def test_stoch_margin_input_reads_only_the_stochastic_state():
    torch.manual_seed(0)
    model = tiny_rssm(margin_input="stoch").eval()
    assert model.margin_head[0].in_features == 8  # stoch, not deter + stoch
    feat = torch.randn(5, 16 + 8)
    other = feat.clone()
    other[:, :16] = torch.randn(5, 16)  # a different deterministic state, same z
    assert torch.equal(model.margin(feat), model.margin(other))
    other[:, 16:] += 1.0
    assert not torch.allclose(model.margin(feat), model.margin(other))
    with pytest.raises(ValueError, match="margin_input"):
        tiny_rssm(margin_input="deter")


def test_intensity_skip_appends_each_channels_max_and_mean_of_the_normalised_image():
    torch.manual_seed(0)
    model = tiny_rssm(input_modalities=("rgb", "ir"), cnn_intensity_skip=True).eval()
    plain = tiny_rssm(input_modalities=("rgb", "ir")).eval()
    assert model.embed_dim == plain.embed_dim + 2 * (3 + 3)  # max and mean of 3 channels, per modality
    model.set_image_normalization("ir", [0.2, 0.2, 0.2], [0.5, 0.5, 0.5])
    ir = torch.full((2, 3, SIZE, SIZE), 0.1)
    ir[0, :, 3, 4] = 0.9  # one hot pixel in the first frame; the second frame stays uniform
    with torch.no_grad():
        emb = model.encode_modality("ir", ir)
    assert emb.shape == (2, 16 + 6)
    # by hand: normalised background (0.1 - 0.2) / 0.5 = -0.2, hot pixel (0.9 - 0.2) / 0.5 = 1.4
    n = SIZE * SIZE
    expected = torch.tensor([[1.4] * 3 + [(-0.2 * (n - 1) + 1.4) / n] * 3, [-0.2] * 3 + [-0.2] * 3])
    torch.testing.assert_close(emb[:, 16:], expected)
    # the skip reaches the posterior: a brighter hot pixel moves the posterior mean
    obs = {"rgb": torch.rand(1, 1, 3, SIZE, SIZE), "ir": ir[:1, None]}
    brighter = {"rgb": obs["rgb"], "ir": ir[:1, None].clone()}
    brighter["ir"][..., 3, 4] = 1.0
    with torch.no_grad():
        a = model.observe(obs, torch.zeros(1, 1, 2), sample=False)[0].mean
        b = model.observe(brighter, torch.zeros(1, 1, 2), sample=False)[0].mean
    assert not torch.allclose(a, b)


def test_losses_match_independent_formulas():
    mq, sq, mp, sp = torch.randn(5, 3), torch.rand(5, 3) + 0.1, torch.randn(5, 3), torch.rand(5, 3) + 0.1
    expected = torch.distributions.kl_divergence(torch.distributions.Normal(mq, sq), torch.distributions.Normal(mp, sp)).sum(-1)
    torch.testing.assert_close(diag_gaussian_kl(mq, sq, mp, sp), expected)
    # hinge, delta = 1: safe l = [2, 0.5, -1] -> relu(1 - l) = [0, .5, 2], mean 2.5/3; unsafe l = [-3, 0] -> [0, 1], mean .5
    margin = torch.tensor([[2.0, 0.5, -1.0, -3.0, 0.0, 7.0]])
    unsafe = torch.tensor([[False, False, False, True, True, True]])
    mask = torch.tensor([[True, True, True, True, True, False]])  # the last frame is padding
    assert hinge_margin_loss(margin, unsafe, mask, 1.0).item() == pytest.approx(2.5 / 3 + 0.5)
    # a class absent from the batch contributes 0
    assert hinge_margin_loss(margin[:, :3], unsafe[:, :3], mask[:, :3], 1.0).item() == pytest.approx(2.5 / 3)


def test_overshooting_margins_are_the_margins_of_open_loop_imagination_from_every_start():
    """Entry ``[b, t, k-1]`` is the margin after imagining k steps from the posterior at t under a_t .. a_{t+k-1}
    (one call of ``imagine`` per start, worked out here), labelled by frame t+k; past the window, a pad frame or
    an episode start in between, it does not count. The loss adds margin_scale * overshoot_scale * its hinge."""
    torch.manual_seed(0)
    model = tiny_rssm(margin_overshoot=3, margin_scale=2.0, overshoot_scale=0.5).eval()
    batch = make_batch()
    obs, actions = {"rgb": batch[RGB], "ir": batch[IR]}, batch[ACTION]
    unsafe = batch[FAIL][..., 0] > 0.5
    valid = ~batch[f"{RGB}_is_pad"]
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[1, 3] = True  # a second episode starts at frame 3 of window 1
    with torch.no_grad():
        post, _ = model.observe(obs, actions, is_first=is_first, sample=False)
        margin, labels, counts = model.overshoot_margins(post, actions, unsafe, valid, is_first, sample=False)
    assert margin.shape == labels.shape == counts.shape == (B, T - 1, 3)
    kl_terms = []  # KL[q_{t+k} || p_{t+k|t}] of the counted entries, from torch.distributions
    for b in range(B):
        for t in range(T - 1):
            start = post.map(lambda x, b=b, t=t: x[b : b + 1, t])
            for k in range(1, 4):
                if t + k >= T:
                    assert not counts[b, t, k - 1]
                    continue
                with torch.no_grad():
                    imagined = model.imagine(start, actions[b : b + 1, t : t + k], sample=False)
                expected = model.margin(model.features(imagined))[0, -1]
                torch.testing.assert_close(margin[b, t, k - 1], expected)
                assert labels[b, t, k - 1] == unsafe[b, t + k]
                crosses_episode = b == 1 and t < 3 <= t + k
                assert counts[b, t, k - 1] == (bool(valid[b, t] and valid[b, t + k]) and not crosses_episode)
                if counts[b, t, k - 1]:
                    q = torch.distributions.Normal(post.mean[b, t + k], post.std[b, t + k])
                    p = torch.distributions.Normal(imagined.mean[0, -1], imagined.std[0, -1])
                    kl_terms.append(torch.distributions.kl_divergence(q, p).sum().clamp_min(model.config.free_nats))
    assert counts.sum() > 0 and not counts[B - 1, T - 3 :].any()  # the last window's pad frames never count
    # the loss term, against the hinge on these margins
    plain = model.loss(obs, actions, batch[FAIL][..., 0], valid, is_first=is_first, sample=False)
    with_os = plain.metrics["overshoot_loss"]
    expected = hinge_margin_loss(margin, labels, counts, model.config.margin_delta)
    torch.testing.assert_close(with_os, expected)
    model.config.margin_overshoot = 0
    off = model.loss(obs, actions, batch[FAIL][..., 0], valid, is_first=is_first, sample=False)
    assert "overshoot_loss" not in off.metrics
    torch.testing.assert_close(plain.loss - off.loss, 2.0 * 0.5 * expected)
    # latent overshooting: + kl_overshoot_scale * the mean free-bits KL of the counted entries
    model.config.margin_overshoot, model.config.kl_overshoot_scale = 3, 0.25
    with_kl = model.loss(obs, actions, batch[FAIL][..., 0], valid, is_first=is_first, sample=False)
    torch.testing.assert_close(with_kl.metrics["kl_overshoot"], torch.stack(kl_terms).mean())
    torch.testing.assert_close(with_kl.loss - plain.loss, 0.25 * torch.stack(kl_terms).mean())


def test_free_bits_and_stop_gradients():
    """KL terms are clipped at free_nats; dyn trains only the prior, rep only the posterior side."""
    torch.manual_seed(0)
    model = tiny_rssm(free_nats=1e6, recon_scale=0.0, margin_scale=0.0)  # everything clipped: no gradient at all
    batch = make_batch()
    obs = {"rgb": batch[RGB], "ir": batch[IR]}
    model.loss(obs, batch[ACTION], batch[FAIL][..., 0]).loss.backward()
    assert all(p.grad is None or not torch.any(p.grad != 0) for p in model.parameters())
    # On a single step (h_0 does not depend on any observation) the stop-gradients separate the terms:
    # L_dyn = KL[sg(q) || p] trains the prior only, L_rep = KL[q || sg(p)] the encoder / posterior only.
    first = {k: v[:, :1] for k, v in obs.items()}

    def grads(**scales) -> tuple[bool, bool, bool]:
        model = tiny_rssm(free_nats=0.0, recon_scale=0.0, margin_scale=0.0, **scales)
        model.loss(first, batch[ACTION][:, :1], batch[FAIL][:, :1, 0]).loss.backward()
        nonzero = lambda params: any(p.grad is not None and torch.any(p.grad != 0) for p in params)
        return (nonzero(model.prior_net.parameters()), nonzero(model.encoders.parameters()),
                nonzero(model.posterior_net.parameters()))

    assert grads(kl_rep_scale=0.0) == (True, False, False)
    assert grads(kl_dyn_scale=0.0) == (False, True, True)


def test_validation_episodes_and_pad_frames_are_excluded_from_the_loss():
    torch.manual_seed(0)
    policy = SafetyRSSMPolicy(make_config("mm", val_episodes=[7]))
    policy.eval()
    batch = make_batch(episodes=[0, 7, 2, 3])
    loss, log = policy.forward(batch)
    assert {"val_loss", "val_margin_acc", "val_recon_rgb", "val_recon_ir", "val_kl"} <= set(log)
    # perturbing the validation window or padded frames leaves the training loss unchanged
    other = {k: v.clone() for k, v in batch.items()}
    other[RGB][1] = torch.rand_like(other[RGB][1])
    other[FAIL][1] = 1.0 - other[FAIL][1]
    other[RGB][-1, -2:] = torch.rand_like(other[RGB][-1, -2:])
    other[IR][-1, -2:] = 0.0
    other[FAIL][-1, -2:] = 1.0 - other[FAIL][-1, -2:]
    loss_other, log_other = policy.forward(other)
    assert loss_other.item() == pytest.approx(loss.item(), rel=1e-6)
    assert log_other["val_loss"] != pytest.approx(log["val_loss"])  # ... while the validation metric sees it
    # the training loss equals the core loss on the training windows alone
    rows = torch.tensor([0, 2, 3])
    obs = {"rgb": batch[RGB][rows], "ir": batch[IR][rows]}
    valid = ~batch[f"{RGB}_is_pad"][rows]
    expected = policy.model.loss(obs, batch[ACTION][rows], batch[FAIL][rows, :, 0], valid).loss
    assert loss.item() == pytest.approx(expected.item(), rel=1e-6)
    # a batch of validation windows only still yields a differentiable (zero) loss
    loss_val, log_val = policy.forward(make_batch(episodes=[7, 7, 7, 7]))
    assert loss_val.item() == 0.0 and loss_val.requires_grad and "val_loss" in log_val


def test_val_episodes_are_resolved_by_trajectory_and_kept():
    class Meta:
        total_episodes = 20
        features: ClassVar[dict] = {FAIL: {"shape": (1,)}}

    config = make_config("rgb", val_fraction=0.25, split_seed=3)
    policy = SafetyRSSMPolicy(config, dataset_meta=Meta())
    from lerobot_safety.data.splits import split_episodes

    expected = split_episodes(range(20), {"train": 0.75, "val": 0.25}, seed=3)["val"]
    assert config.val_episodes == expected and len(expected) == 5
    assert policy._val_episodes.tolist() == expected
    # a reloaded config (resume) keeps its split even if the dataset grew
    Meta.total_episodes = 40
    again = SafetyRSSMPolicy(config, dataset_meta=Meta())
    assert again.config.val_episodes == expected


# ------------------------------------------------------------------------------------- RGB-MM
def test_rgb_mm_latent_does_not_depend_on_ir_but_ir_reconstruction_is_trained():
    torch.manual_seed(0)
    policy = SafetyRSSMPolicy(make_config("rgb_mm"))
    model = policy.model
    assert set(model.encoders) == {"rgb"} and set(model.decoders) == {"rgb", "ir"}
    batch = make_batch()
    perturbed = dict(batch, **{IR: torch.rand_like(batch[IR]) * 0.0 + 1.0})
    for train_mode in (False, True):
        policy.train(train_mode)
        outs = []
        for b in (batch, perturbed):
            torch.manual_seed(1)  # same posterior samples in training mode
            post, prior = model.observe(policy.observations(b), b[ACTION])
            feat = model.features(post)
            outs.append((post, prior, feat, model.margin(feat)))
        (post_a, prior_a, feat_a, l_a), (post_b, prior_b, feat_b, l_b) = outs
        for x, y in zip([*post_a, *prior_a, feat_a, l_a], [*post_b, *prior_b, feat_b, l_b], strict=True):
            assert torch.equal(x, y)
    # the IR reconstruction is part of the objective and trains the IR decoder
    policy.train()
    loss, log = policy.forward(batch)
    assert log["recon_ir"] > 0
    loss.backward()
    ir_grads = [p.grad for p in model.decoders["ir"].parameters()]
    assert all(g is not None and torch.any(g != 0) for g in ir_grads)
    # ... and the IR error changes the loss (it is not silently dropped)
    _, log_b = policy.forward(perturbed)
    assert log_b["recon_ir"] != pytest.approx(log["recon_ir"])


def test_mm_latent_does_depend_on_ir():
    """Control for the test above: with IR as an input the same perturbation changes the latent."""
    torch.manual_seed(0)
    policy = SafetyRSSMPolicy(make_config("mm")).eval()
    batch = make_batch()
    perturbed = dict(batch, **{IR: torch.ones_like(batch[IR])})
    post_a, _ = policy.model.observe(policy.observations(batch), batch[ACTION])
    post_b, _ = policy.model.observe(policy.observations(perturbed), batch[ACTION])
    assert not torch.allclose(post_a.stoch, post_b.stoch)


# --------------------------------------------------------------------------------- batched API
def test_batched_api_shapes_and_consistency():
    torch.manual_seed(0)
    model = tiny_rssm(input_modalities=("rgb", "state"), reconstruction_targets=("rgb", "ir", "state")).eval()
    cfg = model.config
    batch = make_batch()
    obs = {"rgb": batch[RGB], "ir": batch[IR], "state": batch[OBS_STATE]}
    actions = batch[ACTION]
    post, prior = model.observe(obs, actions)
    for state in (post, prior):
        assert state.deter.shape == (B, T, cfg.deter)
        assert state.stoch.shape == state.mean.shape == state.std.shape == (B, T, cfg.stoch)
        assert torch.all(state.std >= cfg.min_std)
    feat = model.features(post)
    assert feat.shape == (B, T, cfg.deter + cfg.stoch)
    assert model.margin(feat).shape == (B, T)
    rec = model.decode(feat)
    assert rec["rgb"].shape == (B, T, 3, SIZE, SIZE) and rec["state"].shape == (B, T, 4)
    # decode maps back to pixel units: normalised = pixel - 0.5 (fixed normalisation)
    torch.testing.assert_close(model.decode(feat, normalized=True)["ir"] + 0.5, rec["ir"])
    # the first step sees no previous action: a_{-1} = 0 whatever actions[:, -1] is
    post2, _ = model.observe(obs, torch.cat([actions[:, :-1], torch.randn(B, 1, 2) * 100], 1))
    torch.testing.assert_close(post2.deter, post.deter)

    # online filtering step by step reproduces the batched filtering exactly
    state, prev = None, None
    for t in range(T):
        state, prior_t = model.filter_step(state, {k: v[:, t] for k, v in obs.items()}, prev)
        prev = actions[:, t]
        torch.testing.assert_close(state.stoch, post.stoch[:, t])
        torch.testing.assert_close(prior_t.mean, prior.mean[:, t])
    # is_first resets the recurrence: filtering [o_0..o_5] with a reset at t=3 == filtering [o_3..o_5]
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 3] = True
    post_r, _ = model.observe(obs, actions, is_first=is_first)
    post_tail, _ = model.observe({k: v[:, 3:] for k, v in obs.items()}, actions[:, 3:])
    torch.testing.assert_close(post_r.deter[:, 3:], post_tail.deter)

    # imagination from every filtered state at once
    start = post.flatten()
    horizon = 5
    imag = model.imagine(start, torch.randn(B * T, horizon, 2))
    assert imag.deter.shape == (B * T, horizon, cfg.deter) and imag.stoch.shape == (B * T, horizon, cfg.stoch)
    # the first imagined state equals the filter's prior for the next frame under the same action
    last = post.map(lambda x: x[:, 2])
    step1 = model.imagine(last, actions[:, 2:3])
    torch.testing.assert_close(step1.mean[:, 0], prior.mean[:, 3])
    # a constant policy reproduces the open-loop rollout with constant actions
    const = torch.tensor([0.3, -0.2])
    states, acts = model.imagine_with_policy(start, lambda f: const.expand(f.shape[0], 2), horizon)
    open_loop = model.imagine(start, const.expand(B * T, horizon, 2).contiguous())
    assert acts.shape == (B * T, horizon, 2)
    torch.testing.assert_close(states.deter, open_loop.deter)
    assert isinstance(states, LatentState) and model.initial_state(3).deter.shape == (3, cfg.deter)


def test_shape_errors_are_clear():
    model = tiny_rssm()
    with pytest.raises(ValueError, match="rgb.*shape"):
        model.encode({"rgb": torch.rand(2, 3, 3, 8, 8)})
    with pytest.raises(KeyError, match="rgb"):
        model.encode({"ir": torch.rand(2, 3, 3, SIZE, SIZE)})
    with pytest.raises(ValueError, match="multiples"):
        RSSMConfig(action_dim=2, image_shapes={"rgb": (3, 20, 20)}, cnn_multipliers=(1, 2, 4))


# ----------------------------------------------------------------------------------- checkpoints
def test_save_load_identical_outputs(tmp_path):
    torch.manual_seed(0)
    stats = {RGB: {"mean": torch.tensor([0.2, 0.3, 0.4]).view(3, 1, 1), "std": torch.tensor([0.1, 0.2, 0.3]).view(3, 1, 1)},
             IR: {"mean": torch.full((3, 1, 1), 0.1), "std": torch.full((3, 1, 1), 0.05)}}
    policy = SafetyRSSMPolicy(make_config("rgb_mm", image_normalization="dataset_stats", val_episodes=[2]),
                              dataset_stats=stats)
    policy.train()
    optimizer = torch.optim.Adam(policy.parameters(), 1e-2)
    policy.forward(make_batch())[0].backward()
    optimizer.step()  # not the initialisation any more
    policy.eval()
    policy.save_pretrained(tmp_path)
    loaded = SafetyRSSMPolicy.from_pretrained(tmp_path)
    assert not loaded.training and loaded.config.val_episodes == [2]
    torch.testing.assert_close(loaded.model.normalizers["rgb"].std, stats[RGB]["std"])
    batch = make_batch(seed=5)
    for p in (policy, loaded):
        p.eval()
    outs = []
    for p in (policy, loaded):
        post, prior = p.model.observe(p.observations(batch), batch[ACTION])
        feat = p.model.features(post)
        imag = p.model.imagine(post.flatten(), torch.ones(B * T, 3, 2))
        outs.append([post.deter, post.stoch, prior.mean, p.model.margin(feat), *p.model.decode(feat).values(),
                     imag.deter, torch.tensor(list(p.forward(batch)[1].values()))])
    for x, y in zip(*outs, strict=True):
        assert torch.equal(x, y)


def test_loading_missing_or_mismatched_weights_raises(tmp_path):
    torch.manual_seed(0)
    SafetyRSSMPolicy(make_config("mm")).save_pretrained(tmp_path / "ok")
    SafetyRSSMPolicy.from_pretrained(tmp_path / "ok")  # the intact checkpoint loads
    weights = load_file(tmp_path / "ok" / "model.safetensors")

    def variant(name: str, state: dict) -> str:
        folder = tmp_path / name
        folder.mkdir()
        (folder / "config.json").write_text((tmp_path / "ok" / "config.json").read_text())
        save_file(state, folder / "model.safetensors")
        write_weights_manifest(folder)  # checksummed: the key and shape checks are what refuse these
        return folder

    missing = {k: v for k, v in weights.items() if not k.startswith("model.margin_head.0")}
    with pytest.raises(CheckpointMismatchError, match="missing.*margin_head"):
        SafetyRSSMPolicy.from_pretrained(variant("missing", missing))
    reshaped = dict(weights, **{"model.gru.weight_hh": torch.zeros(3, 3)})
    with pytest.raises(CheckpointMismatchError, match="shape mismatch.*gru.weight_hh"):
        SafetyRSSMPolicy.from_pretrained(variant("reshaped", reshaped))
    extra = dict(weights, **{"model.encoders.tactile.weight": torch.zeros(2)})
    with pytest.raises(CheckpointMismatchError, match="unexpected.*tactile"):
        SafetyRSSMPolicy.from_pretrained(variant("extra", extra))
    # a config that no longer matches the weights (e.g. edited sizes) is an error too
    folder = variant("edited", weights)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["deter"] = 32
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointMismatchError):
        SafetyRSSMPolicy.from_pretrained(folder)


def test_select_action_raises_a_clear_error():
    policy = SafetyRSSMPolicy(make_config("rgb"))
    for fn in (policy.select_action, policy.predict_action_chunk):
        with pytest.raises(WorldModelIsNotAPolicyError, match="shield|safety filter"):
            fn(make_batch())
    policy.reset()  # allowed: clears the online latent


def test_observe_step_keeps_the_latent_across_calls():
    torch.manual_seed(0)
    policy = SafetyRSSMPolicy(make_config("mm")).eval()
    batch = make_batch()
    post, _ = policy.model.observe(policy.observations(batch), batch[ACTION], sample=False)
    policy.reset()
    for t in range(3):
        latent = policy.observe_step({RGB: batch[RGB][:, t], IR: batch[IR][:, t]},
                                     None if t == 0 else batch[ACTION][:, t - 1])
    torch.testing.assert_close(latent.deter, post.deter[:, 2])
    policy.reset()
    again = policy.observe_step({RGB: batch[RGB][:, 0], IR: batch[IR][:, 0]}, batch[ACTION][:, 5])
    torch.testing.assert_close(again.deter, post.deter[:, 0])  # after reset the previous action is ignored


# ------------------------------------------------------------------------------------ config
def test_config_keeps_labels_and_privileged_keys_out_of_the_inputs():
    config = make_config("rgb", use_state=True)
    config.validate_features()
    assert set(config.input_features) == {RGB, OBS_STATE}
    assert FAIL not in config.input_features and OBS_ENV_STATE not in config.input_features
    assert config.reconstruction_features == {}
    mm = make_config("rgb_mm")
    mm.validate_features()
    assert set(mm.input_features) == {RGB} and set(mm.reconstruction_features) == {IR}
    assert mm.observation_delta_indices == mm.action_delta_indices == list(range(T))
    assert mm.reward_delta_indices is None


def test_config_errors_are_clear():
    with pytest.raises(ValueError, match="tactile.*not in the dataset.*\\['ir', 'rgb'\\]"):
        make_config("rgb", input_modalities=["tactile"]).validate_features()
    with pytest.raises(ValueError, match="32x32|image_size=16"):
        feats = dict(dataset_features(), **{RGB: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 32, 32))})
        make_config("rgb", input_features=feats).validate_features()
    with pytest.raises(ValueError, match="use_state"):
        make_config("rgb", input_modalities=["rgb", "state"])
    with pytest.raises(ValueError, match="image_normalization"):
        make_config("rgb", image_normalization="imagenet")
    with pytest.raises(ValueError, match="dataset_stats"):
        SafetyRSSMPolicy(make_config("rgb", image_normalization="dataset_stats"))

    class NoLabel:
        total_episodes = 10
        features: ClassVar[dict] = {RGB: {"shape": (SIZE, SIZE, 3)}}

    with pytest.raises(ValueError, match="safety label"):
        SafetyRSSMPolicy(make_config("rgb"), dataset_meta=NoLabel())


def test_preprocessor_normalises_state_and_action_but_never_the_label():
    config = make_config("rgb", use_state=True)
    stats = {OBS_STATE: {"mean": torch.full((4,), 2.0), "std": torch.full((4,), 4.0)},
             ACTION: {"mean": torch.tensor([1.0, -1.0]), "std": torch.tensor([2.0, 0.5])},
             FAIL: {"mean": torch.tensor([0.5]), "std": torch.tensor([0.25])},
             RGB: {"mean": torch.full((3, 1, 1), 0.5), "std": torch.full((3, 1, 1), 0.25)}}
    pre, post = make_safety_rssm_pre_post_processors(config, stats)
    batch = make_batch()
    out = pre({k: v.clone() for k, v in batch.items()})
    torch.testing.assert_close(out[OBS_STATE], (batch[OBS_STATE] - 2.0) / 4.0)
    torch.testing.assert_close(out[ACTION], (batch[ACTION] - torch.tensor([1.0, -1.0])) / torch.tensor([2.0, 0.5]))
    assert torch.equal(out[FAIL], batch[FAIL])  # the label passes untouched
    assert torch.equal(out[RGB], batch[RGB]) and torch.equal(out[IR], batch[IR])  # images: per modality in the model
    assert torch.equal(out["episode_index"], batch["episode_index"])
    assert torch.equal(out[f"{FAIL}_is_pad"], batch[f"{FAIL}_is_pad"])
    action = post(out[ACTION][:, 0])
    torch.testing.assert_close(action, batch[ACTION][:, 0])


# ------------------------------------------------------------------------------------ continuation head
def test_continuation_loss_by_hand_on_the_prior_imagined_from_the_last_real_frame():
    """c is trained on the prior features: 1 on real frames, 0 on the first frame past a terminated episode's end,
    each class's mean binary cross-entropy, summed; the later pad frames, and what the pad frames hold, never count."""
    torch.manual_seed(0)
    model = tiny_rssm(input_modalities=("rgb", "ir"), reconstruction_targets=("rgb", "ir"), continue_head=True,
                      continue_scale=2.0).eval()
    batch = make_batch(ended=True)
    obs, actions = {"rgb": batch[RGB], "ir": batch[IR]}, batch[ACTION]
    valid = ~batch[f"{RGB}_is_pad"]
    terminal = torch.zeros(B, T, dtype=torch.bool)
    terminal[-1, T - 2] = True  # the first pad frame of the last window
    res = model.loss(obs, actions, batch[FAIL][..., 0], valid, terminal=terminal)
    _, prior = model.observe(obs, actions, sample=False)
    x = model.continue_logit(model.features(prior))
    expected = torch.nn.functional.softplus(-x[valid]).mean() + torch.nn.functional.softplus(x[terminal]).mean()
    torch.testing.assert_close(res.metrics["continue_loss"], expected)
    # it enters the objective with weight continue_scale
    plain = tiny_rssm(input_modalities=("rgb", "ir"), reconstruction_targets=("rgb", "ir"))
    missing, unexpected = plain.load_state_dict(model.state_dict(), strict=False)
    assert not missing and all(k.startswith("continue_head.") for k in unexpected)
    base = plain.eval().loss(obs, actions, batch[FAIL][..., 0], valid)
    torch.testing.assert_close(res.loss, base.loss + 2.0 * expected)
    assert {"continue_acc", "continue_end_recall"} <= set(res.metrics)
    # the prior at the end is imagined from the last real frame: nothing the pad frames hold changes the loss
    other = {m: v.clone() for m, v in obs.items()}
    for v in other.values():
        v[-1, T - 2 :] = torch.rand_like(v[-1, T - 2 :])
    again = model.loss(other, actions, batch[FAIL][..., 0], valid, terminal=terminal)
    torch.testing.assert_close(again.loss, res.loss)


def test_continuation_head_is_optional_and_checked():
    torch.manual_seed(0)
    plain = tiny_rssm()
    torch.manual_seed(0)
    with_head = tiny_rssm(continue_head=True)
    # built last: a model without it keeps its parameters, names and initialisation
    shared = plain.state_dict()
    assert all(torch.equal(v, with_head.state_dict()[k]) for k, v in shared.items())
    assert set(with_head.state_dict()) - set(shared) == {k for k in with_head.state_dict() if k.startswith("continue_head.")}
    batch = make_batch(ended=True)
    obs = {"rgb": batch[RGB], "ir": batch[IR]}
    valid = ~batch[f"{RGB}_is_pad"]
    with pytest.raises(ValueError, match="terminal"):
        with_head.loss(obs, batch[ACTION], batch[FAIL][..., 0], valid)
    with pytest.raises(ValueError, match="both real"):
        with_head.loss(obs, batch[ACTION], batch[FAIL][..., 0], valid, terminal=valid.clone())
    with pytest.raises(ValueError, match="no continuation head"):
        plain.continue_logit(torch.zeros(2, 24))
    from lerobot_safety.world_models.rssm import RSSMWorldModel

    assert not RSSMWorldModel(plain).has_continuation and RSSMWorldModel(plain).continuation(torch.zeros(2, 24)) is None
    wm = RSSMWorldModel(with_head)
    p = wm.continuation(torch.randn(5, wm.latent_dim))
    assert wm.has_continuation and p.shape == (5,) and ((p > 0) & (p < 1)).all()
    with pytest.raises(ValueError, match="continue_scale"):
        tiny_rssm(continue_head=True, continue_scale=-1.0)


def test_policy_reads_the_episode_ends_from_the_terminal_label():
    torch.manual_seed(0)
    policy = SafetyRSSMPolicy(make_config("mm", continue_head=True)).eval()
    batch = make_batch(ended=True)
    _, log = policy.forward(batch)
    # the only end in the batch is the last window's first pad frame
    x = policy.model.continue_logit(policy.model.features(policy.model.observe(policy.observations(batch),
                                                                               batch[ACTION], sample=False)[1]))
    assert log["continue_end_recall"] == float(x[-1, T - 2] < 0)
    # the same windows from an episode cut by the time limit (padded with a last-frame flag of 0) have no end
    cut = dict(batch, **{TERM: torch.zeros_like(batch[TERM])})
    _, log_cut = policy.forward(cut)
    assert "continue_end_recall" not in log_cut and "continue_acc" in log_cut
    with pytest.raises(KeyError, match="observation.terminal"):
        policy.forward(make_batch())

    class Meta:
        total_episodes = 20
        features: ClassVar[dict] = {FAIL: {"shape": (1,)}}

    with pytest.raises(ValueError, match="--terminal"):
        SafetyRSSMPolicy(make_config("rgb", continue_head=True), dataset_meta=Meta())
    with pytest.raises(ValueError, match="terminal_key"):
        make_config("rgb", terminal_key="next.done")
