"""Recording speed with worker processes: episodes per second of ``record_dataset`` for each worker count.

Run on demand: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_recording.py [--episodes 200] [--steps 150]
[--size 64] [--workers 1 2] [--envs wax_melting rice_pouring]``. Records each env (its default demonstrator)
into a temporary folder once per worker count, with the same seed, and reports the total time, the time to the
first written episode (start-up: building the env, and with workers spawning them), the steady episodes/s after
it, the time ``--extrapolate-to`` episodes would take (start-up + steady rate), whether the datasets of all worker
counts hold the same frames, and the 1-minute load average before and after: a loaded machine slows every
figure.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def _digest(root: Path) -> str:
    """A hash of every data parquet file's table (the frames), independent of when they were written."""
    import hashlib

    import pyarrow.parquet as pq

    h = hashlib.sha256()
    for path in sorted((root / "data").rglob("*.parquet")):
        h.update(repr(pq.read_table(path).to_pydict()).encode())
    return h.hexdigest()[:16]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--steps", type=int, default=150, help="max steps per episode")
    ap.add_argument("--size", type=int, default=64, help="image size (pixels)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--envs", nargs="+", default=["wax_melting", "rice_pouring"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--extrapolate-to", type=int, default=200, help="report the time this many episodes would take")
    ap.add_argument("--json", type=str, default=None, help="also write the results to this file")
    args = ap.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")

    from lerobot_safety.data.recording import record_dataset

    results = []
    with tempfile.TemporaryDirectory(prefix="bench_recording_") as tmp:
        for env in args.envs:
            digests = {}
            for workers in args.workers:
                load_before = os.getloadavg()[0]
                written: list[float] = []
                t = time.perf_counter()
                root = record_dataset(env=env, episodes=args.episodes, root=Path(tmp) / f"{env}_{workers}",
                                      seed=args.seed, image_size=args.size, max_steps=args.steps, workers=workers,
                                      progress=False, after_episode=lambda _ep, w=written: w.append(time.perf_counter()))
                wall = time.perf_counter() - t
                digests[workers] = _digest(root)
                startup = written[0] - t
                rate = (len(written) - 1) / (written[-1] - written[0]) if len(written) > 1 else 1 / startup
                row = {"env": env, "workers": workers, "episodes": args.episodes, "steps": args.steps,
                       "size": args.size, "wall_s": round(wall, 1), "first_episode_s": round(startup, 1),
                       "steady_episodes_per_s": round(rate, 3),
                       f"extrapolated_{args.extrapolate_to}_episodes_s": round(
                           startup + (args.extrapolate_to - 1) / rate, 1),
                       "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2)}
                results.append(row)
                print(json.dumps(row), flush=True)
            same = len(set(digests.values())) == 1
            print(json.dumps({"env": env, "same_frames_for_all_worker_counts": same}), flush=True)
            results.append({"env": env, "same_frames_for_all_worker_counts": same})
    print(f"cores available: {len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count()}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
