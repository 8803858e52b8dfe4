"""FR3 / Wax Melting simulation speed: control steps per second at 15 Hz control, on one core.

Run on demand: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_fr3.py [--size 64] [--steps 300]``.
Pins the process to one CPU and Mesa's llvmpipe rasteriser to one thread (``LP_NUM_THREADS=1``) unless
``--all-cores``. Reports, for the Wax Melting env (goal: >= 80 control steps/s with physics + RGB + IR at
64 px on an idle core):

* physics only: end-effector IK + 20 physics substeps + thermal model per control step, no rendering;
* render only: one wrist RGB frame, one IR frame (segmentation render + temperature table);
* full ``env.step``: physics + RGB + IR + observation, with the hold operator's actions (pan on the plate)
  and with a moving arm (lift operator);
* model build time (asset parsing and decimation, once per process, then cached) and the 1-minute load
  average before and after, since a loaded machine slows every figure.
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
    ap.add_argument("--size", type=int, default=64, help="image size (pixels)")
    ap.add_argument("--steps", type=int, default=150, help="control steps per timed run")
    ap.add_argument("--all-cores", action="store_true", help="do not pin to one core / one llvmpipe thread")
    ap.add_argument("--json", type=str, default=None, help="also write the results to this file")
    args = ap.parse_args()
    _pin(args.all_cores)
    os.environ.setdefault("MUJOCO_GL", "egl")
    load_before = os.getloadavg()[0]

    import mujoco
    import numpy as np

    from lerobot_safety.envs.wax_melting import WaxMeltingGymEnv, WaxOperator
    from lerobot_safety.envs.wax_melting.env import CAMERA
    from lerobot_safety.envs.wax_melting.thermal import thermal_step

    t = time.perf_counter()
    env = WaxMeltingGymEnv(image_size=args.size, episode_length=10**9)
    build_s = time.perf_counter() - t
    t = time.perf_counter()
    WaxMeltingGymEnv(image_size=args.size).close()
    rebuild_s = time.perf_counter() - t
    env.reset(seed=0)
    sim, ctl = env.sim, env.controller
    hold = np.array([0, 0, 0, 0, 0, 0, -1.0])

    def physics():
        q, g = ctl(hold)
        sim.step(q, g)
        env.temperature, env.melted = thermal_step(env.temperature, env.melted, env.pan_height(), 0.0, env.dt)

    def rgb():
        sim.render_rgb(CAMERA, args.size)

    def ir():
        env.render_ir()

    obs = env.reset(seed=0)[0]
    operator = WaxOperator("hold", seed=0)

    def step_hold():
        nonlocal obs
        obs = env.step(operator(obs["agent_pos"]))[0]

    results = {
        "image_size": args.size,
        "one_core": not args.all_cores,
        "mesh_faces": int(sim.model.nmeshface),
        "build_s_first": build_s,
        "build_s_cached": rebuild_s,
        "physics_only_steps_per_s": _rate(physics, args.steps),
        "rgb_frames_per_s": _rate(rgb, args.steps),
        "ir_frames_per_s": _rate(ir, args.steps),
        "env_step_hold_per_s": _rate(step_hold, args.steps),
    }
    rates = []
    for seed in range(3):  # moving arm: lift to 12 cm and back down
        obs = env.reset(seed=seed)[0]
        lift = WaxOperator("lift", seed=seed, lift_step=0, lift_height=0.12)
        t = time.perf_counter()
        for _ in range(args.steps):
            obs = env.step(lift(obs["agent_pos"]))[0]
        rates.append(args.steps / (time.perf_counter() - t))
    results["env_step_lift_per_s"] = statistics.median(rates)
    results["physics_substeps_per_control_step"] = sim.config.substeps
    results["physics_timestep_s"] = float(sim.model.opt.timestep)
    results["load_avg_1min_before"] = load_before
    results["load_avg_1min_after"] = os.getloadavg()[0]
    results["mujoco"] = mujoco.__version__
    env.close()
    for key, value in results.items():
        print(f"{key:<36} {value:.3f}" if isinstance(value, float) else f"{key:<36} {value}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)


if __name__ == "__main__":
    main()
