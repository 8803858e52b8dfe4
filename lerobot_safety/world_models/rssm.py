"""DreamerV3-style recurrent state-space model (RSSM) with a failure-margin head, in pure PyTorch.

This module has no LeRobot dependency: the LeRobot policy type ``safety_rssm`` wraps it for training with
the stock ``lerobot-train``, and the diagnostics, shields and the HJ filter use it directly through the
batched API below (every tensor is ``[B, T, ...]`` or ``[B, ...]``).

Notation and action convention
------------------------------
The datasets store, in frame ``t``, the observation ``o_t``, the action ``a_t`` applied *after* observing
``o_t`` and the safety label of ``o_t``. The model is causal in that convention::

    embedding       e_t = concat_m Enc_m(o_t^m)                       m in input_modalities
    deterministic   h_t = GRU(h_{t-1}, x_t),  x_t = SiLU(LN(W_z z_{t-1} + W_a a_{t-1} + b))
    prior           p(z_t | h_t)      = N(mu_p(h_t), sigma_p(h_t))
    posterior       q(z_t | h_t, e_t) = N(mu_q(h_t, e_t), sigma_q(h_t, e_t))
    feature         f_t = concat(h_t, z_t)                             size deter + stoch
    decoders        x^_t^m = Dec_m(f_t)                                m in reconstruction_targets
    failure margin  l(f_t) = MLP_l(f_t)  (or MLP_l(z_t): margin_input)   unsafe <=> l(f_t) < 0

with ``sigma = softplus(raw) + min_std`` (output biases initialised so that ``sigma = init_std`` at first: a
small initial noise lets the margin and decoders see the observation through ``z`` from the start) and the
initial state ``h_{-1} = 0, z_{-1} = 0, a_{-1} = 0``
(the action before the first frame is the zero action in the model's action units). So ``h_t`` summarises
``o_{<t}`` and ``a_{<t}``, the posterior adds ``o_t``, and imagination from the posterior state at ``t``
under ``a_t, a_{t+1}, ...`` yields the prior states at ``t+1, t+2, ...``.

Image encoders and decoders follow DreamerV3: per modality a CNN of ``len(cnn_multipliers)`` stride-2
convolutions (kernel 4) with ``cnn_depth * multiplier`` channels, a norm (``cnn_norm``) and SiLU, flattened
into an MLP (``mlp_layers`` x ``mlp_units``, LayerNorm, SiLU); decoders are the mirrored transposed CNNs
(image targets) or MLPs (vector targets). Vector modalities (proprioceptive ``state``) use MLPs.

Normalisation: every image modality has its own per-channel ``(mean, std)`` buffers, applied as
``(x - mean) / std`` to images in ``[0, 1]``; the default is DreamerV3's fixed ``x - 0.5``. Images are
reconstructed in that normalised space and :meth:`RSSM.decode` maps them back to ``[0, 1]``. Vector
modalities and actions are used in the units they are given (the LeRobot preprocessor standardises them
with dataset statistics).

Training objective (per valid frame; pad frames are masked out everywhere)::

    L_rec^m  = || x^_t^m - norm_m(o_t^m) ||^2                          summed over pixels (DreamerV3 MSE)
    L_dyn    = max(free_nats, KL[ sg(q_t) || p_t ])                     trains the prior
    L_rep    = max(free_nats, KL[ q_t || sg(p_t) ])                     trains the representation
    L_margin = mean_{safe t} ReLU(delta - l(f_t)) + mean_{unsafe t} ReLU(delta + l(f_t))
    L_os     = the same hinge on the prior features f_{t+k|t} imagined k = 1..K steps from the posterior
               at t under a_t .. a_{t+k-1}, against the label of frame t+k     (margin_overshoot = K > 0)
    L_os_kl  = mean max(free_nats, KL[ sg(q_{t+k}) || p_{t+k|t} ])     (the same imagined states; kl_overshoot_scale)
    L        = sum_m beta_rec L_rec^m + beta_dyn L_dyn + beta_rep L_rep + beta_margin (L_margin + beta_os L_os)
               + beta_os_kl L_os_kl

``sg`` is the stop-gradient; the margin loss is backpropagated through the whole world model (no
stop-gradient on ``f_t``) and the margin head has its own parameter group (learning rate).

Performance notes: all frames of a batch are encoded (and decoded) in one CNN call each (channels-last
inputs optional, ``channels_last``); the action and embedding projections of the GRU input and of the posterior are computed
for all steps before the recurrence; the recurrence uses the fused ``torch.gru_cell`` kernel with weights
fetched once; the prior of a filtered sequence is computed after the loop, batched over time. The only
Python loop is the recurrence itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_safety.world_models.base import STATE_MODALITY, LatentWorldModel, check_frame_skip

__all__ = [
    "CNN_NORMS",
    "RSSM",
    "STATE_MODALITY",
    "LatentState",
    "RSSMConfig",
    "RSSMHyperParams",
    "RSSMLossOutput",
    "RSSMWorldModel",
    "conv_norm",
    "diag_gaussian_kl",
    "hinge_margin_loss",
    "margin_sign_metrics",
]


CNN_NORMS = ("channel", "group")
# Inputs of the margin head l: "features" = f_t = concat(h_t, z_t), or "stoch" = z_t alone. The current
# observation enters the latent only through z_t (h_t is computed before o_t is seen), and z_t still
# depends on the history through the posterior / prior nets that read h_t. Reading z_t alone makes the
# hinge gradient reach the encoders without competing with 128-512 deterministic dimensions. The README's
# "Design notes" give what each choice measured.
MARGIN_INPUTS = ("features", "stoch")
"""Norm after every (transposed) convolution: ``channel`` = DreamerV3's LayerNorm over the channels of each
pixel (the default), ``group`` = GroupNorm with one group (LayerNorm over C, H, W of each map; used by the
shipped configs, see :func:`conv_norm`). Both have a weight and a bias of shape ``[C]``, so a checkpoint
always loads with the norm its config names."""


# --------------------------------------------------------------------------------------------- config
@dataclass
class RSSMHyperParams:
    """Architecture and loss hyper-parameters of :class:`RSSM` (defaults: the paper profile of METHOD.md).

    Declared once, here: :class:`RSSMConfig` and the LeRobot policy config ``SafetyRSSMConfig`` both
    inherit these fields (so ``--policy.<field>`` of ``lerobot-train`` sets them). See the module
    docstring for their meaning.
    """

    # encoder / decoder
    cnn_depth: int = 32
    cnn_multipliers: list[int] = field(default_factory=lambda: [1, 2, 4, 8])
    # "channel" (DreamerV3's per-pixel LayerNorm) or "group" (LayerNorm over each whole map): the shipped
    # configs use "group", which keeps the IR brightness of the small vehicle and learned the heat cue much
    # faster in our runs; "channel" stays the default so that older configs keep their meaning.
    cnn_norm: str = "channel"
    # Append each image input's per-channel maximum and mean (of the normalised image) to its embedding: the
    # CNN's norms make its features nearly invariant to the absolute brightness of a small object (a hot
    # vehicle in IR), which these two global statistics carry directly. See ImageEncoder.
    cnn_intensity_skip: bool = False
    mlp_layers: int = 5
    mlp_units: int = 512
    # latent dynamics
    deter: int = 512
    stoch: int = 32
    hidden: int = 512
    min_std: float = 0.1
    init_std: float = 0.2
    # failure margin head (2 layers: Linear-LN-SiLU-Linear)
    margin_units: int = 512
    # what the margin head reads: "features" = concat(deter, stoch) (DreamerV3 heads), or "stoch" = the
    # stochastic state alone, where each observation enters the latent. See MARGIN_INPUTS.
    margin_input: str = "features"
    # loss (DreamerV3: dyn 0.5, rep 0.1, free bits 1 nat)
    margin_delta: float = 1.0
    free_nats: float = 1.0
    kl_dyn_scale: float = 0.5
    kl_rep_scale: float = 0.1
    recon_scale: float = 1.0
    margin_scale: float = 1.0
    # Margin overshooting: the hinge loss also on the prior states imagined 1..K steps open loop from every
    # posterior of the window under the recorded actions (K = 0: off), weighted by margin_scale *
    # overshoot_scale. It trains the dynamics to carry the failure margin forward, which filtering alone
    # never asks for (each step's posterior re-reads the observation).
    margin_overshoot: int = 0
    overshoot_scale: float = 1.0
    # ... and, weighted by kl_overshoot_scale (0: off), KL[sg(q_{t+k}) || p_{t+k|t}] with free_nats: the imagined
    # prior against the posterior of the frame it stands for (latent overshooting, as in PlaNet / DreamerV1).
    kl_overshoot_scale: float = 0.0
    # Continuation head (DreamerV3's "cont"): c(f) = P(the episode goes on through the world-model step that
    # led to f), a 2-layer MLP (margin_units) on the prior features, trained with a binary cross-entropy
    # weighted by continue_scale (the two classes' means, summed): 1 on every real frame, 0 on the first frame
    # past the end of an episode that the env *terminated* (left its valid state space; labels:
    # observation.terminal). Imagination past such an end has no data behind it; the HJ filter's rollouts
    # stop there (see lerobot_safety.hj).
    continue_head: bool = False
    continue_scale: float = 1.0

    def hyper_params(self) -> dict[str, Any]:
        """The fields of :class:`RSSMHyperParams` of this config (e.g. to build an :class:`RSSMConfig`)."""
        return {f.name: getattr(self, f.name) for f in fields(RSSMHyperParams)}

    def check_hyper_params(self) -> None:
        """Raise ``ValueError`` naming the first invalid hyper-parameter."""
        for name, value in (("deter", self.deter), ("stoch", self.stoch), ("hidden", self.hidden),
                            ("cnn_depth", self.cnn_depth), ("margin_units", self.margin_units)):
            if value < 1:
                raise ValueError(f"{name} must be >= 1, got {value}")
        if self.mlp_layers < 0 or self.mlp_units < 1:
            raise ValueError(f"mlp_layers must be >= 0 and mlp_units >= 1, got {self.mlp_layers}, {self.mlp_units}")
        if self.cnn_norm not in CNN_NORMS:
            raise ValueError(f"cnn_norm must be one of {CNN_NORMS}, got {self.cnn_norm!r}")
        if self.margin_input not in MARGIN_INPUTS:
            raise ValueError(f"margin_input must be one of {MARGIN_INPUTS}, got {self.margin_input!r}")
        if not self.cnn_multipliers or min(self.cnn_multipliers) < 1:
            raise ValueError(f"cnn_multipliers must be positive, got {self.cnn_multipliers}")
        if self.min_std <= 0 or self.init_std <= self.min_std or self.free_nats < 0 or self.margin_delta < 0:
            raise ValueError("need 0 < min_std < init_std and free_nats, margin_delta >= 0")
        if self.margin_overshoot < 0 or self.overshoot_scale < 0 or self.kl_overshoot_scale < 0:
            raise ValueError("margin_overshoot, overshoot_scale and kl_overshoot_scale must be >= 0, got "
                             f"{self.margin_overshoot}, {self.overshoot_scale}, {self.kl_overshoot_scale}")
        if self.continue_scale < 0:
            raise ValueError(f"continue_scale must be >= 0, got {self.continue_scale}")


@dataclass
class RSSMConfig(RSSMHyperParams):
    """:class:`RSSMHyperParams` plus the shapes of one model (``cnn_multipliers`` is stored as a tuple).

    ``image_shapes`` maps every image modality the model touches (inputs and reconstruction targets) to
    its ``(C, H, W)``; ``vector_dims`` does the same for vector modalities (e.g. ``{"state": 4}``).
    ``input_modalities`` and ``reconstruction_targets`` name keys of either dict.
    """

    action_dim: int = field(kw_only=True)
    image_shapes: Mapping[str, tuple[int, int, int]] = field(default_factory=dict)
    vector_dims: Mapping[str, int] = field(default_factory=dict)
    input_modalities: tuple[str, ...] = ("rgb",)
    reconstruction_targets: tuple[str, ...] = ("rgb",)
    # CPU memory layout of the CNN inputs (a speed choice, not a hyper-parameter of the model)
    channels_last: bool = True

    def __post_init__(self) -> None:
        self.image_shapes = {k: tuple(int(s) for s in v) for k, v in self.image_shapes.items()}
        self.vector_dims = {k: int(v) for k, v in self.vector_dims.items()}
        self.input_modalities = tuple(self.input_modalities)
        self.reconstruction_targets = tuple(self.reconstruction_targets)
        self.cnn_multipliers = tuple(int(m) for m in self.cnn_multipliers)
        known = set(self.image_shapes) | set(self.vector_dims)
        overlap = set(self.image_shapes) & set(self.vector_dims)
        if overlap:
            raise ValueError(f"modalities {sorted(overlap)} are declared both as images and as vectors")
        if not self.input_modalities:
            raise ValueError("the RSSM needs at least one input modality")
        if len(set(self.input_modalities)) != len(self.input_modalities) or len(
            set(self.reconstruction_targets)
        ) != len(self.reconstruction_targets):
            raise ValueError("input_modalities and reconstruction_targets must not repeat a modality")
        for what, names in (("input modality", self.input_modalities), ("reconstruction target", self.reconstruction_targets)):
            for name in names:
                if name not in known:
                    raise ValueError(
                        f"{what} {name!r} has no declared shape; image modalities: {sorted(self.image_shapes)}, "
                        f"vector modalities: {sorted(self.vector_dims)}"
                    )
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        self.check_hyper_params()
        stride = 2 ** len(self.cnn_multipliers)
        for name, (c, h, w) in self.image_shapes.items():
            if c < 1 or h % stride or w % stride:
                raise ValueError(
                    f"image modality {name!r} has shape {(c, h, w)}: height and width must be multiples of "
                    f"2**len(cnn_multipliers) = {stride} (one stride-2 convolution per multiplier)"
                )

    @property
    def feature_dim(self) -> int:
        """Size of the latent feature ``concat(h, z)``."""
        return self.deter + self.stoch


# ---------------------------------------------------------------------------------------------- state
class LatentState(NamedTuple):
    """An RSSM latent state (or a batch / sequence of them): every field has shape ``[*batch, dim]``.

    ``deter`` is ``h``; ``stoch`` is the sample (or mean) ``z``; ``mean`` / ``std`` are the parameters of
    the Gaussian ``z`` was drawn from (prior or posterior).
    """

    deter: Tensor
    stoch: Tensor
    mean: Tensor
    std: Tensor

    @property
    def batch_shape(self) -> torch.Size:
        return self.deter.shape[:-1]

    def map(self, fn: Callable[[Tensor], Tensor]) -> LatentState:
        """Apply ``fn`` to every field (e.g. ``lambda x: x[:, -1]``, ``Tensor.detach``)."""
        return LatentState(*(fn(x) for x in self))

    def detach(self) -> LatentState:
        return self.map(Tensor.detach)

    def flatten(self) -> LatentState:
        """Merge all batch dimensions into one: ``[B, T, d] -> [B*T, d]`` (e.g. to imagine from every step)."""
        return self.map(lambda x: x.reshape(-1, x.shape[-1]))

    @staticmethod
    def stack(states: Sequence[LatentState], dim: int = 1) -> LatentState:
        return LatentState(*(torch.stack(fields, dim) for fields in zip(*states, strict=True)))


# ------------------------------------------------------------------------------------------- helpers
def diag_gaussian_kl(mean_q: Tensor, std_q: Tensor, mean_p: Tensor, std_p: Tensor) -> Tensor:
    """``KL[N(mean_q, std_q) || N(mean_p, std_p)]`` of diagonal Gaussians, summed over the last dim::

    KL = sum_d log(s_p / s_q) + (s_q^2 + (m_q - m_p)^2) / (2 s_p^2) - 1/2
    """
    var_ratio = (std_q / std_p).square()
    mahalanobis = ((mean_q - mean_p) / std_p).square()
    return 0.5 * (var_ratio + mahalanobis - 1.0 - var_ratio.log()).sum(-1)


def hinge_margin_loss(margin: Tensor, unsafe: Tensor, mask: Tensor, delta: float) -> Tensor:
    """``mean_safe ReLU(delta - l) + mean_unsafe ReLU(delta + l)`` over the frames where ``mask`` holds.

    A class that is absent from the masked frames contributes 0.
    """
    mask = mask.to(margin.dtype)
    unsafe_w = unsafe.to(margin.dtype) * mask
    safe_w = mask - unsafe_w
    safe_term = (F.relu(delta - margin) * safe_w).sum() / safe_w.sum().clamp_min(1.0)
    unsafe_term = (F.relu(delta + margin) * unsafe_w).sum() / unsafe_w.sum().clamp_min(1.0)
    return safe_term + unsafe_term


def _masked_mean(x: Tensor, weight: Tensor, denom: Tensor) -> Tensor:
    return (x * weight).sum() / denom


class ChannelLayerNorm(nn.LayerNorm):
    """LayerNorm over the channel dimension of ``[N, C, H, W]`` maps (DreamerV3's image norm).

    For channels-last inputs the NHWC permutation is a free view, so this costs one fused LayerNorm.
    """

    def forward(self, x: Tensor) -> Tensor:
        return super().forward(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)


def conv_norm(kind: str, channels: int) -> nn.Module:
    """The norm layer of :data:`CNN_NORMS`.

    ``channel`` normalises each pixel's channel vector, which removes the absolute intensity of an isolated
    blob on a dark background (e.g. a hot vehicle in IR); ``group`` (one group) keeps intensities relative
    to the whole map and learned the IR heat cue markedly faster in our Thermal Unicycle experiments.
    """
    return nn.GroupNorm(1, channels) if kind == "group" else ChannelLayerNorm(channels)


def _mlp(in_dim: int, layers: int, units: int) -> tuple[nn.Sequential, int]:
    """``layers`` x (Linear, LayerNorm, SiLU); returns the module and its output size."""
    modules: list[nn.Module] = []
    for _ in range(layers):
        modules += [nn.Linear(in_dim, units, bias=False), nn.LayerNorm(units), nn.SiLU()]
        in_dim = units
    return nn.Sequential(*modules), in_dim


def _scalar_head(in_dim: int, units: int) -> nn.Sequential:
    """``Linear -> LayerNorm -> SiLU -> Linear(1)``: the margin and continuation heads."""
    return nn.Sequential(nn.Linear(in_dim, units), nn.LayerNorm(units), nn.SiLU(), nn.Linear(units, 1))


class ImageNormalizer(nn.Module):
    """Per-channel ``(x - mean) / std`` of one image modality, with the inverse for decoded images."""

    def __init__(self, channels: int):
        super().__init__()
        self.register_buffer("mean", torch.full((channels, 1, 1), 0.5))
        self.register_buffer("std", torch.ones(channels, 1, 1))

    def set_stats(self, mean: Tensor | Sequence[float], std: Tensor | Sequence[float]) -> None:
        mean = torch.as_tensor(mean, dtype=torch.float32).reshape(-1, 1, 1)
        std = torch.as_tensor(std, dtype=torch.float32).reshape(-1, 1, 1)
        if mean.shape != self.mean.shape or std.shape != self.std.shape:
            raise ValueError(f"expected per-channel stats of shape {tuple(self.mean.shape)}, got {tuple(mean.shape)}")
        if not torch.all(std > 0):
            raise ValueError(f"image std must be positive, got {std.flatten().tolist()}")
        self.mean.copy_(mean)
        self.std.copy_(std)

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std

    def inverse(self, x: Tensor) -> Tensor:
        return x * self.std + self.mean


class ImageEncoder(nn.Module):
    """DreamerV3 CNN (stride-2 conv k4, channel LN, SiLU) flattened into an MLP: ``[N, C, H, W] -> [N, E]``.

    ``intensity_skip``: the embedding is ``concat(MLP(CNN(x)), max_hw x, mean_hw x)`` (per channel of the
    normalised input ``x``): ``2 C`` more features than without it.
    """

    def __init__(self, shape: tuple[int, int, int], depth: int, multipliers: Sequence[int], mlp_layers: int,
                 mlp_units: int, norm: str = "channel", intensity_skip: bool = False):
        super().__init__()
        c, h, w = shape
        self.intensity_skip = bool(intensity_skip)
        skip = 2 * c if self.intensity_skip else 0
        layers: list[nn.Module] = []
        for mult in multipliers:
            layers += [nn.Conv2d(c, depth * mult, 4, stride=2, padding=1, bias=False),
                       conv_norm(norm, depth * mult), nn.SiLU()]
            c = depth * mult
        self.cnn = nn.Sequential(*layers)
        stride = 2 ** len(multipliers)
        self.mlp, self.out_dim = _mlp(c * (h // stride) * (w // stride), mlp_layers, mlp_units)
        self.out_dim += skip

    def forward(self, x: Tensor) -> Tensor:
        y = self.cnn(x)
        # Flatten in NHWC order: a free view for channels-last maps (the Linear learns the order).
        y = self.mlp(y.permute(0, 2, 3, 1).flatten(1))
        if self.intensity_skip:
            y = torch.cat([y, x.amax((2, 3)), x.mean((2, 3))], -1)
        return y


class ImageDecoder(nn.Module):
    """DreamerV3 image decoder: Linear to the coarsest map, then mirrored stride-2 transposed convs."""

    def __init__(self, feature_dim: int, shape: tuple[int, int, int], depth: int, multipliers: Sequence[int],
                 norm: str = "channel"):
        super().__init__()
        c_out, h, w = shape
        stride = 2 ** len(multipliers)
        self.h0, self.w0 = h // stride, w // stride
        channels = [depth * m for m in multipliers]
        self.c0 = channels[-1]
        self.linear = nn.Linear(feature_dim, self.c0 * self.h0 * self.w0)
        layers: list[nn.Module] = [conv_norm(norm, self.c0), nn.SiLU()]
        for c_in, c_next in zip(channels[::-1], channels[::-1][1:], strict=False):
            layers += [nn.ConvTranspose2d(c_in, c_next, 4, stride=2, padding=1, bias=False),
                       conv_norm(norm, c_next), nn.SiLU()]
        layers.append(nn.ConvTranspose2d(channels[0], c_out, 4, stride=2, padding=1))
        self.deconv = nn.Sequential(*layers)

    def forward(self, feat: Tensor) -> Tensor:
        x = self.linear(feat).reshape(-1, self.h0, self.w0, self.c0).permute(0, 3, 1, 2)  # channels-last view
        return self.deconv(x)


class VectorDecoder(nn.Module):
    """MLP decoder of a vector modality."""

    def __init__(self, feature_dim: int, dim: int, mlp_layers: int, mlp_units: int):
        super().__init__()
        self.mlp, hidden = _mlp(feature_dim, mlp_layers, mlp_units)
        self.out = nn.Linear(hidden, dim)

    def forward(self, feat: Tensor) -> Tensor:
        return self.out(self.mlp(feat))


class _GaussianHead(nn.Module):
    """``Linear(in) -> LN -> SiLU -> Linear -> (mean, softplus(raw) + min_std)`` (prior / posterior net).

    The RSSM splits the first layer's weight by input block to precompute the recurrence-free part."""

    def __init__(self, in_dim: int, hidden: int, stoch: int, init_std: float, min_std: float):
        super().__init__()
        self.inp = nn.Linear(in_dim, hidden)
        self.norm = nn.LayerNorm(hidden)
        self.out = nn.Linear(hidden, 2 * stoch)
        with torch.no_grad():  # softplus(bias) + min_std = init_std for a zero input
            self.out.bias[stoch:] = math.log(math.expm1(init_std - min_std))


@dataclass
class RSSMLossOutput:
    """Result of :meth:`RSSM.loss`: the scalar loss, detached scalar metrics and the filtered states."""

    loss: Tensor
    metrics: dict[str, Tensor]
    posterior: LatentState
    prior: LatentState
    margin: Tensor  # l(f_t) on the posterior features, [B, T]


# ---------------------------------------------------------------------------------------------- model
class RSSM(nn.Module):
    """DreamerV3-style RSSM with per-modality encoders/decoders and a failure-margin head.

    See the module docstring for the equations and the action convention. Observations are dicts
    ``{modality: Tensor[B, T, *shape]}`` with images in ``[0, 1]`` (``[B, T, C, H, W]``) and vectors as
    ``[B, T, D]``; only ``config.input_modalities`` are read by the latent, the reconstruction targets are
    read only by :meth:`loss`.
    """

    def __init__(self, config: RSSMConfig):
        super().__init__()
        self.config = cfg = config
        self.normalizers = nn.ModuleDict({m: ImageNormalizer(s[0]) for m, s in cfg.image_shapes.items()})
        self.encoders = nn.ModuleDict()
        for m in cfg.input_modalities:
            if m in cfg.image_shapes:
                self.encoders[m] = ImageEncoder(cfg.image_shapes[m], cfg.cnn_depth, cfg.cnn_multipliers,
                                                cfg.mlp_layers, cfg.mlp_units, cfg.cnn_norm, cfg.cnn_intensity_skip)
            else:
                self.encoders[m] = _mlp(cfg.vector_dims[m], max(cfg.mlp_layers, 1), cfg.mlp_units)[0]
        self.embed_dim = sum(self._encoder_out_dim(m) for m in cfg.input_modalities)
        # Sequence model: GRU input x = SiLU(LN(W [z, a] + b)), then a fused GRU cell.
        self.img_in = nn.Linear(cfg.stoch + cfg.action_dim, cfg.hidden)
        self.img_in_norm = nn.LayerNorm(cfg.hidden)
        self.gru = nn.GRUCell(cfg.hidden, cfg.deter)
        self.prior_net = _GaussianHead(cfg.deter, cfg.hidden, cfg.stoch, cfg.init_std, cfg.min_std)
        self.posterior_net = _GaussianHead(cfg.deter + self.embed_dim, cfg.hidden, cfg.stoch, cfg.init_std, cfg.min_std)
        self.decoders = nn.ModuleDict()
        for m in cfg.reconstruction_targets:
            if m in cfg.image_shapes:
                self.decoders[m] = ImageDecoder(cfg.feature_dim, cfg.image_shapes[m], cfg.cnn_depth, cfg.cnn_multipliers,
                                                cfg.cnn_norm)
            else:
                self.decoders[m] = VectorDecoder(cfg.feature_dim, cfg.vector_dims[m], cfg.mlp_layers, cfg.mlp_units)
        margin_in = cfg.feature_dim if cfg.margin_input == "features" else cfg.stoch
        self.margin_head = _scalar_head(margin_in, cfg.margin_units)
        # built last, and only when asked for: models without it keep their parameters and initialisation
        self.continue_head = _scalar_head(cfg.feature_dim, cfg.margin_units) if cfg.continue_head else None

    def _encoder_out_dim(self, modality: str) -> int:
        enc = self.encoders[modality]
        return enc.out_dim if isinstance(enc, ImageEncoder) else self.config.mlp_units

    # ------------------------------------------------------------------------------ parameters
    def margin_parameters(self) -> list[nn.Parameter]:
        """Parameters of the failure-margin head ``l`` (own learning rate)."""
        return list(self.margin_head.parameters())

    def world_model_parameters(self) -> list[nn.Parameter]:
        """Every trainable parameter except the margin head's."""
        head = {id(p) for p in self.margin_head.parameters()}
        return [p for p in self.parameters() if id(p) not in head]

    def set_image_normalization(self, modality: str, mean: Tensor | Sequence[float], std: Tensor | Sequence[float]) -> None:
        """Use per-channel ``(mean, std)`` (e.g. dataset statistics) for ``modality`` instead of ``(0.5, 1)``."""
        if modality not in self.normalizers:
            raise KeyError(f"unknown image modality {modality!r}; known: {sorted(self.normalizers)}")
        self.normalizers[modality].set_stats(mean, std)

    # ------------------------------------------------------------------------------ state basics
    def initial_state(self, batch_size: int, device: torch.device | str | None = None,
                      dtype: torch.dtype | None = None) -> LatentState:
        """The state before the first frame: ``h = 0, z = 0`` (``mean = 0, std = 1``), shape ``[B, d]``."""
        ref = self.img_in.weight
        kw = {"device": device or ref.device, "dtype": dtype or ref.dtype}
        deter = torch.zeros(batch_size, self.config.deter, **kw)
        stoch = torch.zeros(batch_size, self.config.stoch, **kw)
        return LatentState(deter, stoch, torch.zeros_like(stoch), torch.ones_like(stoch))

    @staticmethod
    def features(state: LatentState) -> Tensor:
        """``f = concat(h, z)``, shape ``[..., deter + stoch]``."""
        return torch.cat([state.deter, state.stoch], -1)

    def margin(self, features: Tensor) -> Tensor:
        """Failure margin ``l(f)``, shape ``features.shape[:-1]``; ``l < 0`` means predicted unsafe.

        Always takes the full features ``concat(deter, stoch)``; with ``margin_input="stoch"`` the head
        reads their stochastic part only."""
        if self.config.margin_input == "stoch":
            features = features[..., -self.config.stoch :]
        return self.margin_head(features).squeeze(-1)

    def continue_logit(self, features: Tensor) -> Tensor:
        """Logit of ``c(f)``, shape ``features.shape[:-1]``: ``> 0`` predicts that the episode goes on through
        the world-model step that led to ``f`` (``ValueError`` if the model has no continuation head)."""
        if self.continue_head is None:
            raise ValueError("this RSSM has no continuation head (continue_head=False)")
        return self.continue_head(features).squeeze(-1)

    def _sample(self, sample: bool | None) -> bool:
        return self.training if sample is None else bool(sample)

    # ------------------------------------------------------------------------------ encoding
    def encode(self, obs: Mapping[str, Tensor]) -> Tensor:
        """Embed every frame at once: ``{m: [B, T, *shape]} -> [B, T, embed_dim]`` (input modalities only)."""
        cfg = self.config
        embeds, lead = [], None
        for m in cfg.input_modalities:
            if m not in obs:
                raise KeyError(f"observation modality {m!r} is missing; got {sorted(obs)}")
            x = obs[m]
            shape = cfg.image_shapes.get(m) or (cfg.vector_dims[m],)
            if x.dim() < len(shape) + 1 or tuple(x.shape[-len(shape):]) != tuple(shape):
                raise ValueError(f"modality {m!r} must have shape [..., {', '.join(map(str, shape))}], got {tuple(x.shape)}")
            batch = x.shape[: -len(shape)]
            if lead is None:
                lead = batch
            elif batch != lead:
                raise ValueError(f"modality {m!r} has batch shape {tuple(batch)}, others {tuple(lead)}")
            embeds.append(self.encode_modality(m, x.reshape(-1, *shape)).reshape(*batch, -1))
        return torch.cat(embeds, -1)

    def encode_modality(self, modality: str, x: Tensor) -> Tensor:
        """The encoder branch of one input modality on flat frames ``[N, *shape] -> [N, E_m]``
        (``Enc_m(norm_m(o^m))`` for images): the part of ``e_t`` this modality contributes."""
        if modality not in self.encoders:
            raise KeyError(f"{modality!r} is not an input modality; inputs: {list(self.encoders)}")
        if modality in self.config.image_shapes:
            x = self.normalizers[modality](x.to(self.img_in.weight.dtype))
            if self.config.channels_last:
                x = x.contiguous(memory_format=torch.channels_last)
        return self.encoders[modality](x)

    # ------------------------------------------------------------------------------ filtering
    def observe(
        self,
        obs: Mapping[str, Tensor],
        actions: Tensor,
        is_first: Tensor | None = None,
        state: LatentState | None = None,
        prev_action: Tensor | None = None,
        sample: bool | None = None,
    ) -> tuple[LatentState, LatentState]:
        """Filter a batch of sequences into posterior and prior states, both ``[B, T, ...]``.

        ``actions[:, t]`` is ``a_t``, applied after ``o_t`` (dataset convention): step ``t`` consumes
        ``a_{t-1}``, so the last action is not used. ``state`` / ``prev_action`` continue from an earlier
        posterior and the action taken after it (default: :meth:`initial_state` and the zero action).
        ``is_first[b, t]`` (bool ``[B, T]``) resets the state and previous action to zero before step ``t``.
        ``sample``: draw ``z`` from the posterior (default: in training mode) or use its mean.
        """
        embed = self.encode(obs)
        if actions.shape[:2] != embed.shape[:2]:
            raise ValueError(f"actions {tuple(actions.shape)} do not match observations {tuple(embed.shape[:2])}")
        first = torch.zeros_like(actions[:, :1]) if prev_action is None else prev_action[:, None].to(actions)
        prev_actions = torch.cat([first, actions[:, :-1]], 1)
        return self._filter(embed, prev_actions, is_first, state, self._sample(sample))

    def filter_step(
        self,
        state: LatentState | None,
        obs: Mapping[str, Tensor],
        prev_action: Tensor | None,
        is_first: Tensor | None = None,
        sample: bool | None = None,
    ) -> tuple[LatentState, LatentState]:
        """One online filtering step: ``(h_{t-1}, z_{t-1}), a_{t-1}, o_t -> (posterior_t, prior_t)``, ``[B, ...]``.

        ``obs`` holds single frames ``{m: [B, *shape]}``; ``state=None`` / ``prev_action=None`` mean the
        first step of an episode. Shields keep the returned posterior across env steps.
        """
        embed = self.encode({m: x[:, None] for m, x in obs.items()})
        batch = embed.shape[0]
        if prev_action is None:
            prev_action = embed.new_zeros(batch, self.config.action_dim)
        first = None if is_first is None else torch.as_tensor(is_first, device=embed.device).reshape(batch, 1).bool()
        post, prior = self._filter(embed, prev_action.to(embed)[:, None], first, state, self._sample(sample))
        return post.map(lambda x: x[:, 0]), prior.map(lambda x: x[:, 0])

    def _filter(self, embed: Tensor, prev_actions: Tensor, is_first: Tensor | None, state: LatentState | None,
                sample: bool) -> tuple[LatentState, LatentState]:
        cfg = self.config
        batch, steps = embed.shape[:2]
        if state is None:
            state = self.initial_state(batch, embed.device, embed.dtype)
        h, z = state.deter, state.stoch
        keep = None
        if is_first is not None:
            keep = (~is_first.bool()).to(embed.dtype)[..., None]  # [B, T, 1]
            prev_actions = prev_actions * keep
            keep = keep.transpose(0, 1)
        # Precompute, for all steps at once, the parts of the two first layers that do not depend on the
        # recurrence: W_a a_{t-1} + b (GRU input) and W_e e_t + b (posterior).
        w_in = self.img_in.weight
        w_z, w_a = w_in[:, : cfg.stoch], w_in[:, cfg.stoch :]
        a_proj = F.linear(prev_actions, w_a, self.img_in.bias).transpose(0, 1).contiguous()
        post = self.posterior_net
        w_ph, w_pe = post.inp.weight[:, : cfg.deter], post.inp.weight[:, cfg.deter :]
        e_proj = F.linear(embed, w_pe, post.inp.bias).transpose(0, 1).contiguous()
        w_z_t, w_ph_t = w_z.t(), w_ph.t()
        w_out_t, b_out = post.out.weight.t(), post.out.bias
        ln_in, ln_post = self.img_in_norm, post.norm
        gru = self.gru
        noise = torch.randn(steps, batch, cfg.stoch, device=embed.device, dtype=embed.dtype) if sample else None
        hs, zs, means, stds = [], [], [], []
        for t in range(steps):
            if keep is not None:
                h, z = h * keep[t], z * keep[t]
            x = F.silu(F.layer_norm(torch.addmm(a_proj[t], z, w_z_t), ln_in.normalized_shape, ln_in.weight, ln_in.bias, ln_in.eps))
            h = torch.gru_cell(x, h, gru.weight_ih, gru.weight_hh, gru.bias_ih, gru.bias_hh)
            p = F.silu(F.layer_norm(torch.addmm(e_proj[t], h, w_ph_t), ln_post.normalized_shape, ln_post.weight, ln_post.bias, ln_post.eps))
            mean, raw = torch.addmm(b_out, p, w_out_t).chunk(2, -1)
            std = F.softplus(raw) + cfg.min_std
            z = torch.addcmul(mean, std, noise[t]) if sample else mean
            hs.append(h)
            zs.append(z)
            means.append(mean)
            stds.append(std)
        deter = torch.stack(hs, 1)
        posterior = LatentState(deter, torch.stack(zs, 1), torch.stack(means, 1), torch.stack(stds, 1))
        prior_mean, prior_std = self._gaussian(self.prior_net, deter)  # batched over time, off the loop
        prior_z = prior_mean + prior_std * torch.randn_like(prior_std) if sample else prior_mean
        return posterior, LatentState(deter, prior_z, prior_mean, prior_std)

    def _gaussian(self, head: _GaussianHead, x: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = head.out(F.silu(head.norm(head.inp(x)))).chunk(2, -1)
        return mean, F.softplus(raw) + self.config.min_std

    # ------------------------------------------------------------------------------ imagination
    def imagine(self, start: LatentState, actions: Tensor, sample: bool | None = None) -> LatentState:
        """Open-loop prior rollout from ``B`` start states under ``actions[B, H, A]``.

        ``actions[:, k]`` is applied in the ``k``-th imagined step, so from the posterior at time ``t`` and
        ``a_t, ..., a_{t+H-1}`` this returns the prior states at ``t+1, ..., t+H`` as ``[B, H, ...]``.
        """
        cfg = self.config
        if actions.dim() != 3 or actions.shape[0] != start.deter.shape[0] or actions.shape[-1] != cfg.action_dim:
            raise ValueError(f"actions must be [B={start.deter.shape[0]}, H, {cfg.action_dim}], got {tuple(actions.shape)}")
        a_proj = F.linear(actions.to(start.deter), self.img_in.weight[:, cfg.stoch :], self.img_in.bias)
        a_proj = a_proj.transpose(0, 1).contiguous()
        step = self._imagine_step_fn(self._sample(sample))
        h, z = start.deter, start.stoch
        states = []
        for k in range(actions.shape[1]):
            h, z, mean, std = step(h, z, a_proj[k])
            states.append(LatentState(h, z, mean, std))
        return LatentState.stack(states, 1)

    def imagine_with_policy(
        self,
        start: LatentState,
        policy_fn: Callable[[Tensor], Tensor],
        horizon: int,
        sample: bool | None = None,
    ) -> tuple[LatentState, Tensor]:
        """Closed-loop prior rollout: ``a_k = policy_fn(f_k)`` on the feature of state ``k`` (``k = 0`` is the
        start), then step. Returns the imagined states ``[B, H, ...]`` (times ``1..H``) and actions ``[B, H, A]``."""
        cfg = self.config
        w_a_t = self.img_in.weight[:, cfg.stoch :].t()
        step = self._imagine_step_fn(self._sample(sample))
        state, states, actions = start, [], []
        for _ in range(horizon):
            action = policy_fn(self.features(state))
            h, z, mean, std = step(state.deter, state.stoch, torch.addmm(self.img_in.bias, action, w_a_t))
            state = LatentState(h, z, mean, std)
            states.append(state)
            actions.append(action)
        return LatentState.stack(states, 1), torch.stack(actions, 1)

    def _imagine_step_fn(self, sample: bool) -> Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor, Tensor, Tensor]]:
        """A prior step ``(h, z, W_a a + b) -> (h', z', mean', std')`` with weights fetched once."""
        cfg = self.config
        w_z_t = self.img_in.weight[:, : cfg.stoch].t()
        ln_in, gru, prior = self.img_in_norm, self.gru, self.prior_net

        def step(h: Tensor, z: Tensor, a_proj: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
            x = F.silu(F.layer_norm(torch.addmm(a_proj, z, w_z_t), ln_in.normalized_shape, ln_in.weight, ln_in.bias, ln_in.eps))
            h = torch.gru_cell(x, h, gru.weight_ih, gru.weight_hh, gru.bias_ih, gru.bias_hh)
            mean, std = self._gaussian(prior, h)
            z = torch.addcmul(mean, std, torch.randn_like(std)) if sample else mean
            return h, z, mean, std

        return step

    # ------------------------------------------------------------------------------ decoding
    def decode(self, features: Tensor, targets: Sequence[str] | None = None, normalized: bool = False) -> dict[str, Tensor]:
        """Reconstruct every target (or ``targets``) from ``features[..., F]`` in one call per decoder.

        Images come back as ``[..., C, H, W]`` in ``[0, 1]`` pixel units (``normalized=True``: in the
        model's normalised space); vectors in the units the model was given.
        """
        lead = features.shape[:-1]
        flat = features.reshape(-1, features.shape[-1])
        out = {}
        for m in targets if targets is not None else self.config.reconstruction_targets:
            if m not in self.decoders:
                raise KeyError(f"{m!r} is not a reconstruction target; targets: {list(self.decoders)}")
            y = self.decoders[m](flat)
            if m in self.config.image_shapes and not normalized:
                y = self.normalizers[m].inverse(y)
            out[m] = y.reshape(*lead, *y.shape[1:])
        return out

    # ------------------------------------------------------------------------------ training loss
    def overshoot_margins(self, posterior: LatentState, actions: Tensor, unsafe: Tensor, valid: Tensor,
                          is_first: Tensor | None = None, sample: bool | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """Margins of the prior states imagined open loop from every posterior of a window (``margin_overshoot``).

        From the posterior at ``t`` (``t = 0..T-2``), :meth:`imagine` runs ``k = 1..K`` steps under the recorded
        ``a_t, ..., a_{t+k-1}``; the k-th imagined state stands for frame ``t + k``. Returns ``(margin, unsafe,
        valid)``, each ``[B, T-1, K]``: the imagined margins and, for each, the label of frame ``t + k`` and
        whether it counts (both frames valid, ``t + k < T``, no episode start in ``t+1 .. t+k``).
        """
        imagined, target, ok = self._overshoot(posterior, actions, valid, is_first, sample)
        return self.margin(self.features(imagined)), unsafe[:, target], ok

    def _overshoot(self, posterior: LatentState, actions: Tensor, valid: Tensor, is_first: Tensor | None,
                   sample: bool | None) -> tuple[LatentState, Tensor, Tensor]:
        """The imagined states ``[B, T-1, K, ...]`` of :meth:`overshoot_margins`, the frame each stands for
        (``[T-1, K]``, clipped to the window) and whether it counts (``[B, T-1, K]``)."""
        batch, steps = actions.shape[:2]
        horizon = min(self.config.margin_overshoot, steps - 1)
        target = _overshoot_index(steps, horizon, actions.device)  # [S, K]
        clipped = target.clamp_max(steps - 1)
        starts = posterior.map(lambda x: x[:, : steps - 1].reshape(batch * (steps - 1), *x.shape[2:]))
        step_actions = actions[:, clipped - 1].reshape(batch * (steps - 1), horizon, actions.shape[-1])
        imagined = self.imagine(starts, step_actions, sample=sample)
        imagined = imagined.map(lambda x: x.reshape(batch, steps - 1, horizon, *x.shape[2:]))
        ok = (target < steps)[None] & valid[:, clipped] & valid[:, : steps - 1, None]
        if is_first is not None:
            episode = is_first.bool().long().cumsum(1)  # count of episode starts up to each frame
            ok = ok & (episode[:, clipped] == episode[:, : steps - 1, None])
        return imagined, clipped, ok

    def loss(
        self,
        obs: Mapping[str, Tensor],
        actions: Tensor,
        failure: Tensor | None = None,
        mask: Tensor | None = None,
        is_first: Tensor | None = None,
        sample: bool | None = None,
        terminal: Tensor | None = None,
    ) -> RSSMLossOutput:
        """The world-model objective of the module docstring on a batch of sequences.

        ``obs`` must hold the input modalities and every reconstruction target; ``failure[B, T]`` is the
        label (``> 0.5``: unsafe; ``None`` disables the margin loss); ``mask[B, T]`` marks the valid
        (non-pad) frames. Metrics (detached 0-d tensors): ``loss``, ``recon_<m>``, ``kl``, ``kl_dyn``,
        ``kl_rep``, ``margin_loss``, ``margin_acc`` and, when both classes are present, ``margin_tpr``
        (unsafe recall), ``margin_tnr`` and ``margin_bal_acc``.

        ``terminal[B, T]`` (required with ``continue_head``, else ignored) marks the frames that follow the
        end of a terminated episode, i.e. pad frames whose prior the model imagined from the episode's last
        real frame (:func:`lerobot_safety.data.episode_ends.ends_of_terminated_episodes`). The continuation loss then adds ``continue_loss`` and, per
        class present, ``continue_acc`` (real frames predicted to go on) and ``continue_end_recall``.
        """
        cfg = self.config
        if cfg.continue_head and terminal is None:
            raise ValueError("continue_head=True needs the terminal flags of the frames (terminal=...)")
        posterior, prior = self.observe(obs, actions, is_first=is_first, sample=sample)
        batch, steps = actions.shape[:2]
        valid = torch.ones(batch, steps, dtype=torch.bool, device=actions.device) if mask is None else mask.bool()
        weight = valid.to(actions.dtype)
        denom = weight.sum().clamp_min(1.0)
        feat = self.features(posterior)
        metrics: dict[str, Tensor] = {}
        total = feat.new_zeros(())
        flat_feat = feat.reshape(batch * steps, -1)
        for m in cfg.reconstruction_targets:
            if m not in obs:
                raise KeyError(f"reconstruction target {m!r} is missing from the observations; got {sorted(obs)}")
            target = obs[m].to(feat.dtype)
            pred = self.decoders[m](flat_feat)
            if m in cfg.image_shapes:
                target = self.normalizers[m](target.reshape(-1, *cfg.image_shapes[m]))
                err = (pred - target).square().sum((1, 2, 3))
            else:
                err = (pred - target.reshape(batch * steps, -1)).square().sum(-1)
            rec = _masked_mean(err.reshape(batch, steps), weight, denom)
            metrics[f"recon_{m}"] = rec.detach()
            total = total + cfg.recon_scale * rec
        kl_dyn = diag_gaussian_kl(posterior.mean.detach(), posterior.std.detach(), prior.mean, prior.std)
        kl_rep = diag_gaussian_kl(posterior.mean, posterior.std, prior.mean.detach(), prior.std.detach())
        dyn = _masked_mean(kl_dyn.clamp_min(cfg.free_nats), weight, denom)
        rep = _masked_mean(kl_rep.clamp_min(cfg.free_nats), weight, denom)
        total = total + cfg.kl_dyn_scale * dyn + cfg.kl_rep_scale * rep
        metrics["kl"] = _masked_mean(kl_dyn.detach(), weight, denom)
        metrics["kl_dyn"] = dyn.detach()
        metrics["kl_rep"] = rep.detach()
        margin = self.margin(feat)
        if failure is not None:
            unsafe = failure.reshape(batch, steps) > 0.5
            margin_loss = hinge_margin_loss(margin, unsafe, valid, cfg.margin_delta)
            total = total + cfg.margin_scale * margin_loss
            metrics["margin_loss"] = margin_loss.detach()
            metrics.update(margin_sign_metrics(margin.detach(), unsafe, valid))
            if cfg.margin_overshoot > 0 and steps > 1:
                imagined, target, os_valid = self._overshoot(posterior, actions, valid, is_first, sample)
                os_margin, os_unsafe = self.margin(self.features(imagined)), unsafe[:, target]
                if cfg.kl_overshoot_scale > 0:
                    kl_os = diag_gaussian_kl(posterior.mean[:, target].detach(), posterior.std[:, target].detach(),
                                             imagined.mean, imagined.std).clamp_min(cfg.free_nats)
                    w = os_valid.to(kl_os.dtype)
                    kl_os = _masked_mean(kl_os, w, w.sum().clamp_min(1.0))
                    total = total + cfg.kl_overshoot_scale * kl_os
                    metrics["kl_overshoot"] = kl_os.detach()
                os_loss = hinge_margin_loss(os_margin, os_unsafe, os_valid, cfg.margin_delta)
                total = total + cfg.margin_scale * cfg.overshoot_scale * os_loss
                metrics["overshoot_loss"] = os_loss.detach()
                os_metrics = margin_sign_metrics(os_margin.detach(), os_unsafe, os_valid)
                if "margin_bal_acc" in os_metrics:
                    metrics["overshoot_bal_acc"] = os_metrics["margin_bal_acc"]
        if cfg.continue_head:
            cont_loss, cont_metrics = self._continue_loss(prior, valid, terminal.reshape(batch, steps).bool())
            total = total + cfg.continue_scale * cont_loss
            metrics.update(cont_metrics)
        metrics["loss"] = total.detach()
        return RSSMLossOutput(total, metrics, posterior, prior, margin)

    def _continue_loss(self, prior: LatentState, valid: Tensor, terminal: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Binary cross-entropy of ``c`` on the prior features, target 1 on ``valid`` frames and 0 on ``terminal``
        ones (frames that are neither do not count), as the hinge does it: the mean over each class, summed
        (a class absent from the batch adds 0), so the few episode ends weigh as much as the many real frames.
        Returns the loss and its metrics."""
        if (valid & terminal).any():
            raise ValueError("a frame cannot be both real (mask) and past the end of its episode (terminal)")
        logit = self.continue_logit(self.features(prior))
        bce = F.binary_cross_entropy_with_logits(logit, valid.to(logit.dtype), reduction="none")
        loss = logit.sum() * 0.0
        for cls in (valid, terminal):
            if cls.any():
                loss = loss + (bce * cls.to(bce.dtype)).sum() / cls.sum()
        pred_on = logit.detach() > 0
        metrics = {"continue_loss": loss.detach()}
        if valid.any():
            metrics["continue_acc"] = (pred_on & valid).sum() / valid.sum()
        if terminal.any():
            metrics["continue_end_recall"] = (~pred_on & terminal).sum() / terminal.sum()
        return loss, metrics


def _overshoot_index(steps: int, horizon: int, device: torch.device) -> Tensor:
    """``[S, K]`` frame index ``t + k`` of the k-th imagined step (k = 1..K) from the start ``t`` (t = 0..S-1,
    ``S = steps - 1``); the action of that step is the frame before it."""
    return torch.arange(steps - 1, device=device)[:, None] + torch.arange(1, horizon + 1, device=device)[None]


def margin_sign_metrics(margin: Tensor, unsafe: Tensor, mask: Tensor) -> dict[str, Tensor]:
    """Sign accuracy of ``l`` (``l < 0`` predicts unsafe) over masked frames, with per-class rates.

    Returns ``margin_acc`` and, for each class present, ``margin_tpr`` (unsafe frames predicted unsafe) /
    ``margin_tnr`` (safe predicted safe); ``margin_bal_acc`` when both are present.
    """
    mask = mask.bool()
    pred_unsafe = margin < 0
    correct = (pred_unsafe == unsafe) & mask
    n = mask.sum()
    out: dict[str, Tensor] = {}
    if n == 0:
        return out
    out["margin_acc"] = correct.sum() / n
    n_unsafe, n_safe = (unsafe & mask).sum(), (~unsafe & mask).sum()
    if n_unsafe > 0:
        out["margin_tpr"] = (correct & unsafe).sum() / n_unsafe
    if n_safe > 0:
        out["margin_tnr"] = (correct & ~unsafe).sum() / n_safe
    if n_unsafe > 0 and n_safe > 0:
        out["margin_bal_acc"] = 0.5 * (out["margin_tpr"] + out["margin_tnr"])
    return out


class RSSMWorldModel(LatentWorldModel):
    """The :class:`RSSM` behind the world-model protocol (:mod:`lerobot_safety.world_models.base`).

    The latent is the feature ``f = concat(h, z)`` with ``z`` the posterior / prior *mean* (filtering and
    imagination are deterministic unless ``imagine(sample=True)``): it is a complete state for the prior
    step, whose only inputs are ``h`` and ``z``. The adapter holds no state and no parameters of its own.

    ``frame_skip``: env steps per world-model step, the ``frame_skip`` of the ``safety_rssm`` config the
    model was trained with (its windows took every ``frame_skip``-th frame); the pure-torch :class:`RSSM`
    itself has no clock.
    """

    def __init__(self, rssm: RSSM, frame_skip: int = LatentWorldModel.frame_skip):
        self.rssm = rssm
        self.frame_skip = check_frame_skip(frame_skip)
        cfg = rssm.config
        self.input_modalities = tuple(cfg.input_modalities)
        self.reconstruction_targets = tuple(cfg.reconstruction_targets)
        self.modality_shapes = {**cfg.image_shapes, **{m: (d,) for m, d in cfg.vector_dims.items()}}
        self.action_dim = int(cfg.action_dim)
        self.latent_dim = int(cfg.feature_dim)

    @property
    def device(self) -> torch.device:
        return self.rssm.img_in.weight.device

    def state(self, latent: Tensor) -> LatentState:
        """The :class:`LatentState` of flat latents (``mean = z``, ``std = 1``: unused by the prior step)."""
        if latent.shape[-1] != self.latent_dim:
            raise ValueError(f"latents must have {self.latent_dim} features, got shape {tuple(latent.shape)}")
        d = self.rssm.config.deter
        stoch = latent[..., d:]
        return LatentState(latent[..., :d], stoch, torch.zeros_like(stoch), torch.ones_like(stoch))

    def filter(self, obs: Mapping[str, Tensor], actions: Tensor, is_first: Tensor | None = None) -> Tensor:
        posterior, _ = self.rssm.observe(obs, actions, is_first=is_first, sample=False)
        return self.rssm.features(posterior)

    def filter_step(self, latent: Tensor | None, obs: Mapping[str, Tensor], prev_action: Tensor | None) -> Tensor:
        state = None if latent is None else self.state(latent)
        posterior, _ = self.rssm.filter_step(state, obs, None if latent is None else prev_action, sample=False)
        return self.rssm.features(posterior)

    def imagine(self, latent: Tensor, actions: Tensor, sample: bool = False) -> Tensor:
        return self.rssm.features(self.rssm.imagine(self.state(latent), actions, sample=sample))

    def margin(self, latent: Tensor) -> Tensor:
        return self.rssm.margin(latent)

    @property
    def has_continuation(self) -> bool:
        return self.rssm.continue_head is not None

    def continuation(self, latent: Tensor) -> Tensor | None:
        if self.rssm.continue_head is None:
            return None
        return torch.sigmoid(self.rssm.continue_logit(latent))

    def encode_modalities(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        return {m: self.rssm.encode_modality(m, x) for m, x in obs.items()}

    def decode(self, latent: Tensor, targets: Sequence[str] | None = None) -> dict[str, Tensor]:
        return self.rssm.decode(latent, targets)
