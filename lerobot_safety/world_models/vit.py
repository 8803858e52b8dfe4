r"""DINO-WM-style ViT world model with tactile AdaLN conditioning and a failure classifier (pure PyTorch).

Observations are turned into patch tokens by **frozen** per-modality patch encoders
(:class:`ConvPatchAutoencoder`, trained here as an autoencoder, or :class:`HubPatchEncoder`, any
``transformers`` vision backbone loaded from safetensors). The world model works on tokens only:

* a frame is ``N`` RGB tokens of width ``E`` plus the end-effector state ``s`` (``S``-D);
* the **predictor** is a ViT over the tokens of the last ``H`` frames with a causal *frame* mask (the tokens
  of frame ``i`` attend to frames ``<= i``). Every token carries ``concat(token, f_s(s_i), f_a(a_i))``; the
  most recent tactile embedding, mean-pooled over its tokens and projected (``c = P(tac)``), modulates every
  block by AdaLN (:class:`AdaLNBlock`, zero-initialised modulation: the block starts as the standard pre-LN
  block). The output at frame ``i`` predicts the tokens and state of frame ``i + 1`` (one-step teacher
  forcing, :meth:`ViTWorldModel.world_model_loss`).
* the **failure classifier** ``logit = MLP(standardise(concat(mean_n tokens, c)))``; it is trained on the
  model's own open-loop rollouts with the predictor frozen (:meth:`ViTWorldModel.failure_loss`). The
  standardisation (:class:`RunningStandardizer`, statistics of every training frame the head has seen) matters:
  a frozen encoder's pooled features vary little around a large common offset (the tactile load moves the
  pooled, projected feature by a few hundredths), and an MLP on the raw features learns only the base rate.

The RGB-only variant is the same architecture with the tactile input replaced by zeros (``use_tactile``).

:class:`ViTLatentWorldModel` is the :class:`~lerobot_safety.world_models.base.LatentWorldModel` view. Its
flat latent is a complete state for one imagination step::

    latent = [tokens of the last H frames (H*N*E) | their states (H*S) | the H-1 actions between them
              ((H-1)*A) | the most recent pooled tactile encoder feature (T)]

A new episode (``latent=None``) starts from ``H`` copies of its first frame with zero actions between them,
the same convention the training windows use at episode starts (padded frames repeat the first frame and
their actions are zeroed). ``margin = -logit`` so ``failure_probability = sigmoid(logit)``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_safety.world_models.base import STATE_MODALITY, LatentWorldModel

__all__ = [
    "AdaLNBlock",
    "ConvPatchAutoencoder",
    "HubPatchEncoder",
    "RunningStandardizer",
    "ViTLatentWorldModel",
    "ViTWorldModel",
    "ViTWorldModelConfig",
    "binary_auroc",
    "causal_frame_mask",
]


# ==================================================================================================
# patch encoders (frozen once trained / loaded)
# ==================================================================================================
class ConvPatchAutoencoder(nn.Module):
    """A small patch encoder trained here: conv stem + ``patch x patch`` strided conv -> ``N`` tokens of
    width ``dim``, with a pixel decoder (transposed conv) for the autoencoder pretraining stage.

    Images are ``[B, C, H, W]`` in ``[0, 1]``; tokens ``[B, (H / patch) * (W / patch), dim]``.
    """

    def __init__(self, image_shape: Sequence[int], patch: int, dim: int, hidden: int = 32):
        super().__init__()
        c, h, w = (int(x) for x in image_shape)
        if h % patch or w % patch:
            raise ValueError(f"image {h}x{w} is not a multiple of the patch size {patch}")
        self.image_shape, self.patch, self.dim = (c, h, w), patch, dim
        self.grid = (h // patch, w // patch)
        self.num_tokens = self.grid[0] * self.grid[1]
        self.encoder = nn.Sequential(nn.Conv2d(c, hidden, 3, padding=1), nn.GELU(),
                                     nn.Conv2d(hidden, dim, patch, stride=patch))
        self.norm = nn.LayerNorm(dim)
        self.decoder = nn.Sequential(nn.ConvTranspose2d(dim, hidden, patch, stride=patch), nn.GELU(),
                                     nn.Conv2d(hidden, c, 3, padding=1))

    def forward(self, images: Tensor) -> Tensor:
        return self.norm(self.encoder(images - 0.5).flatten(2).transpose(1, 2))

    def decode(self, tokens: Tensor) -> Tensor:
        """Pixels ``[..., C, H, W]`` in ``[0, 1]`` of tokens ``[..., N, dim]``."""
        lead = tokens.shape[:-2]
        grid = tokens.reshape(-1, *self.grid, self.dim).permute(0, 3, 1, 2)
        return torch.sigmoid(self.decoder(grid)).reshape(*lead, *self.image_shape)

    def reconstruction_loss(self, images: Tensor) -> Tensor:
        return F.mse_loss(self.decode(self(images)), images)


class HubPatchEncoder(nn.Module):
    """A ``transformers`` vision backbone (e.g. DINOv2) as a patch encoder: ``AutoModel.from_pretrained``
    from a Hub id or a local folder, safetensors only, no remote code. Tokens are the last hidden states
    without the CLS / register tokens; images are standardised with ``mean`` / ``std`` (ImageNet's by
    default) and optionally resized to ``image_size`` first."""

    def __init__(self, name_or_path: str | Path, mean: Sequence[float] = (0.485, 0.456, 0.406),
                 std: Sequence[float] = (0.229, 0.224, 0.225), image_size: int | None = None):
        super().__init__()
        from transformers import AutoModel

        self.backbone = AutoModel.from_pretrained(str(name_or_path), use_safetensors=True, trust_remote_code=False)
        cfg = self.backbone.config
        self.dim = int(cfg.hidden_size)
        has_cls = getattr(getattr(self.backbone, "embeddings", None), "cls_token", None) is not None
        self.num_prefix = (1 if has_cls else 0) + int(getattr(cfg, "num_register_tokens", 0) or 0)
        self.image_size = image_size
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)

    def forward(self, images: Tensor) -> Tensor:
        if self.image_size is not None and tuple(images.shape[-2:]) != (self.image_size, self.image_size):
            images = F.interpolate(images, size=(self.image_size, self.image_size), mode="bilinear",
                                   align_corners=False)
        out = self.backbone(pixel_values=(images - self.mean) / self.std)
        return out.last_hidden_state[:, self.num_prefix:]


# ==================================================================================================
# predictor
# ==================================================================================================
def causal_frame_mask(frames: int, tokens_per_frame: int, device: torch.device | None = None) -> Tensor:
    """Boolean attention mask ``[F*N, F*N]``, True where attention is *blocked*: a token of frame ``i``
    may attend to every token of frames ``<= i`` (the convention of ``nn.MultiheadAttention``)."""
    frame = torch.arange(frames, device=device).repeat_interleave(tokens_per_frame)
    return frame[None, :] > frame[:, None]


class AdaLNBlock(nn.Module):
    """Pre-LN transformer block whose two LayerNorms are modulated by a conditioning vector ``c``:

        h = x + (1 + g1) * Attn(LN(x) * (1 + s1) + b1)
        y = h + (1 + g2) * MLP(LN(h) * (1 + s2) + b2),     (b1, s1, g1, b2, s2, g2) = W c + w

    ``W``, ``w`` (``modulation``) start at zero, so the block starts as the standard pre-LN block (same
    parameter names as ``nn.TransformerEncoderLayer(norm_first=True)``). ``c`` is ``[B, C]`` or ``[B, T, C]``.
    """

    def __init__(self, dim: int, heads: int, mlp_dim: int, cond_dim: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(dim, heads, batch_first=True)
        self.linear1, self.linear2 = nn.Linear(dim, mlp_dim), nn.Linear(mlp_dim, dim)
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 6 * dim))
        nn.init.zeros_(self.modulation[1].weight)
        nn.init.zeros_(self.modulation[1].bias)

    def modulate(self, cond: Tensor) -> Tensor:
        """The six modulation vectors of ``cond``, ``[B, 1 or T, 6 * dim]`` (constant over a rollout)."""
        mod = self.modulation(cond)
        return mod[:, None] if mod.dim() == 2 else mod

    def forward(self, x: Tensor, cond: Tensor | None, attn_mask: Tensor | None = None, *,
                mod: Tensor | None = None, last: int | None = None) -> Tensor:
        """``x [B, L, dim]`` -> ``[B, L, dim]``; ``mod`` = :meth:`modulate` of ``cond`` if precomputed.
        ``last=n``: only the outputs of the last ``n`` tokens (which must see every token: the newest frame
        under a causal frame mask), for imagination."""
        b1, s1, g1, b2, s2, g2 = (self.modulate(cond) if mod is None else mod).chunk(6, dim=-1)
        h = self.norm1(x) * (1 + s1) + b1
        if last is not None:
            x, q, attn_mask = x[:, -last:], h[:, -last:], None
        else:
            q = h
        x = x + (1 + g1) * self.self_attn(q, h, h, attn_mask=attn_mask, need_weights=False)[0]
        h = self.norm2(x) * (1 + s2) + b2
        return x + (1 + g2) * self.linear2(F.gelu(self.linear1(h)))


class RunningStandardizer(nn.Module):
    """``(x - mean) / sqrt(var + eps)`` per feature, with the mean and (population) variance of every row
    passed to :meth:`update` (Chan et al.'s pairwise update, so the statistics are exactly those of all rows
    so far, whatever the batch sizes). Only the training loss updates (:meth:`ViTWorldModel.failure_loss`);
    calling the module only applies the statistics, so validation, imagination and shields never move them.
    The statistics are buffers, saved with the model; before any update it is the identity. A constant
    feature maps to 0."""

    def __init__(self, dim: int, eps: float = 1e-4):
        super().__init__()
        self.eps = float(eps)
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        rows = x.detach().reshape(-1, x.shape[-1]).double()
        n = float(rows.shape[0])
        if n == 0:
            return
        b_mean, b_var = rows.mean(0), rows.var(0, unbiased=False)
        total = self.count + n
        if float(self.count) == 0.0:
            self.mean.copy_(b_mean)
            self.var.copy_(b_var)
        else:
            delta = b_mean - self.mean
            m2 = self.var * self.count + b_var * n + delta.pow(2) * self.count * n / total
            self.mean.add_(delta * n / total)
            self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        mean, std = self.mean.to(x.dtype), (self.var + self.eps).sqrt().to(x.dtype)
        return (x - mean) / std


@dataclass
class ViTWorldModelConfig:
    """Sizes of the token world model; the policy config ``SafetyViTWMConfig`` holds the defaults and the
    meaning of each field (same names), and derives the token / tactile / state / action sizes."""

    num_tokens: int  # N tokens per RGB frame
    token_dim: int  # E
    tactile_dim: int  # T: width of the pooled tactile encoder feature
    state_dim: int  # S
    action_dim: int  # A
    history: int
    state_embed_dim: int
    action_embed_dim: int
    tactile_embed_dim: int
    predictor_dim: int
    depth: int
    heads: int
    mlp_dim: int
    classifier_hidden: int
    use_tactile: bool
    state_loss_scale: float
    failure_class_balance: bool = False


class Dynamics(nn.Module):
    """Everything the one-step prediction uses: the state / action / tactile embeddings and the ViT."""

    def __init__(self, c: ViTWorldModelConfig):
        super().__init__()
        self.config = c
        self.state_encoder = nn.Linear(c.state_dim, c.state_embed_dim)
        self.action_encoder = nn.Linear(c.action_dim, c.action_embed_dim)
        self.tactile_proj = nn.Linear(c.tactile_dim, c.tactile_embed_dim)
        self.in_proj = nn.Linear(c.token_dim + c.state_embed_dim + c.action_embed_dim, c.predictor_dim)
        self.pos_embed = nn.Parameter(torch.randn(c.history * c.num_tokens, c.predictor_dim) * 0.02)
        self.blocks = nn.ModuleList(AdaLNBlock(c.predictor_dim, c.heads, c.mlp_dim, c.tactile_embed_dim)
                                    for _ in range(c.depth))
        self.out_norm = nn.LayerNorm(c.predictor_dim)
        self.token_head = nn.Linear(c.predictor_dim, c.token_dim)
        self.state_head = nn.Linear(c.predictor_dim, c.state_dim)
        self.register_buffer("mask", causal_frame_mask(c.history, c.num_tokens), persistent=False)

    def tactile_vector(self, tactile: Tensor) -> Tensor:
        """``c = P(tac)`` ``[B, tactile_embed_dim]``; zeros in, i.e. ``P(0)``, for the RGB-only variant."""
        return self.tactile_proj(tactile if self.config.use_tactile else torch.zeros_like(tactile))

    def modulations(self, tactile: Tensor) -> list[Tensor]:
        """Per block the AdaLN modulation of the tactile feature (computed once per rollout)."""
        cond = self.tactile_vector(tactile)
        return [block.modulate(cond) for block in self.blocks]

    def forward(self, tokens: Tensor, states: Tensor, actions: Tensor, tactile: Tensor | None,
                mods: list[Tensor] | None = None, last_only: bool = False) -> tuple[Tensor, Tensor]:
        """Next-frame predictions: ``tokens [B, F, N, E]``, ``states [B, F, S]``, ``actions [B, F, A]`` (the
        action after each frame), ``tactile [B, T]`` (or its precomputed :meth:`modulations`) with ``F <= H``
        -> ``([B, F, N, E], [B, F, S])``; ``last_only``: the newest frame's prediction only (``F`` = 1 out)."""
        b, f, n, _ = tokens.shape
        c = self.config
        per_frame = torch.cat([self.state_encoder(states), self.action_encoder(actions)], -1)  # [B, F, se+ae]
        x = torch.cat([tokens, per_frame[:, :, None].expand(b, f, n, per_frame.shape[-1])], -1)
        x = self.in_proj(x.reshape(b, f * n, -1)) + self.pos_embed[: f * n]
        mods = self.modulations(tactile) if mods is None else mods
        mask = self.mask[: f * n, : f * n]
        for i, (block, mod) in enumerate(zip(self.blocks, mods, strict=True)):
            final = last_only and i == len(self.blocks) - 1
            x = block(x, None, mask, mod=mod, last=n if final else None)
        f_out = 1 if last_only else f
        x = self.out_norm(x).reshape(b, f_out, n, c.predictor_dim)
        return self.token_head(x), self.state_head(x.mean(2))


class ViTWorldModel(nn.Module):
    """The token world model: :class:`Dynamics` (+ its EMA copy, used for imagination) and the failure
    classifier. It knows nothing about images; the policy type pairs it with frozen patch encoders."""

    def __init__(self, config: ViTWorldModelConfig, ema_decay: float = 0.999):
        super().__init__()
        self.config = config
        self.ema_decay = float(ema_decay)
        self.dynamics = Dynamics(config)
        self.ema_dynamics = copy.deepcopy(self.dynamics).requires_grad_(False)
        c = config
        self.classifier_input = RunningStandardizer(c.token_dim + c.tactile_embed_dim)
        self.classifier = nn.Sequential(
            nn.Linear(c.token_dim + c.tactile_embed_dim, c.classifier_hidden), nn.GELU(),
            nn.Linear(c.classifier_hidden, c.classifier_hidden), nn.GELU(), nn.Linear(c.classifier_hidden, 1))
        # optimiser steps the classifier has had (saved): a checkpoint whose head never trained has no margin
        self.register_buffer("failure_head_steps", torch.zeros((), dtype=torch.long))

    # ---------------------------------------------------------------- EMA
    @property
    def rollout_dynamics(self) -> Dynamics:
        """The dynamics used to imagine (the EMA copy when EMA is on)."""
        return self.ema_dynamics if self.ema_decay > 0 else self.dynamics

    @torch.no_grad()
    def update_ema(self) -> None:
        if self.ema_decay <= 0:
            return
        for e, p in zip(self.ema_dynamics.parameters(), self.dynamics.parameters(), strict=True):
            e.lerp_(p, 1.0 - self.ema_decay)

    @torch.no_grad()
    def reset_ema(self) -> None:
        self.ema_dynamics.load_state_dict(self.dynamics.state_dict())

    # ---------------------------------------------------------------- prediction
    def step(self, tokens: Tensor, states: Tensor, past_actions: Tensor, tactile: Tensor, action: Tensor,
             dynamics: Dynamics | None = None, mods: list[Tensor] | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """One open-loop step of a history (``tokens [B, H, N, E]``, ``states [B, H, S]``, the ``H-1``
        actions between its frames ``[B, H-1, A]``) under ``action [B, A]``: the shifted history."""
        dyn = dynamics or self.rollout_dynamics
        actions = torch.cat([past_actions, action[:, None]], 1)
        next_tokens, next_states = dyn(tokens, states, actions, tactile, mods=mods, last_only=True)
        return torch.cat([tokens[:, 1:], next_tokens], 1), torch.cat([states[:, 1:], next_states], 1), actions[:, 1:]

    def rollout(self, tokens: Tensor, states: Tensor, past_actions: Tensor, tactile: Tensor, actions: Tensor,
                dynamics: Dynamics | None = None) -> tuple[Tensor, Tensor]:
        """Open loop under ``actions [B, K, A]`` with the tactile feature held fixed: the predicted frames
        ``([B, K, N, E], [B, K, S])`` (:meth:`rollout_histories` returns the whole histories)."""
        toks, sts, _ = self.rollout_histories(tokens, states, past_actions, tactile, actions, dynamics)
        return toks[:, :, -1], sts[:, :, -1]

    def rollout_histories(self, tokens: Tensor, states: Tensor, past_actions: Tensor, tactile: Tensor,
                          actions: Tensor, dynamics: Dynamics | None = None) -> tuple[Tensor, Tensor, Tensor]:
        dyn = dynamics or self.rollout_dynamics
        mods = dyn.modulations(tactile)  # the tactile feature is held fixed during the rollout
        out_t, out_s, out_a = [], [], []
        for k in range(actions.shape[1]):
            tokens, states, past_actions = self.step(tokens, states, past_actions, tactile, actions[:, k], dyn, mods)
            out_t.append(tokens)
            out_s.append(states)
            out_a.append(past_actions)
        return torch.stack(out_t, 1), torch.stack(out_s, 1), torch.stack(out_a, 1)

    def failure_logit(self, tokens: Tensor, tactile: Tensor, update_stats: Tensor | None = None) -> Tensor:
        """Classifier logit of frames ``tokens [..., N, E]`` with the tactile feature ``[..., T]``.
        ``update_stats`` (a boolean mask over the frames, training only): first add those frames' features to
        the input standardisation's statistics."""
        cond = self.rollout_dynamics.tactile_vector(tactile)
        features = torch.cat([tokens.mean(-2), cond], -1)
        if update_stats is not None:
            self.classifier_input.update(features[update_stats.expand(features.shape[:-1])])
        return self.classifier(self.classifier_input(features))[..., 0]

    # ---------------------------------------------------------------- losses
    def world_model_loss(self, tokens: Tensor, states: Tensor, actions: Tensor, tactile: Tensor,
                         valid: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """One-step teacher forcing on windows of ``H + 1`` frames: ``tokens [B, H+1, N, E]``, ``states
        [B, H+1, S]``, ``actions [B, H+1, A]``; ``tactile [B, T]`` of frame ``H - 1``; ``valid [B, H]``
        masks the targets (frames ``1..H``). MSE of the predicted tokens (+ ``state_loss_scale`` x MSE of
        the predicted states) of frames ``1..H`` from frames ``0..H-1`` under the causal frame mask."""
        h = self.config.history
        if tokens.shape[1] != h + 1:
            raise ValueError(f"world-model windows must have history + 1 = {h + 1} frames, got {tokens.shape[1]}")
        pred_t, pred_s = self.dynamics(tokens[:, :h], states[:, :h], actions[:, :h], tactile)
        tok_err = (pred_t - tokens[:, 1:]).pow(2).mean((-1, -2))  # [B, H]
        st_err = (pred_s - states[:, 1:]).pow(2).mean(-1)
        w = torch.ones_like(tok_err) if valid is None else valid.to(tok_err.dtype)
        denom = w.sum().clamp_min(1.0)
        tok_loss, st_loss = (tok_err * w).sum() / denom, (st_err * w).sum() / denom
        loss = tok_loss + self.config.state_loss_scale * st_loss
        return loss, {"token_mse": tok_loss.detach(), "state_mse": st_loss.detach()}

    def imagined_window_logits(self, tokens: Tensor, states: Tensor, actions: Tensor, tactile: Tensor,
                               update_stats: Tensor | None = None) -> Tensor:
        """Logits of a window of ``L`` frames ``[B, L, ...]``: frames ``0..H-1`` are observed, the rest
        imagined from them under ``actions[:, H-1 : L-1]`` with the frozen rollout dynamics and the tactile
        feature of frame ``H-1`` held fixed. Returns the logits of frames ``H-1 .. L-1`` ``[B, L-H+1]``;
        ``update_stats``: see :meth:`failure_logit` (a ``[B, L-H+1]`` mask)."""
        h = self.config.history
        with torch.no_grad():
            pred, _ = self.rollout(tokens[:, :h], states[:, :h], actions[:, : h - 1], tactile, actions[:, h - 1 : -1])
        frames = torch.cat([tokens[:, h - 1 : h], pred], 1)
        return self.failure_logit(frames, tactile[:, None].expand(-1, frames.shape[1], -1), update_stats)

    def failure_loss(self, tokens: Tensor, states: Tensor, actions: Tensor, tactile: Tensor, labels: Tensor,
                     valid: Tensor | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """BCE of :meth:`imagined_window_logits` against ``labels [B, L-H+1]`` (the labels of frames
        ``H-1 .. L-1``), masked by ``valid``; the world model is frozen (no gradient reaches it). In training
        mode with gradients enabled, the valid frames first join the classifier's input statistics."""
        if self.training and torch.is_grad_enabled():
            update = torch.ones(labels.shape, dtype=torch.bool, device=labels.device) if valid is None else valid.bool()
        else:
            update = None
        logits = self.imagined_window_logits(tokens, states, actions, tactile, update)
        w = torch.ones_like(logits) if valid is None else valid.to(logits.dtype)
        bce = F.binary_cross_entropy_with_logits(logits, labels.to(logits.dtype), reduction="none")
        if self.config.failure_class_balance:  # mean over the failure frames + mean over the others, halved
            pos = w * (labels > 0.5).to(w.dtype)
            neg = w - pos
            loss = 0.5 * ((bce * pos).sum() / pos.sum().clamp_min(1.0) + (bce * neg).sum() / neg.sum().clamp_min(1.0))
        else:
            loss = (bce * w).sum() / w.sum().clamp_min(1.0)
        acc = (((logits > 0) == (labels > 0.5)).to(w.dtype) * w).sum() / w.sum().clamp_min(1.0)
        return loss, {"failure_bce": loss.detach(), "failure_acc": acc.detach()}


def binary_auroc(scores: Tensor, labels: Tensor) -> float:
    """Area under the ROC curve (Mann-Whitney U with midranks for ties): ``P(s_pos > s_neg) + 0.5 P(=)``."""
    s, y = scores.reshape(-1).double(), labels.reshape(-1) > 0.5
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError("AUROC needs both classes")
    order = torch.argsort(s)
    ranks = torch.empty_like(s)
    ranks[order] = torch.arange(1, len(s) + 1, dtype=s.dtype)
    uniq, inverse = torch.unique(s, return_inverse=True)  # midranks of ties
    sums = torch.zeros(len(uniq), dtype=s.dtype).index_add_(0, inverse, ranks)
    counts = torch.zeros(len(uniq), dtype=s.dtype).index_add_(0, inverse, torch.ones_like(s))
    ranks = (sums / counts)[inverse]
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


# ==================================================================================================
# the protocol view
# ==================================================================================================
class ViTLatentWorldModel(LatentWorldModel):
    """:class:`ViTWorldModel` plus its frozen patch encoders behind the world-model protocol.

    ``encoders``: ``{modality: module images [N, C, H, W] -> tokens [N, n, e]}`` for ``rgb`` and, when
    ``use_tactile``, ``tactile``. ``state`` is an input (the end-effector state of every frame).
    ``require_trained_head``: :meth:`margin` raises unless the classifier has had optimiser steps
    (``ViTWorldModel.failure_head_steps``), so a shield never thresholds an untrained head.
    """

    def __init__(self, model: ViTWorldModel, encoders: Mapping[str, nn.Module], image_shapes: Mapping[str, tuple],
                 rgb: str = "rgb", tactile: str = "tactile", frame_skip: int = 1, require_trained_head: bool = True):
        c = model.config
        self.require_trained_head = require_trained_head
        self.model, self.encoders, self.rgb, self.tactile = model, dict(encoders), rgb, tactile
        self.use_tactile = c.use_tactile
        images = (rgb, tactile) if c.use_tactile else (rgb,)
        self.input_modalities = (*images, STATE_MODALITY)
        decodable = all(hasattr(self.encoders[m], "decode") for m in (rgb,))
        self.reconstruction_targets = (rgb,) if decodable else ()
        self.modality_shapes = {**{m: tuple(image_shapes[m]) for m in images}, STATE_MODALITY: (c.state_dim,)}
        self.action_dim = c.action_dim
        self.frame_skip = int(frame_skip)
        h, n, e = c.history, c.num_tokens, c.token_dim
        self._sizes = (h * n * e, h * c.state_dim, (h - 1) * c.action_dim, c.tactile_dim)
        self.latent_dim = sum(self._sizes)

    @property
    def device(self) -> torch.device:
        return self.model.dynamics.pos_embed.device

    # ---------------------------------------------------------------- latents
    def pack(self, tokens: Tensor, states: Tensor, past_actions: Tensor, tactile: Tensor) -> Tensor:
        lead = tokens.shape[:-3]
        return torch.cat([tokens.reshape(*lead, -1), states.reshape(*lead, -1), past_actions.reshape(*lead, -1),
                          tactile], -1)

    def unpack(self, latent: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        if latent.shape[-1] != self.latent_dim:
            raise ValueError(f"latents must have {self.latent_dim} features, got shape {tuple(latent.shape)}")
        c, lead = self.model.config, latent.shape[:-1]
        tok, st, act, tac = latent.split(self._sizes, -1)
        return (tok.reshape(*lead, c.history, c.num_tokens, c.token_dim), st.reshape(*lead, c.history, c.state_dim),
                act.reshape(*lead, c.history - 1, c.action_dim), tac)

    # ---------------------------------------------------------------- encoders
    @torch.no_grad()
    def encode_frames(self, obs: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """``(rgb tokens [..., N, E], states [..., S], pooled tactile feature [..., T])`` of frames ``[..., *]``."""
        for m in self.input_modalities:
            if m not in obs:
                raise KeyError(f"the ViT world model needs the modality {m!r}; got {sorted(obs)}")
        rgb = obs[self.rgb]
        lead = rgb.shape[:-3]
        tokens = self.encoders[self.rgb](rgb.reshape(-1, *rgb.shape[-3:]))
        tokens = tokens.reshape(*lead, *tokens.shape[-2:])
        states = obs[STATE_MODALITY].to(tokens.dtype)
        if self.use_tactile:
            tac = obs[self.tactile]
            tactile = self.encoders[self.tactile](tac.reshape(-1, *tac.shape[-3:])).mean(-2).reshape(*lead, -1)
        else:
            tactile = tokens.new_zeros(*lead, self.model.config.tactile_dim)
        return tokens, states, tactile

    def encode_modalities(self, obs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        with torch.no_grad():
            return {m: self.encoders[m](x).mean(-2) for m, x in obs.items() if m in self.encoders}

    # ---------------------------------------------------------------- protocol
    def _start(self, tokens: Tensor, states: Tensor, tactile: Tensor) -> Tensor:
        h = self.model.config.history
        past = tokens.new_zeros(tokens.shape[0], h - 1, self.action_dim)
        return self.pack(tokens[:, None].expand(-1, h, -1, -1), states[:, None].expand(-1, h, -1), past, tactile)

    @torch.no_grad()
    def filter_step(self, latent: Tensor | None, obs: Mapping[str, Tensor], prev_action: Tensor | None) -> Tensor:
        tokens, states, tactile = self.encode_frames(obs)
        if latent is None:
            return self._start(tokens, states, tactile)
        if prev_action is None:
            raise ValueError("filter_step after the first step needs the previous action")
        toks, sts, past, _ = self.unpack(latent)
        acts = torch.cat([past, prev_action[:, None].to(past.dtype)], 1)[:, 1:]
        return self.pack(torch.cat([toks[:, 1:], tokens[:, None]], 1), torch.cat([sts[:, 1:], states[:, None]], 1),
                         acts, tactile)

    @torch.no_grad()
    def filter(self, obs: Mapping[str, Tensor], actions: Tensor, is_first: Tensor | None = None) -> Tensor:
        if is_first is not None and bool(is_first[:, 1:].any()):
            raise NotImplementedError("ViTLatentWorldModel.filter takes one episode per row (is_first only at t=0)")
        latent, out = None, []
        for t in range(actions.shape[1]):
            latent = self.filter_step(latent, {m: x[:, t] for m, x in obs.items()}, None if t == 0 else actions[:, t - 1])
            out.append(latent)
        return torch.stack(out, 1)

    @torch.no_grad()
    def imagine(self, latent: Tensor, actions: Tensor, sample: bool = False) -> Tensor:
        toks, sts, past, tac = self.unpack(latent)
        t, s, a = self.model.rollout_histories(toks, sts, past, tac, actions.to(toks.dtype))
        return self.pack(t, s, a, tac[:, None].expand(-1, actions.shape[1], -1))

    def margin(self, latent: Tensor) -> Tensor:
        if self.require_trained_head and int(self.model.failure_head_steps) == 0:
            raise RuntimeError("this ViT world model's failure classifier was never trained (no 'failure_head' "
                               "phase): it has no failure margin")
        toks, _, _, tac = self.unpack(latent)
        return -self.model.failure_logit(toks[..., -1, :, :], tac)

    def decode(self, latent: Tensor, targets: Sequence[str] | None = None) -> dict[str, Tensor]:
        targets = list(targets) if targets is not None else list(self.reconstruction_targets)
        toks = self.unpack(latent)[0][..., -1, :, :]
        out = {}
        for m in targets:
            enc = self.encoders.get(m)
            if m != self.rgb or not hasattr(enc, "decode"):
                raise NotImplementedError(f"the ViT world model cannot decode {m!r} (its encoder has no pixel decoder)")
            out[m] = enc.decode(toks)
        return out

