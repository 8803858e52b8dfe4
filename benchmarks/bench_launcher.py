"""A ``lerobot-train`` started as a fresh process vs forked from the launcher (``reproduce/launcher.py``).

Trains the Thermal Unicycle diffusion nominal (the ``cpu`` profile's config, 32 px goal demonstrations) for
``--steps`` steps, alternating the two ways ``--reps`` times, and reports per run the wall time (start-up
included), LeRobot's mean logged update time and the final loss (both ways must give the same one).

    python benchmarks/bench_launcher.py --steps 60 --reps 2 [--busy 1]

``--busy 1`` keeps one other core busy (as a second stage would). Run it on an otherwise quiet machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _train(folder: Path, demos: Path, steps: int, use_launcher: bool) -> dict:
    from lerobot_safety.reproduce.studies.thermal_unicycle.study import CONFIGS
    from lerobot_safety.reproduce.train import policy_for_image_size, train_into

    config = CONFIGS / "diffusion_nominal_cpu.json"
    folder.mkdir(parents=True)
    overrides = {"policy.device": "cpu", "seed": 0, "log_freq": 10, "save_freq": 100_000}
    start = time.perf_counter()
    metrics = train_into(folder, config, demos, steps, overrides, desc="bench", progress=False,
                         policy=policy_for_image_size(config, 32))
    wall = time.perf_counter() - start
    updates = [float(x) for x in re.findall(r"updt_s:([0-9.]+)", (folder / "train.log").read_text())]
    return {"launcher": use_launcher, "wall_s": round(wall, 2), "mean_updt_s": round(sum(updates) / len(updates), 4),
            "loss": metrics.get("loss"), "started_as": (folder / "train.log").read_text().splitlines()[1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--reps", type=int, default=2)
    parser.add_argument("--busy", type=int, default=0, help="busy-looping processes beside the trainings")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from lerobot_safety.data.recording import record_dataset
    from lerobot_safety.reproduce import launcher

    out = Path(tempfile.mkdtemp(prefix="bench-launcher-"))
    demos = record_dataset(episodes=40, root=out / "demos", seed=args.seed + 1, image_size=32, policy="goal",
                           options={"goal": (0.0, 0.0)}, progress=False)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    rows = []
    try:
        with launcher.serving() as served:
            served.ready()
            for rep in range(args.reps):
                for use in (False, True):
                    if use:
                        rows.append(_train(out / f"fork{rep}", demos, args.steps, True))
                    else:
                        saved, launcher._current = launcher._current, None
                        address = os.environ.pop(launcher.ADDRESS_VAR)
                        try:
                            rows.append(_train(out / f"fresh{rep}", demos, args.steps, False))
                        finally:
                            launcher._current, os.environ[launcher.ADDRESS_VAR] = saved, address
                    print(json.dumps(rows[-1]), flush=True)
    finally:
        for p in busy:
            p.kill()
    fresh = [r for r in rows if not r["launcher"]]
    fork = [r for r in rows if r["launcher"]]
    summary = {k: {"fresh": round(sum(r[k] for r in fresh) / len(fresh), 4),
                   "fork": round(sum(r[k] for r in fork) / len(fork), 4)} for k in ("wall_s", "mean_updt_s")}
    summary["same_loss"] = len({r["loss"] for r in rows}) == 1
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
