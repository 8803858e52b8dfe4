#!/usr/bin/env python
"""Throughput of the RSSM world model (``lerobot_safety.world_models.rssm``) against a straightforward
DreamerV3-style PyTorch implementation of the same sizes, written below.

Measures, side by side:

* training throughput: sequences/s of one full optimisation step (forward, backward, Adam) on
  ``[B, T]`` windows of the CPU profile (the shipped ``thermal_unicycle/rssm_<variant>_cpu`` config);
* imagination throughput: latent steps/s of an open-loop prior rollout at batch 512 (horizon 16), no grad.

The baseline is what a direct port of DreamerV3 looks like: the encoder and every decoder are called once
per time step, the RSSM is a Python ``obs_step`` per step (prior computed inside the loop, concatenations
inside the loop) with DreamerV3's LayerNorm GRU written out in Python ops. Both models have the same
widths, the same losses and (up to the GRU's parameterisation) the same parameters.

Run on demand: ``.venv/bin/python benchmarks/bench_rssm.py [--variant rgb_mm] [--threads 1] [--repeats 5]``.
Measurements alternate baseline / optimised runs and report medians, so background load hits both alike.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_safety.reproduce.configs import config_path, resolve_train_config
from lerobot_safety.world_models.rssm import RSSM, RSSMConfig, conv_norm, diag_gaussian_kl, hinge_margin_loss

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------- the baseline
class BaselineRSSM(nn.Module):
    """A direct DreamerV3-style port: per-step encoder / decoder calls and a Python LayerNorm GRU."""

    def __init__(self, cfg: RSSMConfig):
        super().__init__()
        self.cfg = cfg
        depth, mults = cfg.cnn_depth, cfg.cnn_multipliers
        chans = [depth * m for m in mults]
        res = 2 ** len(mults)

        def encoder(shape: tuple[int, int, int]) -> nn.Module:
            c, h, w = shape
            layers: list[nn.Module] = []
            for out in chans:
                layers += [nn.Conv2d(c, out, 4, 2, 1, bias=False), conv_norm(cfg.cnn_norm, out), nn.SiLU()]
                c = out
            layers.append(nn.Flatten())
            d = c * (h // res) * (w // res)
            for _ in range(cfg.mlp_layers):
                layers += [nn.Linear(d, cfg.mlp_units, bias=False), nn.LayerNorm(cfg.mlp_units), nn.SiLU()]
                d = cfg.mlp_units
            return nn.Sequential(*layers)

        def decoder(shape: tuple[int, int, int]) -> nn.Module:
            c_out, h, w = shape
            layers: list[nn.Module] = [nn.Linear(cfg.feature_dim, chans[-1] * (h // res) * (w // res)),
                                       nn.Unflatten(1, (chans[-1], h // res, w // res)), conv_norm(cfg.cnn_norm, chans[-1]),
                                       nn.SiLU()]
            for c_in, c_next in zip(chans[::-1], chans[::-1][1:], strict=False):
                layers += [nn.ConvTranspose2d(c_in, c_next, 4, 2, 1, bias=False), conv_norm(cfg.cnn_norm, c_next),
                           nn.SiLU()]
            layers.append(nn.ConvTranspose2d(chans[0], c_out, 4, 2, 1))
            return nn.Sequential(*layers)

        self.encoders = nn.ModuleDict({m: encoder(cfg.image_shapes[m]) for m in cfg.input_modalities})
        self.decoders = nn.ModuleDict({m: decoder(cfg.image_shapes[m]) for m in cfg.reconstruction_targets})
        embed = cfg.mlp_units * len(cfg.input_modalities)
        self.img_in = nn.Sequential(nn.Linear(cfg.stoch + cfg.action_dim, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU())
        self.gru_linear = nn.Linear(cfg.hidden + cfg.deter, 3 * cfg.deter, bias=False)
        self.gru_norm = nn.LayerNorm(3 * cfg.deter)
        self.img_out = nn.Sequential(nn.Linear(cfg.deter, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU(),
                                     nn.Linear(cfg.hidden, 2 * cfg.stoch))
        self.obs_out = nn.Sequential(nn.Linear(cfg.deter + embed, cfg.hidden), nn.LayerNorm(cfg.hidden), nn.SiLU(),
                                     nn.Linear(cfg.hidden, 2 * cfg.stoch))
        self.margin_head = nn.Sequential(nn.Linear(cfg.feature_dim, cfg.margin_units), nn.LayerNorm(cfg.margin_units),
                                         nn.SiLU(), nn.Linear(cfg.margin_units, 1))

    def _dist(self, net: nn.Module, x: Tensor) -> tuple[Tensor, Tensor]:
        mean, raw = net(x).chunk(2, -1)
        return mean, F.softplus(raw) + self.cfg.min_std

    def img_step(self, h: Tensor, z: Tensor, a: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        x = self.img_in(torch.cat([z, a], -1))
        reset, cand, update = self.gru_norm(self.gru_linear(torch.cat([x, h], -1))).chunk(3, -1)
        reset = torch.sigmoid(reset)
        cand = torch.tanh(reset * cand)
        update = torch.sigmoid(update - 1)
        h = update * cand + (1 - update) * h
        mean, std = self._dist(self.img_out, h)
        return h, mean + std * torch.randn_like(std), mean, std

    def loss(self, obs: dict[str, Tensor], actions: Tensor, failure: Tensor) -> Tensor:
        cfg = self.cfg
        batch, steps = actions.shape[:2]
        h = actions.new_zeros(batch, cfg.deter)
        z = actions.new_zeros(batch, cfg.stoch)
        a = torch.zeros_like(actions[:, 0])
        rec, dyn, rep, margins = 0.0, 0.0, 0.0, []
        for t in range(steps):
            embed = torch.cat([self.encoders[m](obs[m][:, t] - 0.5) for m in cfg.input_modalities], -1)
            h, _, p_mean, p_std = self.img_step(h, z, a)
            q_mean, q_std = self._dist(self.obs_out, torch.cat([h, embed], -1))
            z = q_mean + q_std * torch.randn_like(q_std)
            feat = torch.cat([h, z], -1)
            for m in cfg.reconstruction_targets:
                rec = rec + (self.decoders[m](feat) - (obs[m][:, t] - 0.5)).square().sum((1, 2, 3)).mean()
            dyn = dyn + diag_gaussian_kl(q_mean.detach(), q_std.detach(), p_mean, p_std).clamp_min(cfg.free_nats).mean()
            rep = rep + diag_gaussian_kl(q_mean, q_std, p_mean.detach(), p_std.detach()).clamp_min(cfg.free_nats).mean()
            margins.append(self.margin_head(feat).squeeze(-1))
            a = actions[:, t]
        margin = torch.stack(margins, 1)
        hinge = hinge_margin_loss(margin, failure > 0.5, torch.ones_like(failure, dtype=torch.bool), cfg.margin_delta)
        return (cfg.recon_scale * rec + cfg.kl_dyn_scale * dyn + cfg.kl_rep_scale * rep) / steps + cfg.margin_scale * hinge

    def imagine(self, h: Tensor, z: Tensor, actions: Tensor) -> Tensor:
        hs = []
        for k in range(actions.shape[1]):
            h, z, _, _ = self.img_step(h, z, actions[:, k])
            hs.append(h)
        return torch.stack(hs, 1)


# ----------------------------------------------------------------------------------- measurement
def cpu_profile_config(variant: str) -> tuple[RSSMConfig, int, int]:
    """The RSSM, batch size and sequence length of the shipped ``thermal_unicycle/rssm_<variant>_cpu`` config."""
    cfg = resolve_train_config(config_path(f"thermal_unicycle/rssm_{variant}_cpu"))
    pol = cfg.policy
    size = pol.image_size
    modalities = dict.fromkeys(pol.input_modalities + pol.reconstruction_targets)
    rssm = RSSMConfig(
        action_dim=2,
        image_shapes={m: (3, size, size) for m in modalities},
        input_modalities=tuple(pol.input_modalities),
        reconstruction_targets=tuple(pol.reconstruction_targets),
        **pol.hyper_params(),
    )
    return rssm, int(cfg.batch_size), int(pol.seq_len)


def _time(fn: Callable[[], None], iters: int) -> float:
    fn()  # warm-up (allocator, oneDNN primitive caches)
    start = time.perf_counter()
    for _ in range(iters):
        fn()
    return (time.perf_counter() - start) / iters


def benchmark(variant: str, repeats: int, iters: int, imagine_batch: int, horizon: int) -> list[tuple[str, float, float]]:
    cfg, batch, steps = cpu_profile_config(variant)
    torch.manual_seed(0)
    ours, base = RSSM(cfg), BaselineRSSM(cfg)
    obs = {m: torch.rand(batch, steps, *cfg.image_shapes[m]) for m in cfg.image_shapes}
    actions = torch.randn(batch, steps, cfg.action_dim)
    failure = (torch.rand(batch, steps) < 0.2).float()
    opt_ours = torch.optim.Adam(ours.parameters(), 1e-4)
    opt_base = torch.optim.Adam(base.parameters(), 1e-4)

    def train_ours() -> None:
        opt_ours.zero_grad(set_to_none=True)
        ours.loss(obs, actions, failure).loss.backward()
        opt_ours.step()

    def train_base() -> None:
        opt_base.zero_grad(set_to_none=True)
        base.loss(obs, actions, failure).backward()
        opt_base.step()

    start_h = torch.randn(imagine_batch, cfg.deter).tanh()
    start_z = torch.randn(imagine_batch, cfg.stoch)
    start = ours.initial_state(imagine_batch)._replace(deter=start_h, stoch=start_z)
    im_actions = torch.randn(imagine_batch, horizon, cfg.action_dim)

    @torch.no_grad()
    def imagine_ours() -> None:
        ours.imagine(start, im_actions, sample=True)

    @torch.no_grad()
    def imagine_base() -> None:
        base.imagine(start_h, start_z, im_actions)

    results = {"train_base": [], "train_ours": [], "imag_base": [], "imag_ours": []}
    for _ in range(repeats):  # alternate, so background load affects both alike
        results["train_base"].append(batch / _time(train_base, iters))
        results["train_ours"].append(batch / _time(train_ours, iters))
        results["imag_base"].append(imagine_batch * horizon / _time(imagine_base, iters))
        results["imag_ours"].append(imagine_batch * horizon / _time(imagine_ours, iters))
    med = {k: statistics.median(v) for k, v in results.items()}
    return [
        (f"training  [{variant}, B={batch}, T={steps}] sequences/s", med["train_base"], med["train_ours"]),
        (f"imagination [B={imagine_batch}, H={horizon}] latent steps/s", med["imag_base"], med["imag_ours"]),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", nargs="+", default=["rgb", "mm", "rgb_mm"], choices=["rgb", "mm", "rgb_mm"])
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--imagine-batch", type=int, default=512)
    parser.add_argument("--horizon", type=int, default=16)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), CPU profile sizes, medians of {args.repeats}")
    header = f"{'measurement':<58} {'baseline':>12} {'ours':>12} {'speed-up':>9}"
    print(header)
    print("-" * len(header))
    for variant in args.variant:
        for name, base, ours in benchmark(variant, args.repeats, args.iters, args.imagine_batch, args.horizon):
            print(f"{name:<58} {base:>12.1f} {ours:>12.1f} {ours / base:>8.2f}x")


if __name__ == "__main__":
    main()
