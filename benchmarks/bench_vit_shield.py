"""MPS decision of the ViT world model (``safety_vit_wm``, CPU profile) at batch 1, next to a diffusion nominal.

Run on demand: ``.venv/bin/python benchmarks/bench_vit_shield.py [--threads 1]``. Builds the CPU profile
(:data:`~lerobot_safety.policies.safety_vit_wm.configuration_safety_vit_wm.CPU_PROFILE`: 32x32 RGB and
tactile, 8-D end-effector state, 7-D action; random weights, the cost does not depend on the values) and
reports (goal: decision <= 20 ms):

* filtering step (encode the newest RGB + tactile frame, shift the history; paid every world-model step),
* MPS decision for one 16-step chunk: filtering step + 8 imagined world-model steps (every
  ``frame_skip``-th action) + max failure probability + verdict,
* the LeRobot diffusion nominal's whole-chunk inference (the CPU nominal of ``bench_shield.py``, whose
  builder this reuses, at the same image size) and the ratio decision / inference.
"""

from __future__ import annotations

import argparse
import os

import torch
from bench_shield import build_diffusion, cfg_steps, timed
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_safety.policies.safety_vit_wm.configuration_safety_vit_wm import CPU_PROFILE, SafetyViTWMConfig
from lerobot_safety.policies.safety_vit_wm.modeling_safety_vit_wm import SafetyViTWMPolicy
from lerobot_safety.shields.mps import chunk_max_failure_probability, mps_verdict
from lerobot_safety.world_models.base import wm_steps

STATE_DIM, ACTION_DIM, CHUNK = 8, 7, 16


def build_vit(use_tactile: bool = True) -> SafetyViTWMPolicy:
    s = CPU_PROFILE["image_size"]
    image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, s, s))
    cfg = SafetyViTWMConfig(
        **CPU_PROFILE, phase="encoder", device="cpu", push_to_hub=False, use_tactile=use_tactile,
        input_features={"observation.images.rgb": image, "observation.images.tactile": image,
                        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))},
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
    )
    policy = SafetyViTWMPolicy(cfg).eval()
    policy.model.failure_head_steps += 1  # random weights stand in for a trained head (timing only)
    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policy = build_vit()
    wm = policy.world_model
    size = CPU_PROFILE["image_size"]
    obs = {"rgb": torch.rand(1, 3, size, size), "tactile": torch.rand(1, 3, size, size),
           "state": torch.zeros(1, STATE_DIM)}
    prev = torch.zeros(1, ACTION_DIM)
    chunk = torch.randn(1, CHUNK, ACTION_DIM)
    with torch.inference_mode():
        latent = wm.filter_step(None, obs, None)

        def decide():
            z = wm.filter_step(latent, obs, prev)
            return mps_verdict(chunk_max_failure_probability(wm, z, chunk, action_stride=wm.frame_skip), 0.5)

        steps = wm_steps(CHUNK, wm.frame_skip)
        t_filter = timed(lambda: wm.filter_step(latent, obs, prev), args.repeats)
        t_decide = timed(decide, args.repeats)
        diffusion = build_diffusion(size)
        batch = {"observation.state": torch.zeros(1, 1, 4), "observation.images": torch.rand(1, 1, 1, 3, size, size)}
        cond = diffusion.diffusion._prepare_global_conditioning(batch)
        t_policy = timed(lambda: diffusion.diffusion.conditional_sample(1, global_cond=cond), max(args.repeats // 5, 5))
    c = policy.model.config
    print(f"safety_vit_wm CPU profile ({size}x{size}, {c.num_tokens} tokens x {c.token_dim}, history {c.history}, "
          f"predictor {c.depth} x {c.predictor_dim}), batch 1, {args.threads} thread(s), "
          f"load average {os.getloadavg()[0]:.1f}; median ms:")
    print(f"  filtering step                               {t_filter:8.3f}")
    print(f"  MPS decision, 16-step chunk ({steps} WM steps)   {t_decide:8.3f}   "
          f"(goal <= 20 ms: {'met' if t_decide <= 20 else 'NOT met'})")
    print(f"  diffusion whole-chunk inference              {t_policy:8.3f}   ({cfg_steps(diffusion)} denoising steps)")
    print(f"  ratio decision / diffusion                   {t_decide / t_policy:8.3f}")

if __name__ == "__main__":
    main()
