"""The DINO-WM-style ViT world model (:mod:`lerobot_safety.world_models.vit`) and its ``safety_vit_wm`` policy.

The synthetic token task (no images): a hidden bit ``b`` per episode ("full bottle") is carried only by
the tactile feature ``tac = b v + noise``; the RGB tokens show a tilt ``x_t`` (``token_j = x_t u_j + c_j``),
which follows ``x_{t+1} = x_t + a_t``; the label is ``failure_t = (x_t > 0) XOR b``. From the tokens alone
``P(failure | x) = 1/2`` for every ``x`` (chance), with the tactile bit the label is a deterministic function
of the imagined tilt. So a failure classifier trained on imagined windows must reach a high AUROC with
tactile conditioning and stay near 0.5 in the RGB-only (tactile zeroed) variant.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO_ROOT, cli, cli_env
from lerobot.configs import FeatureType, PolicyFeature
from torch import nn

from lerobot_safety.world_models.vit import (
    AdaLNBlock,
    ConvPatchAutoencoder,
    HubPatchEncoder,
    ViTLatentWorldModel,
    ViTWorldModel,
    ViTWorldModelConfig,
    binary_auroc,
    causal_frame_mask,
)

N, E, S, A, T, H, L = 4, 8, 2, 1, 4, 3, 16


def synthetic_episodes(n: int, seed: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    basis = torch.Generator().manual_seed(1234)  # the same token / tactile patterns for every split
    u, c, v = torch.randn(N, E, generator=basis), torch.randn(N, E, generator=basis), torch.randn(T, generator=basis)
    u[:, 0] = 1.5  # the mean token shows the tilt
    b = (torch.rand(n, generator=g) < 0.5).float()
    x0 = torch.rand(n, generator=g) * 2 - 1
    a = (torch.rand(n, L, A, generator=g) - 0.5) * 0.6
    x = x0[:, None] + torch.cat([torch.zeros(n, 1), a[..., 0].cumsum(1)[:, :-1]], 1)  # x_{t+1} = x_t + a_t
    tokens = x[..., None, None] * u + c  # [n, L, N, E]
    states = torch.stack([x, torch.zeros_like(x)], -1)
    tactile = b[:, None] * v + 0.05 * torch.randn(n, T, generator=g)
    failure = ((x > 0).float() != b[:, None]).float()
    return {"tokens": tokens, "states": states, "actions": a, "tactile": tactile, "failure": failure}


def tiny_core(use_tactile: bool, seed: int = 0) -> ViTWorldModel:
    torch.manual_seed(seed)
    cfg = ViTWorldModelConfig(num_tokens=N, token_dim=E, tactile_dim=T, state_dim=S, action_dim=A, history=H,
                              state_embed_dim=4, action_embed_dim=4, tactile_embed_dim=8, predictor_dim=32, depth=1,
                              heads=2, mlp_dim=64, classifier_hidden=32, use_tactile=use_tactile, state_loss_scale=1.0)
    return ViTWorldModel(cfg, ema_decay=0.9)


def train_core(model: ViTWorldModel, data: dict, wm_steps: int = 200, head_steps: int = 60) -> None:
    g = torch.Generator().manual_seed(0)
    n = data["tokens"].shape[0]
    opt = torch.optim.AdamW(model.dynamics.parameters(), lr=3e-3)
    for _ in range(wm_steps):  # one-step teacher forcing on random (H + 1)-frame windows
        rows, start = torch.randint(n, (64,), generator=g), torch.randint(L - H, (64,), generator=g)
        idx = start[:, None] + torch.arange(H + 1)
        w = {k: data[k][rows[:, None], idx] for k in ("tokens", "states", "actions")}
        loss, _ = model.world_model_loss(w["tokens"], w["states"], w["actions"], data["tactile"][rows])
        opt.zero_grad()
        loss.backward()
        opt.step()
        model.update_ema()
    head = torch.optim.AdamW(model.classifier.parameters(), lr=1e-2)
    for _ in range(head_steps):  # on whole imagined 16-step windows (3 observed, 13 open loop)
        rows = torch.randint(n, (32,), generator=g)
        loss, _ = model.failure_loss(data["tokens"][rows], data["states"][rows], data["actions"][rows],
                                     data["tactile"][rows], data["failure"][rows, H - 1:])
        head.zero_grad()
        loss.backward()
        head.step()


@pytest.fixture(scope="module")
def trained_cores() -> dict[bool, ViTWorldModel]:
    """The tactile-conditioned and the RGB-only (tactile zeroed) variant, trained on the same episodes."""
    train = synthetic_episodes(256, seed=0)
    out = {}
    for use_tactile in (True, False):
        out[use_tactile] = tiny_core(use_tactile)
        train_core(out[use_tactile], train)
    return out


def imagined_auroc(model: ViTWorldModel, data: dict) -> float:
    with torch.no_grad():
        logits = model.imagined_window_logits(data["tokens"], data["states"], data["actions"], data["tactile"])
    return binary_auroc(logits[:, 1:], data["failure"][:, H:])  # the 13 open-loop steps


def test_binary_auroc_by_hand():
    # pairs (pos, neg): (0.9, 0.1) (0.9, 0.4) (0.35, 0.1) (0.35, 0.4) -> 3 of 4 ordered; a tie counts 1/2
    assert binary_auroc(torch.tensor([0.1, 0.4, 0.35, 0.9]), torch.tensor([0, 0, 1, 1])) == pytest.approx(0.75)
    assert binary_auroc(torch.tensor([0.5, 0.5]), torch.tensor([0, 1])) == pytest.approx(0.5)


def test_tactile_conditioning_beats_rgb_only_on_imagined_failure(trained_cores):
    test = synthetic_episodes(512, seed=1)  # 512 held-out episodes: the AUROC's standard error is about 0.02
    scores = {k: imagined_auroc(m, test) for k, m in trained_cores.items()}
    tac, rgb = scores[True], scores[False]
    assert tac >= 0.9, scores
    assert abs(rgb - 0.5) <= 0.08, scores  # no information on b without the tactile stream: chance
    assert tac - rgb >= 0.3, scores


def test_imagination_follows_the_learned_dynamics(trained_cores):
    model, test = trained_cores[True], synthetic_episodes(64, seed=2)
    with torch.no_grad():
        _, pred_states = model.rollout(test["tokens"][:, :H], test["states"][:, :H], test["actions"][:, :H - 1],
                                       test["tactile"], test["actions"][:, H - 1: H + 3])
    err = (pred_states[..., 0] - test["states"][:, H:H + 4, 0]).abs().mean()
    spread = test["states"][:, H:H + 4, 0].std()
    assert err < 0.25 * spread, (float(err), float(spread))


def test_adaln_block_with_zero_modulation_is_the_standard_pre_ln_block():
    torch.manual_seed(0)
    block = AdaLNBlock(16, 4, 32, cond_dim=5).eval()
    ref = nn.TransformerEncoderLayer(16, 4, 32, dropout=0.0, activation="gelu", norm_first=True, batch_first=True).eval()
    ref.load_state_dict({k: v for k, v in block.state_dict().items() if not k.startswith("modulation")})
    x, cond, mask = torch.randn(2, 6, 16), torch.randn(2, 5), causal_frame_mask(3, 2)
    with torch.no_grad():
        torch.testing.assert_close(block(x, cond, mask), ref(x, src_mask=mask), rtol=1e-5, atol=1e-5)
        # a conditioning change has no effect at initialisation, and does once the modulation is non-zero
        torch.testing.assert_close(block(x, cond, mask), block(x, -cond, mask))
        block.modulation[1].weight.normal_()
        assert (block(x, cond, mask) - block(x, -cond, mask)).abs().max() > 1e-2


def test_newest_frame_shortcut_equals_the_full_causal_forward():
    torch.manual_seed(0)
    model = tiny_core(True)
    for p in model.parameters():  # non-zero modulation
        p.data.normal_(0, 0.3)
    data = synthetic_episodes(8, seed=3)
    args = (data["tokens"][:, :H], data["states"][:, :H], data["actions"][:, :H], data["tactile"])
    with torch.no_grad():
        full_t, full_s = model.dynamics(*args)
        last_t, last_s = model.dynamics(*args, last_only=True)
        # causal frame mask: the first frames' predictions do not depend on later frames
        early_t, _ = model.dynamics(*(x[:, :2] for x in args[:3]), data["tactile"])
    torch.testing.assert_close(last_t, full_t[:, -1:], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(last_s, full_s[:, -1:], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(early_t, full_t[:, :2], rtol=1e-5, atol=1e-5)


def test_causal_frame_mask_by_hand():
    m = causal_frame_mask(2, 2)  # tokens of frame 0 must not see frame 1
    assert m.tolist() == [[False, False, True, True], [False, False, True, True], [False] * 4, [False] * 4]


def test_tactile_changes_the_prediction_after_training():
    data = synthetic_episodes(64, seed=0)
    model = tiny_core(True)
    t0, s0 = data["tokens"][:, :H], data["states"][:, :H]
    acts = data["actions"][:, :H]
    with torch.no_grad():  # zero-initialised modulation: the tactile vector cannot act yet
        torch.testing.assert_close(model.dynamics(t0, s0, acts, data["tactile"])[0],
                                   model.dynamics(t0, s0, acts, -data["tactile"])[0])
    train_core(model, data, wm_steps=5, head_steps=0)
    with torch.no_grad():
        diff = model.dynamics(t0, s0, acts, data["tactile"])[0] - model.dynamics(t0, s0, acts, -data["tactile"])[0]
    assert diff.abs().max() > 1e-4
    zero = tiny_core(False)
    zero.load_state_dict(model.state_dict())
    with torch.no_grad():  # the RGB-only variant ignores the tactile input
        torch.testing.assert_close(zero.dynamics(t0, s0, acts, data["tactile"])[0],
                                   zero.dynamics(t0, s0, acts, -data["tactile"])[0])


def test_protocol_adapter_latent_is_a_complete_state():
    torch.manual_seed(0)
    model = tiny_core(True)
    for p in model.parameters():  # non-zero modulation, so the tactile feature matters
        p.data.normal_(0, 0.3)
    model.reset_ema()
    enc = {"rgb": ConvPatchAutoencoder((3, 16, 16), 8, E, 4), "tactile": ConvPatchAutoencoder((3, 16, 16), 8, T, 4)}
    wm = ViTLatentWorldModel(model, enc, {"rgb": (3, 16, 16), "tactile": (3, 16, 16)})
    with pytest.raises(RuntimeError, match="never trained"):  # fails closed: no margin from an untrained head
        wm.margin(torch.zeros(1, wm.latent_dim))
    model.failure_head_steps += 1
    assert wm.input_modalities == ("rgb", "tactile", "state") and wm.reconstruction_targets == ("rgb",)
    obs = {"rgb": torch.rand(2, 5, 3, 16, 16), "tactile": torch.rand(2, 5, 3, 16, 16), "state": torch.randn(2, 5, S)}
    actions = torch.randn(2, 5, A)
    lat = wm.filter(obs, actions)
    assert lat.shape == (2, 5, wm.latent_dim) == (2, 5, H * N * E + H * S + (H - 1) * A + T)
    # the latent after step 4 holds frames 2..4 and the actions a_2, a_3 between them
    toks, sts, past, tac = wm.unpack(lat[:, 4])
    with torch.no_grad():
        torch.testing.assert_close(toks, enc["rgb"](obs["rgb"][:, 2:5].reshape(-1, 3, 16, 16)).reshape(2, H, N, E))
        torch.testing.assert_close(tac, enc["tactile"](obs["tactile"][:, 4]).mean(1))
    torch.testing.assert_close(sts, obs["state"][:, 2:5])
    torch.testing.assert_close(past, actions[:, 2:4])
    # a fresh episode: H copies of the first frame, zero actions between them
    t0, _, p0, _ = wm.unpack(lat[:, 0])
    torch.testing.assert_close(t0[:, 0], t0[:, 2])
    assert p0.abs().max() == 0
    # imagination from the latent alone equals the core's step from the unpacked history
    future = torch.randn(2, 4, A)
    imagined = wm.imagine(lat[:, 4], future)
    with torch.no_grad():
        nt, ns, na = model.step(toks, sts, past, tac, future[:, 0])
    torch.testing.assert_close(imagined[:, 0], wm.pack(nt, ns, na, tac))
    torch.testing.assert_close(wm.unpack(imagined[:, 1])[0][:, 0], nt[:, 1])  # the history shifts
    # margin = -logit, so p_fail = sigmoid(logit) of the newest frame
    with torch.no_grad():
        logit = model.failure_logit(wm.unpack(imagined)[0][..., -1, :, :], tac[:, None].expand(-1, 4, -1))
    torch.testing.assert_close(wm.failure_probability(imagined), torch.sigmoid(logit))
    assert wm.decode(imagined)["rgb"].shape == (2, 4, 3, 16, 16)
    # the HJ filter's imagination: one imagine step per transition, composable from the flat latent
    from lerobot_safety.hj import LatentDynamics

    dyn = LatentDynamics.from_world_model(wm)
    two = dyn.step(dyn.step(lat[:, 4], future[:, 0]), future[:, 1])
    torch.testing.assert_close(two, imagined[:, 1])
    torch.testing.assert_close(dyn.margin(two), wm.margin(imagined[:, 1]))
    emb = wm.encode_modalities({"rgb": obs["rgb"][:, 0], "tactile": obs["tactile"][:, 0]})
    assert emb["rgb"].shape == (2, E) and emb["tactile"].shape == (2, T)


# ------------------------------------------------------------------------------------------------ policy
def tiny_dinov2(folder: Path) -> Path:
    from transformers import Dinov2Config, Dinov2Model

    torch.manual_seed(0)
    cfg = Dinov2Config(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                       patch_size=8, image_size=16)
    Dinov2Model(cfg).save_pretrained(folder)
    return folder


def test_hub_encoder_loads_a_local_transformers_model_offline(tmp_path, monkeypatch):
    from transformers import Dinov2Model

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    folder = tiny_dinov2(tmp_path / "dino")
    assert (folder / "model.safetensors").is_file()
    enc = HubPatchEncoder(folder).eval()
    x = torch.rand(2, 3, 16, 16)
    ref = Dinov2Model.from_pretrained(folder).eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        want = ref(pixel_values=(x - mean) / std).last_hidden_state[:, 1:]  # drop CLS: 2x2 patch tokens
        torch.testing.assert_close(enc(x), want)
    assert enc(x).shape == (2, 4, 16)


def policy_config(**overrides):
    from lerobot_safety.policies.safety_vit_wm.configuration_safety_vit_wm import SafetyViTWMConfig

    images = {f"observation.images.{m}": PolicyFeature(FeatureType.VISUAL, (3, 16, 16)) for m in ("rgb", "tactile")}
    base = {"device": "cpu", "push_to_hub": False, "image_size": 16, "frame_skip": 1, "failure_window": 6,
            "val_fraction": 0.0, "conv_patch": 8, "conv_dim": 8, "conv_hidden": 4, "tactile_embed_dim": 8,
            "predictor_dim": 16, "depth": 1, "heads": 2, "mlp_dim": 32, "classifier_hidden": 16,
            "rgb_encoder": "conv", "tactile_encoder": "conv",
            "input_features": {**images, "observation.state": PolicyFeature(FeatureType.STATE, (3,))},
            "output_features": {"action": PolicyFeature(FeatureType.ACTION, (2,))}}
    base.update(overrides)
    return SafetyViTWMConfig(**base)


def random_batch(cfg, b: int = 4) -> dict[str, torch.Tensor]:
    idx = cfg.window_indices()
    t = () if idx is None else (len(idx),)
    g = torch.Generator().manual_seed(0)
    return {"observation.images.rgb": torch.rand(b, *t, 3, 16, 16, generator=g),
            "observation.images.tactile": torch.rand(b, *t, 3, 16, 16, generator=g),
            "observation.state": torch.randn(b, *t, 3, generator=g), "action": torch.randn(b, *t, 2, generator=g),
            "observation.failure": (torch.rand(b, *t, 1, generator=g) < 0.5).float()}


def grads_by_part(policy) -> dict[str, set[bool]]:
    """Gradients after one AdamW step on the phase's param groups (the AdaLN modulation starts at zero, so
    the tactile projection's gradient is zero on the very first step by construction)."""
    opt = torch.optim.AdamW(policy.get_optim_params())
    loss, _ = policy.forward(random_batch(policy.config))
    loss.backward()
    opt.step()
    loss, _ = policy.forward(random_batch(policy.config))
    policy.zero_grad(set_to_none=True)
    loss.backward()
    parts: dict[str, set[bool]] = {}
    for name, p in policy.named_parameters():
        got = p.grad is not None and bool(p.grad.abs().sum() > 0)
        parts.setdefault(name.split(".")[0] + "." + name.split(".")[1], set()).add(got)
        if p.requires_grad:
            assert got, f"{name} should train in phase {policy.config.phase} but got no gradient"
        else:
            assert p.grad is None, f"{name} is frozen in phase {policy.config.phase} but got a gradient"
    return parts


def test_every_phase_trains_exactly_its_parameters(tmp_path):
    from lerobot_safety.policies.safety_vit_wm.modeling_safety_vit_wm import SafetyViTWMPolicy

    torch.manual_seed(0)
    enc = SafetyViTWMPolicy(policy_config(phase="encoder"))
    parts = grads_by_part(enc)
    assert parts["encoders.rgb"] == {True} and parts["encoders.tactile"] == {True}
    assert parts["model.dynamics"] == {False} and parts["model.classifier"] == {False}
    enc.save_pretrained(tmp_path / "enc")
    with pytest.raises(ValueError, match="untrained"):  # no silent random frozen encoder
        SafetyViTWMPolicy(policy_config(phase="world_model"))
    wm = SafetyViTWMPolicy(policy_config(phase="world_model", init_from=str(tmp_path / "enc")))
    torch.testing.assert_close(wm.encoders["rgb"].encoder[0].weight, enc.encoders["rgb"].encoder[0].weight)
    parts = grads_by_part(wm)
    assert parts["model.dynamics"] == {True} and parts["encoders.rgb"] == {False}
    assert parts["model.ema_dynamics"] == {False} and parts["model.classifier"] == {False}
    wm.save_pretrained(tmp_path / "wm")
    head = SafetyViTWMPolicy(policy_config(phase="failure_head", init_from=str(tmp_path / "wm")))
    parts = grads_by_part(head)
    assert parts["model.classifier"] == {True}
    assert parts["model.dynamics"] == {False} and parts["encoders.tactile"] == {False}


def test_hub_encoders_are_frozen_and_get_no_gradient(tmp_path):
    from lerobot_safety.policies.safety_vit_wm.modeling_safety_vit_wm import SafetyViTWMPolicy

    folder = str(tiny_dinov2(tmp_path / "dino"))
    policy = SafetyViTWMPolicy(policy_config(rgb_encoder=folder, tactile_encoder=folder, hub_image_size=None))
    parts = grads_by_part(policy)
    assert parts["encoders.rgb"] == {False} and parts["model.dynamics"] == {True}
    assert policy.world_model.reconstruction_targets == ()
    with pytest.raises(NotImplementedError, match="decode"):
        policy.world_model.decode(torch.zeros(1, policy.world_model.latent_dim), ["rgb"])


def test_training_windows_follow_history_and_frame_skip():
    cfg = policy_config(frame_skip=2, failure_window=16)
    assert cfg.observation_delta_indices == [-4, -2, 0, 2] == cfg.action_delta_indices
    head = policy_config(phase="failure_head", frame_skip=2, failure_window=16, init_from="x")
    assert head.observation_delta_indices == [2 * i for i in range(-2, 14)]  # 3 observed + 13 open loop
    assert policy_config(phase="encoder").observation_delta_indices is None
    with pytest.raises(ValueError, match="init_from"):
        policy_config(phase="failure_head")


# ------------------------------------------------------------------------------------------------ CLI
EPISODES, FRAMES = 30, 20


@pytest.fixture(scope="module")
def pour_dataset(tmp_path_factory) -> Path:
    """Synthetic pouring: the RGB frame brightens with the tilt, the tactile image is bright iff the bottle
    is full; full bottles spill (label 1) once tilted past 0.5."""
    from lerobot_safety.data import SafetyDatasetWriter

    root = tmp_path_factory.mktemp("vit_data") / "pour_synth"
    rng = np.random.default_rng(0)
    with SafetyDatasetWriter.create(root=root, repo_id="local/pour_synth", fps=10,
                                    image_shapes={"rgb": (16, 16), "tactile": (16, 16)},
                                    state_names=["x", "y", "tilt"], action_names=["dx", "dtilt"]) as writer:
        for e in range(EPISODES):
            full, tilt = e % 2, 0.0
            for _ in range(FRAMES):
                a = np.array([rng.normal(0, 0.1), rng.uniform(0.0, 0.1)], np.float32)
                rgb = np.clip(rng.normal(60 + 150 * tilt, 10, (16, 16, 3)), 0, 255).astype(np.uint8)
                tac = np.full((16, 16), 200 if full else 30, np.uint8)
                writer.add_frame(images={"rgb": rgb, "tactile": tac}, state=[0.0, 0.0, tilt], action=a,
                                 failure=bool(full and tilt > 0.5), task="pour")
                tilt = min(tilt + float(a[1]), 1.0)
            writer.save_episode()
    return root


def _train(*args: str) -> None:
    proc = subprocess.run([cli("lerobot-train"), *args], env=cli_env(), capture_output=True, text=True, timeout=400,
                          check=False, cwd=REPO_ROOT)
    assert proc.returncode == 0, f"lerobot-train failed:\n{(proc.stdout + proc.stderr)[-5000:]}"


TINY = ["--policy.type=safety_vit_wm", "--policy.device=cpu", "--policy.push_to_hub=false",
        "--policy.image_size=16", "--policy.conv_patch=8", "--policy.conv_dim=8", "--policy.conv_hidden=4",
        "--policy.tactile_embed_dim=8", "--policy.predictor_dim=16", "--policy.depth=1", "--policy.heads=2",
        "--policy.mlp_dim=32", "--policy.classifier_hidden=16", "--policy.rgb_encoder=conv",
        "--policy.tactile_encoder=conv", "--policy.frame_skip=1", "--policy.val_fraction=0.2",
        "--policy.warmup_steps=2", "--policy.decay_steps=20", "--batch_size=8", "--num_workers=0",
        "--steps=6", "--save_freq=6", "--log_freq=3", "--wandb.enable=false"]


@pytest.mark.slow
def test_stock_lerobot_train_phases_then_shield_and_diagnostics(pour_dataset, tmp_path):
    import lerobot_safety.policies  # noqa: F401  (registers the policy types, as the CLIs' plugin import does)
    from lerobot_safety.diagnostics.pipeline import diagnose_observability, diagnose_rollout
    from lerobot_safety.shields.mps import chunk_max_failure_probability
    from lerobot_safety.world_models.loading import load_world_model

    data = [f"--dataset.root={pour_dataset}", f"--dataset.repo_id=local/{pour_dataset.name}"]
    final = "checkpoints/000006/pretrained_model"
    prev = None
    for phase in ("encoder", "world_model", "failure_head"):
        extra = [f"--policy.init_from={prev}"] if prev else []
        _train(*data, *TINY, f"--policy.phase={phase}", f"--output_dir={tmp_path / phase}", *extra)
        prev = tmp_path / phase / final
    wm = load_world_model(prev)
    model = wm.model
    assert isinstance(model, ViTLatentWorldModel) and model.input_modalities == ("rgb", "tactile", "state")
    assert wm.held_out_episodes and set(wm.held_out_episodes) < set(range(EPISODES))
    # the phases chained: the final checkpoint holds the encoder phase's frozen encoder weights
    from safetensors.torch import load_file

    first = load_file(str(tmp_path / "encoder" / final / "model.safetensors"))
    last = load_file(str(prev / "model.safetensors"))
    torch.testing.assert_close(first["encoders.rgb.encoder.0.weight"], last["encoders.rgb.encoder.0.weight"])
    assert not torch.equal(first["model.classifier.0.weight"], last["model.classifier.0.weight"])
    obs = {"rgb": torch.rand(2, 3, 16, 16), "tactile": torch.rand(2, 3, 16, 16), "state": torch.zeros(2, 3)}
    latent = model.filter_step(None, obs, None)
    p = chunk_max_failure_probability(model, latent, torch.zeros(2, 16, 2), action_stride=model.frame_skip)
    assert p.shape == (2,) and bool(((p >= 0) & (p <= 1)).all())
    assert int(model.model.failure_head_steps) == 6  # the failure_head run's optimiser steps
    # the world_model phase's checkpoint has no trained classifier: it refuses to give a failure margin
    without_head = load_world_model(tmp_path / "world_model" / final).model
    with pytest.raises(RuntimeError, match="never trained"):
        chunk_max_failure_probability(without_head, without_head.filter_step(None, obs, None), torch.zeros(2, 16, 2))
    # missing weights are an error
    broken = tmp_path / "broken"
    broken.mkdir()
    for f in prev.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    from safetensors.torch import save_file

    save_file({k: v for k, v in last.items() if not k.startswith("model.classifier")}, str(broken / "model.safetensors"))
    with pytest.raises(Exception, match="sha256"):  # the weights manifest catches the edit first...
        load_world_model(broken)
    from lerobot_safety.checkpoints import write_weights_manifest

    write_weights_manifest(broken)  # ...and with a matching manifest, the strict key check names what is missing
    with pytest.raises(Exception, match="missing"):
        load_world_model(broken)
    obs_res = diagnose_observability(pour_dataset, tmp_path / "obs", wm, episodes=range(EPISODES), seeds=range(4),
                                     progress=False)
    assert {r["modality"] for r in obs_res["rows"]} >= {"rgb", "tactile"}
    roll = diagnose_rollout(pour_dataset, [wm], tmp_path / "roll", episodes=range(EPISODES), horizon=8,
                            n_strips=1, progress=False)
    entry = roll["models"][wm.name]
    assert entry["open_loop"]["n"] == roll["n_windows"] * 8
    assert (tmp_path / "roll" / "rollout.md").is_file() and any(p.startswith("strip_") for p in roll["plots"])


def test_class_balanced_failure_loss_weighs_each_class_equally(monkeypatch):
    """``failure_class_balance``: (mean BCE over failure frames + mean BCE over safe frames) / 2, padding
    excluded; without it, the plain mean over the valid frames (the method's BCE). Worked by hand below."""
    model = tiny_core(use_tactile=True)
    logits = torch.tensor([[2.0, -1.0, 0.0, 3.0]])
    labels = torch.tensor([[1.0, 0.0, 0.0, 1.0]])
    valid = torch.tensor([[True, True, True, False]])  # the last frame is padding
    monkeypatch.setattr(model, "imagined_window_logits", lambda *a: logits)
    sp = lambda x: float(np.log1p(np.exp(x)))  # noqa: E731  softplus: BCE(z, 1) = sp(-z), BCE(z, 0) = sp(z)
    plain, _ = model.failure_loss(None, None, None, None, labels, valid)
    assert float(plain) == pytest.approx((sp(-2.0) + sp(-1.0) + sp(0.0)) / 3, rel=1e-6)
    model.config.failure_class_balance = True
    balanced, _ = model.failure_loss(None, None, None, None, labels, valid)
    assert float(balanced) == pytest.approx(0.5 * (sp(-2.0) + (sp(-1.0) + sp(0.0)) / 2), rel=1e-6)


def test_running_standardizer_keeps_the_statistics_of_every_row_it_was_given():
    """Buffers = the mean and population variance of all rows passed to ``update`` (numpy below), whatever
    the batch sizes; calling the module, in training mode or not, only applies them."""
    from lerobot_safety.world_models.vit import RunningStandardizer

    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 0.01, (n, 5)) * np.array([1, 2, 3, 4, 5]) for n in (7, 1, 40)]
    norm = RunningStandardizer(5, eps=0.0).train()
    x0 = torch.tensor(batches[0], dtype=torch.float32)
    assert torch.equal(norm(x0), x0)  # identity before any update, and calling it does not update
    for b in batches:
        norm.update(torch.tensor(b, dtype=torch.float32).reshape(-1, 1, 5))  # any leading shape
    rows = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), rows.mean(0), rtol=1e-6)
    np.testing.assert_allclose(norm.var.numpy(), rows.var(0), rtol=1e-4)
    out = norm(torch.tensor(rows[:4], dtype=torch.float32))
    assert float(norm.count) == 48
    np.testing.assert_allclose(out.numpy(), (rows[:4] - rows.mean(0)) / rows.std(0), rtol=1e-3, atol=1e-3)
    const = RunningStandardizer(2)
    const.update(torch.full((4, 2), 0.7))
    assert torch.equal(const(torch.full((4, 2), 0.7)), torch.zeros(4, 2))  # a constant feature maps to 0


def test_only_the_failure_loss_in_training_moves_the_head_input_statistics():
    """Validation (``no_grad``), evaluation mode and margins leave the statistics alone; a training step
    adds exactly its valid frames (padding excluded)."""
    model = tiny_core(use_tactile=True)
    data = synthetic_episodes(4, seed=3)
    args = (data["tokens"], data["states"], data["actions"], data["tactile"], data["failure"][:, H - 1:])
    valid = torch.ones(4, L - H + 1, dtype=torch.bool)
    valid[0, -5:] = False
    with torch.no_grad():
        model.failure_loss(*args, valid)
    model.eval().failure_loss(*args, valid)
    model.failure_logit(data["tokens"][:, 0], data["tactile"])
    assert float(model.classifier_input.count) == 0
    model.train().failure_loss(*args, valid)
    assert float(model.classifier_input.count) == int(valid.sum()) == 4 * (L - H + 1) - 5


class IdentityStandardizer(nn.Identity):
    def update(self, x: torch.Tensor) -> None:
        pass


def test_failure_head_learns_a_label_carried_by_a_small_tactile_offset():
    """The regime of a frozen encoder's pooled features: the tactile feature is ``0.5 + 0.01 b v`` (the
    fill bit moves it by 1% of its size), and the label is ``b`` on tilted frames. A head trained at the CPU
    profile's learning rate must read it; the same head fed the raw features keeps near-constant logits
    (the base rate)."""
    g = torch.Generator().manual_seed(0)
    v = torch.randn(T, generator=torch.Generator().manual_seed(7))

    def frames(n: int):
        b = (torch.rand(n, generator=g) < 0.5).float()
        tilt = torch.rand(n, generator=g)
        tokens = 0.5 + 0.05 * tilt[:, None, None] * torch.ones(n, N, E) + 0.001 * torch.randn(n, N, E, generator=g)
        tactile = 0.5 + 0.01 * b[:, None] * v + 0.001 * torch.randn(n, T, generator=g)
        return tokens, tactile, b * (tilt > 0.5).float()

    aurocs = {}
    for standardise in (True, False):
        model = tiny_core(use_tactile=True)
        if not standardise:
            model.classifier_input = IdentityStandardizer()
        opt = torch.optim.AdamW(model.classifier.parameters(), lr=1e-3)
        for _ in range(150):
            tokens, tactile, y = frames(256)
            logits = model.failure_logit(tokens, tactile, update_stats=torch.ones(len(y), dtype=torch.bool))
            loss = nn.functional.binary_cross_entropy_with_logits(logits, y)
            opt.zero_grad()
            loss.backward()
            opt.step()
        tokens, tactile, y = frames(2000)
        with torch.no_grad():
            logits = model.eval().failure_logit(tokens, tactile)
        aurocs[standardise] = (binary_auroc(logits, y), float(logits.std()))
    assert aurocs[True][0] >= 0.95, aurocs
    assert aurocs[False][0] <= 0.8 and aurocs[False][1] < 0.1, aurocs  # near-constant logits: the base rate
