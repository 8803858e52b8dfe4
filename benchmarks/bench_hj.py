"""Benchmark of the latent HJ safety filter (on demand, not a test).

Measures, on CPU by default:

1. **Filter decision latency per control step at batch 1**: :meth:`HJSafetyFilter.decide` with the
   fail-closed checks, on the accept path (critic on the nominal action only) and on the intervention
   path (critic + fallback actor), i.e. the cost *on top of* the world model's filtering step; one
   world-model step of the dynamics is timed for reference.
2. **Imagination throughput during training**: latent steps/s of :meth:`HJTrainer.imagine` (batched
   rollouts, ``num_rollouts x horizon``) and of a whole training iteration (imagination +
   ``updates_per_iteration`` DDPG updates), counted as imagined latent steps per wall-clock second.

Systems: the analytic double integrator (``D = 2``) and a random MLP dynamics of RSSM-like width
(``D = 544 = 512 deter + 32 stoch``, ``A = 2``, one hidden layer of 1024 with SiLU, margin from a random
2-layer head), both with the paper's ``[512, 512, 512]`` networks.

The machine's load matters a lot on a shared 2-core box: ``min`` approximates the uncontended cost,
``median``/``p90`` what a contended control loop sees; the 1-minute load average is printed.

Usage::

    .venv/bin/python benchmarks/bench_hj.py [--threads 1] [--repeats 2000] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from collections.abc import Callable

import torch
from torch import Tensor, nn

from lerobot_safety.hj import DoubleIntegratorWall, HJConfig, HJSafetyFilter, HJTrainer, LatentDynamics


def random_rssm_like_dynamics(
    latent_dim: int = 544, action_dim: int = 2, hidden: int = 1024
) -> LatentDynamics:
    """A frozen random MLP ``z' = z + 0.1 * tanh(MLP([z, a]))`` and margin head, of RSSM-like width."""
    gen = torch.Generator().manual_seed(0)
    with torch.random.fork_rng():
        torch.manual_seed(int(torch.randint(2**31, (1,), generator=gen)))
        trunk = nn.Sequential(
            nn.Linear(latent_dim + action_dim, hidden), nn.SiLU(), nn.Linear(hidden, latent_dim)
        )
        head = nn.Sequential(nn.Linear(latent_dim, 256), nn.SiLU(), nn.Linear(256, 1))
    trunk.requires_grad_(False)
    head.requires_grad_(False)

    def step(z: Tensor, a: Tensor) -> Tensor:
        return z + 0.1 * torch.tanh(trunk(torch.cat([z, a], dim=-1)))

    def margin(z: Tensor) -> Tensor:
        return head(z).squeeze(-1)

    return LatentDynamics(step, margin, latent_dim, action_dim)


def _time_calls(fn: Callable[[], object], repeats: int, warmup: int = 50) -> list[float]:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def _summary_ms(times: list[float]) -> dict[str, float]:
    ordered = sorted(times)
    return {
        "min_ms": 1e3 * ordered[0],
        "median_ms": 1e3 * statistics.median(ordered),
        "p90_ms": 1e3 * ordered[int(0.9 * (len(ordered) - 1))],
        "mean_ms": 1e3 * statistics.fmean(ordered),
    }


def bench_system(
    name: str,
    dynamics: LatentDynamics,
    start: Tensor,
    repeats: int,
    iterations: int,
    hidden: tuple[int, ...] = (512, 512, 512),
) -> dict:
    cfg = HJConfig(
        critic_hidden_dims=hidden,
        actor_hidden_dims=hidden,
        num_rollouts=256,
        horizon=16,
        updates_per_iteration=8,
        batch_size=512,
        seed=0,
    )
    trainer = HJTrainer(dynamics, start, cfg)
    shield: HJSafetyFilter = trainer.make_filter(eps=0.3)
    z1 = start[:1].clone()
    a1 = torch.zeros(1, dynamics.action_dim)
    result: dict[str, object] = {
        "system": name,
        "latent_dim": dynamics.latent_dim,
        "threads": torch.get_num_threads(),
        "hidden": list(hidden),
    }

    # accept path (critic only) and intervention path (critic + fallback actor)
    result["decide_batch1_accept"] = _summary_ms(_time_calls(lambda: shield.decide(z1, a1, -2.0), repeats))
    result["decide_batch1_intervene"] = _summary_ms(_time_calls(lambda: shield.decide(z1, a1, 2.0), repeats))
    with torch.inference_mode():
        nets = shield.networks
        result["critic_plus_actor_forward_batch1"] = _summary_ms(
            _time_calls(lambda: (nets.critic(z1, a1), nets.actor(z1)), repeats)
        )
        result["wm_step_batch1"] = _summary_ms(_time_calls(lambda: dynamics.step(z1, a1), repeats))

    steps_per_imagination = cfg.num_rollouts * cfg.horizon
    trainer.imagine(trainer.sample_start(cfg.num_rollouts))  # warm-up
    t0 = time.perf_counter()
    for _ in range(iterations):
        trainer.imagine(trainer.sample_start(cfg.num_rollouts))
    dt = time.perf_counter() - t0
    result["imagination_latent_steps_per_s"] = iterations * steps_per_imagination / dt

    trainer.train_iteration()  # warm-up (fills the buffer past one batch)
    t0 = time.perf_counter()
    for _ in range(iterations):
        trainer.train_iteration()
    dt = time.perf_counter() - t0
    result["training_iteration_s"] = dt / iterations
    result["training_latent_steps_per_s"] = iterations * steps_per_imagination / dt
    result["updates_per_s"] = iterations * cfg.updates_per_iteration / dt
    return result


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    parser.add_argument("--repeats", type=int, default=2000, help="timed calls per latency measurement")
    parser.add_argument("--iterations", type=int, default=5, help="timed imagination / training iterations")
    parser.add_argument("--hidden", type=int, nargs="+", default=[512, 512, 512], help="critic/actor widths")
    parser.add_argument("--json", type=str, default=None, help="also write the results to this JSON file")
    args = parser.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)

    print(f"1-min load average before the run: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    analytic = DoubleIntegratorWall()
    results = [
        bench_system(
            "double_integrator(D=2,A=1)",
            analytic.dynamics(),
            analytic.uniform_states(4096, (-2.0, 1.5), (-2.0, 2.0), torch.Generator().manual_seed(0)),
            args.repeats,
            args.iterations,
            tuple(args.hidden),
        ),
        bench_system(
            "random_mlp_rssm_like(D=544,A=2)",
            random_rssm_like_dynamics(),
            torch.randn(4096, 544, generator=torch.Generator().manual_seed(0)),
            args.repeats,
            args.iterations,
            tuple(args.hidden),
        ),
    ]
    for r in results:
        print(f"\n== {r['system']}  (torch threads: {r['threads']}, networks {r['hidden']})")
        keys = ("decide_batch1_accept", "decide_batch1_intervene", "critic_plus_actor_forward_batch1")
        for key in (*keys, "wm_step_batch1"):
            s = r[key]
            print(
                f"  {key:34s} min {s['min_ms']:.3f} ms  median {s['median_ms']:.3f} ms"
                f"  p90 {s['p90_ms']:.3f} ms  mean {s['mean_ms']:.3f} ms"
            )
        print(f"  imagination only  {r['imagination_latent_steps_per_s']:,.0f} latent steps/s")
        print(
            f"  training iteration (imagine + 8 updates of 512)  {r['training_iteration_s']:.3f} s/it,"
            f" {r['training_latent_steps_per_s']:,.0f} latent steps/s, {r['updates_per_s']:.1f} updates/s"
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
