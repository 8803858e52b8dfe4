"""Rice Pouring simulation speed: control steps per second at 15 Hz control, on one core, full bottle.

Run on demand: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_rice.py [--size 64] [--steps 150]``.
Pins the process to one CPU and Mesa's llvmpipe rasteriser to one thread (``LP_NUM_THREADS=1``) unless
``--all-cores``. Reports, for the Rice Pouring env with a full bottle (goal: >= 60 control steps/s with
physics + RGB + tactile at 64 px):

* physics only: end-effector IK + 20 physics substeps + the rice model (outflow, launches, grain flights)
  per control step, no rendering;
* render only: one RGB frame with grains on the plate, one tactile frame;
* full ``env.step`` with the scripted pour (tilt to 95 degrees, grains spilling, hold, return), from reset;
* model build time and the 1-minute load average before and after, since a loaded machine slows every
  figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time


def _pin(all_cores: bool) -> None:
    if all_cores:
        return
    os.environ.setdefault("LP_NUM_THREADS", "1")  # must precede the GL context
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})


def _rate(fn, n: int, repeats: int = 3) -> float:
    """Median calls per second over ``repeats`` runs of ``n`` calls."""
    rates = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        rates.append(n / (time.perf_counter() - t))
    return statistics.median(rates)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64, help="image size (pixels), RGB and tactile")
    ap.add_argument("--steps", type=int, default=150, help="control steps per timed episode")
    ap.add_argument("--all-cores", action="store_true", help="do not pin to one core / one llvmpipe thread")
    ap.add_argument("--json", type=str, default=None, help="also write the results to this file")
    args = ap.parse_args()
    _pin(args.all_cores)
    os.environ.setdefault("MUJOCO_GL", "egl")
    load_before = os.getloadavg()[0]

    import numpy as np

    from lerobot_safety.envs.rice_pouring import RiceOperator, RicePouringGymEnv
    from lerobot_safety.envs.rice_pouring.env import CAMERA, bottle_radius

    t = time.perf_counter()
    env = RicePouringGymEnv(image_size=args.size, episode_length=args.steps, fill="full")
    build = time.perf_counter() - t

    def episode(render: bool) -> tuple[float, int]:
        obs = env.set_state(True)
        op = RiceOperator("pour", max_tilt=95.0, speed=0.6, hold_steps=30)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            action = op(obs["agent_pos"])
            if render:
                obs = env.step(action)[0]
            else:
                q, opening = env.controller(action)
                env.sim.step(q, max(opening, bottle_radius(env.rice)))
                env._pour()
                obs = {"agent_pos": env.agent_state()}
        return args.steps / (time.perf_counter() - t0), env.grains_spilled()

    physics = [episode(False) for _ in range(3)]
    full = [episode(True) for _ in range(3)]
    rgb_rate = _rate(lambda: env.sim.render_rgb(CAMERA, args.size), 100)
    tactile_rate = _rate(env.render_tactile, 200)
    results = {
        "image_size": args.size,
        "pinned_to_one_core": not args.all_cores,
        "build_s": round(build, 2),
        "physics_steps_per_s": round(statistics.median(r for r, _ in physics), 1),
        "rgb_frames_per_s": round(rgb_rate, 1),
        "tactile_frames_per_s": round(tactile_rate, 1),
        "env_steps_per_s": round(statistics.median(r for r, _ in full), 1),
        "grains_spilled_per_episode": int(np.median([n for _, n in full])),
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    env.close()
    print(json.dumps(results, indent=2))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
