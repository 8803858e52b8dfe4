"""A throw-away linear latent world model, written against the protocol only, runs through every consumer:
the MPS decision, the HJ filter's imagination, the observability probe and the open-loop rollout table.

The model (no RSSM code involved): the latent is ``z in R^2`` with ``z_0 = 0`` and

    z_{t} = A z_{t-1} + B a_{t-1} + E(o_t),     imagination  z' = A z + B a,     margin l(z) = 1 - z[0]

where ``E`` reads the mean IR brightness of the frame into ``z[0]``. So the expected outputs are worked out
by hand below: a chunk that pushes ``z[0]`` past 1 must be rejected, one that pulls it down accepted.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest
import torch
from torch import Tensor

from lerobot_safety.diagnostics.pipeline import (
    WorldModel,
    encoder_embeddings,
    filter_and_imagine,
    load_safety_frames,
    make_windows,
)
from lerobot_safety.diagnostics.stats import observability_probe, safety_confusion
from lerobot_safety.hj import HJConfig, HJTrainer, LatentDynamics
from lerobot_safety.shields.mps import chunk_max_failure_probability, mps_verdict
from lerobot_safety.world_models.base import LatentWorldModel

A = torch.tensor([[0.5, 0.0], [0.0, 1.0]])
B = torch.tensor([[1.0, 0.0], [0.0, 1.0]])


class LinearWorldModel(LatentWorldModel):
    input_modalities = ("ir",)
    reconstruction_targets = ()
    action_dim = 2
    latent_dim = 2

    def __init__(self, image_size: int = 16):
        self.modality_shapes = {"ir": (3, image_size, image_size)}

    def _embed(self, ir: Tensor) -> Tensor:  # [..., 3, H, W] -> [..., 2]: mean brightness into z[0]
        mean = ir.mean(dim=(-3, -2, -1))
        return torch.stack([mean, torch.zeros_like(mean)], -1)

    def filter(self, obs: Mapping[str, Tensor], actions: Tensor, is_first: Tensor | None = None) -> Tensor:
        latent, out = None, []
        for t in range(actions.shape[1]):
            latent = self.filter_step(latent, {m: x[:, t] for m, x in obs.items()}, None if t == 0 else actions[:, t - 1])
            out.append(latent)
        return torch.stack(out, 1)

    def filter_step(self, latent, obs, prev_action):
        e = self._embed(obs["ir"])
        return e if latent is None else latent @ A.T + prev_action @ B.T + e

    def imagine(self, latent: Tensor, actions: Tensor, sample: bool = False) -> Tensor:
        out = []
        for k in range(actions.shape[1]):
            latent = latent @ A.T + actions[:, k] @ B.T
            out.append(latent)
        return torch.stack(out, 1)

    def margin(self, latent: Tensor) -> Tensor:
        return 1.0 - latent[..., 0]

    def encode_modalities(self, obs):
        return {m: self._embed(x) for m, x in obs.items()}


def test_mps_decision_on_any_world_model():
    wm = LinearWorldModel()
    latent = torch.tensor([[0.8, 0.0], [0.8, 0.0]])
    up = torch.tensor([[[0.3, 0.0]] * 4])  # z0 = 0.5 z0 + 0.3: 0.7, 0.65, 0.625, 0.6125 (stays safe)
    push = torch.tensor([[[1.0, 0.0]] * 4])  # z0 = 0.5 z0 + 1.0: 1.4, 1.7, 1.85, 1.925 (unsafe: l = 1 - z0 < 0)
    chunks = torch.cat([up, push])  # env 0 gets the gentle chunk, env 1 the pushing one
    p = chunk_max_failure_probability(wm, latent, chunks)
    # p_fail = sigmoid(-l) = sigmoid(z0 - 1), worst over the rollout: gentle at step 1, push at step 4
    torch.testing.assert_close(p, torch.sigmoid(torch.tensor([0.7 - 1.0, 1.925 - 1.0])))
    verdict = mps_verdict(p, eps=0.5)
    assert verdict.accepted.tolist() == [True, False]
    # candidates: the least risky of two chunks per env is chosen
    both = torch.stack([torch.cat([push, up]), torch.cat([push, up])])  # [B=2, C=2, H, A]
    v2 = mps_verdict(chunk_max_failure_probability(wm, latent, both), eps=0.5)
    assert v2.candidate.tolist() == [1, 1] and v2.accepted.all()


def test_hj_imagination_on_any_world_model():
    wm = LinearWorldModel()
    dynamics = LatentDynamics.from_world_model(wm)
    start = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    torch.testing.assert_close(dynamics.step(start, torch.tensor([[0.5, 0.0], [0.0, 0.0]])),
                               torch.tensor([[0.5, 0.0], [1.0, 0.0]]))
    torch.testing.assert_close(dynamics.margin(start), torch.tensor([1.0, -1.0]))
    cfg = HJConfig(critic_hidden_dims=(8,), actor_hidden_dims=(8,), batch_size=4, replay_capacity=64, horizon=3,
                   num_rollouts=2, iterations=0, exploration_std=0.0, random_action_prob=0.0, seed=0)
    trainer = HJTrainer(dynamics, start, cfg)
    transitions, dropped = trainer.imagine(start)
    assert dropped == 0 and transitions.num_transitions == 2 * 3
    # every imagined transition obeys z' = A z + B a and carries r = tanh(lambda * l(z))
    torch.testing.assert_close(transitions.z_next, transitions.z @ A.T + transitions.a @ B.T)
    torch.testing.assert_close(transitions.r, torch.tanh(cfg.margin_lambda * (1.0 - transitions.z[:, 0])))


def test_probe_and_rollout_table_on_any_world_model(unicycle_32_dataset):
    frames = load_safety_frames(unicycle_32_dataset, episodes=range(40), modalities=["ir"], progress=False)
    wm = WorldModel(LinearWorldModel(image_size=32), name="linear")
    emb = encoder_embeddings(wm, frames, progress=False)
    assert set(emb) == {"ir"} and emb["ir"].shape == (len(frames), 2)
    np.testing.assert_allclose(emb["ir"][:, 0], frames.images["ir"].reshape(len(frames), -1).mean(1) / 255, rtol=1e-5)
    # the IR mean brightness grows with heat (70 + 185 h over the vehicle): the probe finds it informative
    res = observability_probe(emb["ir"], frames.unsafe, frames.episode_index)
    assert res.balanced_accuracy > 0.6
    history, horizon = 3, 4
    windows = make_windows(frames, history + horizon, stride=7)
    roll = filter_and_imagine(wm, frames, windows, history, horizon, progress=False)
    assert roll["margin"].shape == (len(windows), horizon)
    # by hand: filter the first window, imagine under the recorded actions
    model = wm.model
    rows = windows[0]
    ir = torch.from_numpy(frames.images["ir"][rows]).movedim(-1, -3).float() / 255
    acts = torch.from_numpy(frames.action[rows]).float()
    z = model.filter({"ir": ir[None, :history]}, acts[None, :history])[:, -1]
    expected = model.margin(model.imagine(z, acts[None, history - 1 : history - 1 + horizon]))[0].numpy()
    np.testing.assert_allclose(roll["margin"][0], expected, rtol=1e-5, atol=1e-6)
    conf = safety_confusion(roll["pred_unsafe"], roll["true_unsafe"])
    assert conf.n == roll["margin"].size


def test_not_a_world_model_is_rejected():
    with pytest.raises(TypeError, match="LatentWorldModel"):
        WorldModel(object(), name="nope")
