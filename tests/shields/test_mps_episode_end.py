"""MPS scores with a world model that predicts the end of an episode (a continuation head)."""

import math

import pytest
import torch

from lerobot_safety.shields.mps import chunk_max_failure_probability
from lerobot_safety.world_models.base import LatentWorldModel


class _Scripted(LatentWorldModel):
    """A 2-D latent ``(l, c)``: the margin and the continuation probability; imagination returns the actions
    as the imagined latents, so a chunk scripts its own rollout."""

    input_modalities, reconstruction_targets, modality_shapes = ("rgb",), ("rgb",), {"rgb": (3, 8, 8)}
    action_dim = latent_dim = 2

    def __init__(self, continuation: bool = True):
        self._cont = continuation

    def filter(self, obs, actions, is_first=None):
        raise NotImplementedError

    def filter_step(self, latent, obs, prev_action):
        raise NotImplementedError

    def imagine(self, latent, actions, sample=False):
        return actions.clone()

    def margin(self, latent):
        return latent[..., 0]

    def encode_modalities(self, obs):
        raise NotImplementedError

    @property
    def has_continuation(self):
        return self._cont

    def continuation(self, latent):
        return latent[..., 1] if self._cont else None


def _sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_steps_from_a_predicted_end_on_do_not_count():
    # margins 2, 1, -3, -5; the episode is predicted to end with the third step (c = 0.2)
    chunk = torch.tensor([[[2.0, 1.0], [1.0, 1.0], [-3.0, 0.2], [-5.0, 1.0]]])
    start = torch.zeros(1, 2)
    got = chunk_max_failure_probability(_Scripted(), start, chunk, temperature=1.0)
    assert got.item() == pytest.approx(_sigmoid(-1.0))  # the worst of the first two steps: l = 1
    plain = chunk_max_failure_probability(_Scripted(continuation=False), start, chunk, temperature=1.0)
    assert plain.item() == pytest.approx(_sigmoid(5.0))  # without a head: l = -5 counts
    # an end at the first step leaves nothing to fear; a NaN continuation never ends a rollout (fails closed)
    first = chunk.clone()
    first[0, 0, 1] = 0.0
    assert chunk_max_failure_probability(_Scripted(), start, first).item() == 0.0
    nan = chunk.clone()
    nan[0, 2, 1] = float("nan")
    assert chunk_max_failure_probability(_Scripted(), start, nan).item() == pytest.approx(_sigmoid(5.0))
