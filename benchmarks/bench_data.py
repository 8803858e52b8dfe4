"""Saving and loading safety datasets: LeRobot's own code paths against ours, side by side.

Run on demand: ``MUJOCO_GL=egl .venv/bin/python benchmarks/bench_data.py [--episodes 60] [--windows 3200]
[--reps 3]``. Two measurements, each in fresh interpreters that alternate between the two settings, so a
drift in the machine's load hits both alike:

- *recording*: ``record_dataset`` of ``--episodes`` Thermal Unicycle episodes (32 px RGB + IR, the ``cpu``
  profile's data) with LeRobot's per-frame image embedding (``LEROBOT_SAFETY_EPISODE_EMBEDDING=0``) and with
  the one-pass embedding of :mod:`lerobot_safety.data.episode_embedding`;
- *windows*: ``--windows`` random 16-frame training windows (every key of the world models) read through
  ``LeRobotDataset`` from a dataset of 400 recorded episodes, without the frame cache
  (``LEROBOT_SAFETY_FRAME_CACHE_MB=0``) and with it (:mod:`lerobot_safety.data.window_queries`); 3,200
  windows are what 200 training steps at batch 16 read.

Printed: the median wall time of each setting, the ratio, and whether both settings gave the same frames
(recording: the same data tables; windows: the same tensors).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from bench_recording import _digest  # the data tables' hash (benchmarks/ is this script's folder)

RECORD = """
import json, sys, time
from lerobot_safety.data.recording import record_dataset
t = time.perf_counter()
record_dataset(episodes=int(sys.argv[2]), root=sys.argv[1], seed=0, image_size=32, progress=False)
print(json.dumps({"wall": time.perf_counter() - t}))
"""

WINDOWS = """
import hashlib, json, random, sys, time
import torch
torch.set_num_threads(1)
import lerobot_safety.data  # installs the window queries
from lerobot.datasets.lerobot_dataset import LeRobotDataset
root = sys.argv[1]
fps = LeRobotDataset("local/bench", root=root).fps
keys = ["observation.images.rgb", "observation.images.ir", "observation.state", "action",
        "observation.failure", "observation.environment_state"]
ds = LeRobotDataset("local/bench", root=root, delta_timestamps={k: [i / fps for i in range(16)] for k in keys})
rng = random.Random(0)
picks = [rng.randrange(len(ds)) for _ in range(int(sys.argv[2]))]
h = hashlib.sha256()
t = time.perf_counter()
items = [ds[i] for i in picks]
wall = time.perf_counter() - t
for item in items[:: max(1, len(items) // 200)]:
    for k in keys:
        h.update(item[k].numpy().tobytes())
print(json.dumps({"wall": wall, "digest": h.hexdigest()[:16]}))
"""


SWITCHES = ("LEROBOT_SAFETY_EPISODE_EMBEDDING", "LEROBOT_SAFETY_FRAME_CACHE_MB")


def _run(code: str, args: list[str], env: dict[str, str]) -> dict:
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, env=env)
    if out.returncode:
        raise RuntimeError(f"benchmark child failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _compare(name: str, code: str, settings: dict[str, dict[str, str]], args_for, reps: int,
             digest=None) -> dict:
    """``digest(args)``: the frames a run wrote, for children that print none themselves."""
    runs: dict[str, list[dict]] = {s: [] for s in settings}
    for rep in range(reps):
        for setting, extra in settings.items():
            env = {k: v for k, v in os.environ.items() if k not in SWITCHES}  # each setting says its own
            env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1",
                       **extra)
            args = args_for(setting, rep)
            run = _run(code, args, env)
            if digest is not None:
                run["digest"] = digest(args)
            runs[setting].append(run)
    base, ours = settings
    median = {s: statistics.median(r["wall"] for r in rs) for s, rs in runs.items()}
    digests = {r["digest"] for rs in runs.values() for r in rs}
    result = {"measurement": name, **{f"{s}_s": round(m, 2) for s, m in median.items()},
              "ratio": round(median[base] / median[ours], 2), "same_frames": len(digests) == 1}
    print(json.dumps(result))
    return result


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=60, help="episodes per timed recording")
    ap.add_argument("--windows", type=int, default=3200, help="training windows per timed read")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    with open("/proc/loadavg") as f:
        print(f"load average before: {f.read().split()[0]}")
    with tempfile.TemporaryDirectory(prefix="bench_data_") as tmp:
        tmp = Path(tmp)
        _compare("recording", RECORD,
                 {"lerobot_embedding": {"LEROBOT_SAFETY_EPISODE_EMBEDDING": "0"},
                  "one_pass_embedding": {"LEROBOT_SAFETY_EPISODE_EMBEDDING": "1"}},
                 lambda s, rep: [str(tmp / f"rec_{s}_{rep}"), str(args.episodes)], args.reps,
                 digest=lambda run_args: _digest(Path(run_args[0])))
        data = tmp / "windows"
        _run(RECORD, [str(data), "400"], dict(os.environ, OMP_NUM_THREADS="1"))
        _compare("windows", WINDOWS,
                 {"no_frame_cache": {"LEROBOT_SAFETY_FRAME_CACHE_MB": "0"}, "frame_cache": {}},
                 lambda s, rep: [str(data), str(args.windows)], args.reps)
    with open("/proc/loadavg") as f:
        print(f"load average after: {f.read().split()[0]}")


if __name__ == "__main__":
    main()
