#!/usr/bin/env python
"""Throughput of the RSSM world model (``lerobot_safety.world_models.rssm``) against a straightforward
DreamerV3-style PyTorch implementation of the same sizes, written below.

Measures, side by side:

* training throughput: sequences/s of one full optimisation step (forward, backward, gradient clipping,
  Adam) on ``[B, T]`` windows of the CPU profile (the shipped ``thermal_unicycle/rssm_<variant>_cpu`` config);
* imagination throughput: latent steps/s of an open-loop prior rollout at batch 512 (horizon 16), no grad.

The baseline is what a direct port of DreamerV3 looks like: the encoder and every decoder are called once
per time step, the RSSM is a Python ``obs_step`` per step (prior computed inside the loop, concatenations
inside the loop) with DreamerV3's LayerNorm GRU written out in Python ops. Both models have the same
widths, the same losses and (up to the GRU's parameterisation) the same parameters.

With ``--port-dir``, the community PyTorch port NM512/dreamerv3-torch joins, built from its own modules
(imported from the given checkout, nothing of it copied here) at the same sizes: ``port matched`` (one
encoder and decoder per modality, as ours) and ``port native`` (its multi-encoder, all image channels
stacked into one CNN); see :class:`PortRSSM`. Its ratio is the one that counts: the baseline above is slower
than the real port.

Run on demand: ``.venv/bin/python benchmarks/bench_rssm.py [--variant rgb_mm] [--threads 1] [--repeats 5]
[--port-dir /path/to/dreamerv3-torch]`` (the port's ``tools.py`` imports tensorboard: ``pip install
tensorboard`` into the environment first). Measurements alternate contenders and report medians, so
background load hits all alike.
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


# -------------------------------------------------------------------- the community port (optional)
class PortRSSM(nn.Module):
    """NM512/dreamerv3-torch's own modules (imported from a checkout, ``--port-dir``) at our sizes.

    ``matched``: one port ``ConvEncoder`` + port ``MLP`` per input modality and one ``ConvDecoder`` per target,
    as our model is built; ``native``: the port's ``MultiEncoder`` / ``MultiDecoder``, which stack all image
    channels into one CNN (its way of reading several cameras). The RSSM is the port's (Gaussian latents,
    its configs' ``sigmoid2`` std, zero initial state), the loss its ``kl_loss`` and MSE image log-likelihood plus our hinge on a port MLP
    margin head, and the step its ``tools.Optimizer`` (Adam with gradient clipping, as its world model uses).
    """

    def __init__(self, cfg: RSSMConfig, port_dir: Path, layout: str, lr: float, clip: float):
        super().__init__()
        import sys

        if str(port_dir) not in sys.path:
            sys.path.insert(0, str(port_dir))
        import networks  # the port's modules, from the user's checkout
        import tools

        self.cfg, self.layout, self.tools = cfg, layout, tools
        _, h, w = next(iter(cfg.image_shapes.values()))
        minres = h // 2 ** len(cfg.cnn_multipliers)
        shapes = {m: (h, w, cfg.image_shapes[m][0]) for m in cfg.image_shapes}
        conv = {"act": "SiLU", "norm": True, "kernel_size": 4, "minres": minres}
        if layout == "native":
            keys = "|".join(f"^{m}$" for m in cfg.input_modalities)
            self.encoder = networks.MultiEncoder({m: shapes[m] for m in cfg.input_modalities}, "$^", keys,
                                                 cnn_depth=cfg.cnn_depth, mlp_layers=cfg.mlp_layers,
                                                 mlp_units=cfg.mlp_units, symlog_inputs=False, **conv)
            embed = self.encoder.outdim
        else:
            self.encoders = nn.ModuleDict()
            embed = 0
            for m in cfg.input_modalities:
                cnn = networks.ConvEncoder(shapes[m], cfg.cnn_depth, **conv)
                mlp = networks.MLP(cnn.outdim, None, cfg.mlp_layers, cfg.mlp_units, "SiLU", True, device="cpu",
                                   name="Encoder")
                self.encoders[m] = nn.Sequential(cnn, mlp)
                embed += cfg.mlp_units
        self.dynamics = networks.RSSM(cfg.stoch, cfg.deter, cfg.hidden, discrete=False, act="SiLU", norm=True,
                                      std_act="sigmoid2", min_std=cfg.min_std, initial="zeros",
                                      num_actions=cfg.action_dim,
                                      embed=embed, device="cpu")
        feat = cfg.stoch + cfg.deter
        if layout == "native":
            keys = "|".join(f"^{m}$" for m in cfg.reconstruction_targets)
            self.decoder = networks.MultiDecoder(
                feat, {m: shapes[m] for m in cfg.reconstruction_targets}, "$^", keys, cnn_depth=cfg.cnn_depth,
                mlp_layers=cfg.mlp_layers, mlp_units=cfg.mlp_units, cnn_sigmoid=False, image_dist="mse",
                vector_dist="symlog_mse", outscale=1.0, **conv)
        else:
            self.decoders = nn.ModuleDict({
                m: networks.ConvDecoder(feat, (shapes[m][2], h, w), cfg.cnn_depth, "SiLU", True, 4, minres)
                for m in cfg.reconstruction_targets})
        self.margin_head = nn.Sequential(
            networks.MLP(feat, None, 1, cfg.margin_units, "SiLU", True, device="cpu", name="Margin"),
            nn.Linear(cfg.margin_units, 1))
        self.opt = tools.Optimizer("model", self.parameters(), lr, eps=1e-8, clip=clip, wd=0.0, opt="adam")

    def _embed(self, obs: dict[str, Tensor]) -> Tensor:
        if self.layout == "native":
            return self.encoder({m: obs[m] for m in self.cfg.input_modalities})
        return torch.cat([self.encoders[m](obs[m]) for m in self.cfg.input_modalities], -1)

    def _recon(self, feat: Tensor, obs: dict[str, Tensor]) -> Tensor:
        if self.layout == "native":
            dists = self.decoder(feat)
        else:
            dists = {m: self.tools.MSEDist(dec(feat)) for m, dec in self.decoders.items()}
        return sum(-dists[m].log_prob(obs[m]) for m in self.cfg.reconstruction_targets)

    def train_step(self, obs: dict[str, Tensor], actions: Tensor, failure: Tensor, is_first: Tensor) -> None:
        """One world-model update as the port's ``WorldModel._train`` does it (images ``[B, T, H, W, C]``)."""
        cfg = self.cfg
        # the port's ConvEncoder shifts its input in place (its MultiEncoder hands it a concatenated copy)
        embed = self._embed(obs if self.layout == "native" else {m: x.clone() for m, x in obs.items()})
        post, prior = self.dynamics.observe(embed, actions, is_first)
        kl_loss, _, _, _ = self.dynamics.kl_loss(post, prior, cfg.free_nats, cfg.kl_dyn_scale, cfg.kl_rep_scale)
        feat = self.dynamics.get_feat(post)
        margin = self.margin_head(feat).squeeze(-1)
        hinge = hinge_margin_loss(margin, failure > 0.5, torch.ones_like(failure, dtype=torch.bool), cfg.margin_delta)
        loss = torch.mean(cfg.recon_scale * self._recon(feat, obs) + kl_loss) + cfg.margin_scale * hinge
        self.opt(loss, self.parameters())

    def imagine(self, start: dict[str, Tensor], actions: Tensor) -> dict[str, Tensor]:
        return self.dynamics.imagine_with_action(actions, start)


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


GRAD_CLIP = 1000.0  # lerobot-train's clipping for safety_rssm (grad_clip_norm), and the port's grad_clip


def benchmark(variant: str, repeats: int, iters: int, imagine_batch: int, horizon: int,
              port_dir: Path | None = None) -> list[tuple[str, dict[str, float]]]:
    """Medians of every contender: ``[(measurement, {contender: rate})]``; ``ours`` is always one of them."""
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
        nn.utils.clip_grad_norm_(ours.parameters(), GRAD_CLIP)
        opt_ours.step()

    def train_base() -> None:
        opt_base.zero_grad(set_to_none=True)
        base.loss(obs, actions, failure).backward()
        nn.utils.clip_grad_norm_(base.parameters(), GRAD_CLIP)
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

    train = {"baseline": train_base, "ours": train_ours}
    imag = {"baseline": imagine_base, "ours": imagine_ours}
    if port_dir is not None:
        port_obs = {m: x.permute(0, 1, 3, 4, 2).contiguous() for m, x in obs.items()}  # its [B, T, H, W, C]
        is_first = torch.zeros(batch, steps)
        is_first[:, 0] = 1.0
        for layout in ("matched", "native"):
            port = PortRSSM(cfg, port_dir, layout, 1e-4, GRAD_CLIP)
            train[f"port {layout}"] = lambda port=port: port.train_step(port_obs, actions, failure, is_first)
        port_start = {"deter": start_h, "stoch": start_z, "mean": start_z, "std": torch.ones_like(start_z)}

        @torch.no_grad()
        def imagine_port() -> None:
            port.imagine(port_start, im_actions)  # the dynamics are the same in both layouts

        imag["port"] = imagine_port

    results: dict[tuple[str, str], list[float]] = {}
    for _ in range(repeats):  # alternate, so background load affects every contender alike
        for name, fn in train.items():
            results.setdefault(("train", name), []).append(batch / _time(fn, iters))
        for name, fn in imag.items():
            results.setdefault(("imag", name), []).append(imagine_batch * horizon / _time(fn, iters))
    med = {key: statistics.median(v) for key, v in results.items()}
    return [
        (f"training  [{variant}, B={batch}, T={steps}] sequences/s", {n: med["train", n] for n in train}),
        (f"imagination [B={imagine_batch}, H={horizon}] latent steps/s", {n: med["imag", n] for n in imag}),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variant", nargs="+", default=["rgb", "mm", "rgb_mm"], choices=["rgb", "mm", "rgb_mm"])
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--iters", type=int, default=3)
    parser.add_argument("--imagine-batch", type=int, default=512)
    parser.add_argument("--horizon", type=int, default=16)
    parser.add_argument("--port-dir", type=Path, default=None,
                        help="a checkout of NM512/dreamerv3-torch: also measure its RSSM at the same sizes "
                             "(needs its imports, e.g. tensorboard)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.port_dir is not None and not (args.port_dir / "networks.py").is_file():
        parser.error(f"--port-dir {args.port_dir} has no networks.py (expected a dreamerv3-torch checkout)")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), CPU profile sizes, medians of {args.repeats}")
    header = f"{'measurement':<58} {'contender':>14} {'rate':>10} {'ours / it':>10}"
    print(header)
    print("-" * len(header))
    for variant in args.variant:
        for name, rates in benchmark(variant, args.repeats, args.iters, args.imagine_batch, args.horizon,
                                     args.port_dir):
            for contender, rate in rates.items():
                ratio = "" if contender == "ours" else f"{rates['ours'] / rate:>9.2f}x"
                print(f"{name:<58} {contender:>14} {rate:>10.1f} {ratio:>10}")


if __name__ == "__main__":
    main()
