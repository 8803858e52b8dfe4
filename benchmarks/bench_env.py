"""Thermal Unicycle env throughput with both images rendered, on one core (goal: >= 2,000 steps/s).

Run on demand: ``.venv/bin/python benchmarks/bench_env.py [--image-size 128] [--steps 20000]``.
Reports the ratio against the goal and against a baseline that renders both images from scratch every
step (full-image distance fields, the straightforward way), run side by side.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")

from lerobot_safety.envs.thermal_unicycle import (  # noqa: E402
    _RGB_BODY,
    _RGB_DISK,
    ThermalUnicycleGymEnv,
    inside_disk,
    ir_intensity,
)


def naive_render(state: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    centres = (np.arange(size) + 0.5) / (size / 2) - 1
    wx, wy = np.meshgrid(centres, -centres)
    rgb = np.full((size, size, 3), 236, np.uint8)
    rgb[inside_disk(wx, wy)] = _RGB_DISK
    body = (wx - state[0]) ** 2 + (wy - state[1]) ** 2 <= 0.08**2
    rgb[body] = _RGB_BODY
    ir = np.zeros((size, size, 3), np.uint8)
    ir[body] = ir_intensity(state[4])
    return rgb, ir


def run(steps: int, image_size: int, naive: bool) -> float:
    env = ThermalUnicycleGymEnv(image_size=image_size)
    rng = np.random.default_rng(0)
    actions = rng.uniform(env.action_space.low, env.action_space.high, size=(steps, 2))
    env.reset(seed=0)
    start = time.perf_counter()
    for t in range(steps):
        _, _, terminated, truncated, _ = env.step(actions[t])
        if naive:
            naive_render(env.state, image_size)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20000)
    parser.add_argument("--image-size", type=int, default=128)
    args = parser.parse_args()
    ours = run(args.steps, args.image_size, naive=False)
    base = run(max(args.steps // 4, 1000), args.image_size, naive=True)
    print(f"image size {args.image_size}: env {ours:,.0f} steps/s (goal 2,000: x{ours / 2000:.2f}); "
          f"with a naive full-frame render added per step {base:,.0f} steps/s")


if __name__ == "__main__":
    main()
