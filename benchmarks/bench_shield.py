"""MPS shield overhead per replanning decision at batch 1 on CPU, next to the diffusion policy's own time.

Run on demand: ``.venv/bin/python benchmarks/bench_shield.py [--threads 1]``. Uses the CPU-profile sizes
of the shipped ``thermal_unicycle/rssm_mm_cpu`` and ``thermal_unicycle/diffusion_nominal_cpu`` configs (random weights: the
cost does not depend on the values). Reports (target: shield decision < 5 ms):

* world-model filtering step (paid every control step),
* shield decision for one 16-step chunk (open-loop rollout + margins + verdict),
* the diffusion policy's whole-chunk inference, and the ratio decision / inference,
* C candidate chunks scored in one batched rollout vs C separate rollouts.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lerobot_safety.reproduce.configs import config_path, resolve_train_config
from lerobot_safety.shields.mps import chunk_max_failure_probability, mps_verdict
from lerobot_safety.world_models.rssm import RSSM, RSSMConfig


def timed(fn, repeats: int) -> float:
    for _ in range(3):
        fn()
    samples = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - t)
    return statistics.median(samples) * 1e3


def build_rssm() -> tuple[RSSM, int]:
    p = resolve_train_config(config_path("thermal_unicycle/rssm_mm_cpu")).policy
    s = p.image_size
    return RSSM(RSSMConfig(
        action_dim=2, image_shapes={m: (3, s, s) for m in p.reconstruction_targets}, vector_dims={},
        input_modalities=tuple(p.input_modalities), reconstruction_targets=tuple(p.reconstruction_targets),
        **p.hyper_params(),
    )).eval(), s


def build_diffusion(image_size: int):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    cfg = resolve_train_config(config_path("thermal_unicycle/diffusion_nominal_cpu")).policy
    cfg.input_features["observation.images.rgb"] = PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size))
    cfg.output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(2,))}
    return DiffusionPolicy(cfg).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--candidates", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    model, size = build_rssm()
    policy = build_diffusion(size)
    obs = {m: torch.rand(1, 3, size, size) for m in model.config.input_modalities}
    action = torch.zeros(1, 2)
    with torch.no_grad():
        latent, _ = model.filter_step(None, obs, None, sample=False)
        chunk = torch.randn(1, 16, 2)
        t_filter = timed(lambda: model.filter_step(latent, obs, action, sample=False), args.repeats)
        t_decide = timed(lambda: mps_verdict(chunk_max_failure_probability(model, latent, chunk), 0.5), args.repeats)
        batch = {"observation.state": torch.zeros(1, 1, 4),
                 "observation.images": torch.rand(1, 1, 1, 3, size, size)}
        cond = policy.diffusion._prepare_global_conditioning(batch)
        t_policy = timed(lambda: policy.diffusion.conditional_sample(1, global_cond=cond), max(args.repeats // 5, 5))
        c = args.candidates
        many = torch.randn(1, c, 16, 2)
        t_batched = timed(lambda: chunk_max_failure_probability(model, latent, many), args.repeats)
        t_loop = timed(lambda: [chunk_max_failure_probability(model, latent, many[:, i]) for i in range(c)],
                       max(args.repeats // 2, 5))
    print(f"CPU profile ({size}x{size}, deter {model.config.deter}), batch 1, {args.threads} thread(s), median ms:")
    print(f"  world-model filtering step          {t_filter:8.3f} ms   (every control step)")
    print(f"  shield decision, one 16-step chunk  {t_decide:8.3f} ms   (target < 5 ms: {'met' if t_decide < 5 else 'NOT met'})")
    print(f"  diffusion whole-chunk inference     {t_policy:8.3f} ms   ({cfg_steps(policy)} denoising steps)")
    print(f"  ratio decision / diffusion          {t_decide / t_policy:8.3f}")
    print(f"  {c} candidates: batched {t_batched:.3f} ms vs {c} separate rollouts {t_loop:.3f} ms "
          f"(x{t_loop / t_batched:.2f})")


def cfg_steps(policy) -> int:
    return policy.config.num_inference_steps or policy.config.num_train_timesteps


if __name__ == "__main__":
    main()
