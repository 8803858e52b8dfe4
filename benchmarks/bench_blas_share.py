"""BLAS threads of the reproduce process beside a busy core: what ``share_threads`` buys the probes.

Run on demand: ``.venv/bin/python benchmarks/bench_blas_share.py [--busy 1] [--reps 3]``.
``--busy`` processes spin on as many cores (a stand-in for the training subprocesses that run beside the
studies' diagnostics). Side by side, in fresh interpreters, the observability probe's logistic fits (damped
Newton on 9,000 frames x 128 features, three penalties, the Thermal probe's size) run with the BLAS pools at
their default (one thread per core) and after ``share_threads(jobs=1 + busy)``. Printed: the median wall
and CPU time of each, and the ratio default / shared.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import statistics
import subprocess
import sys
import time

CHILD = """
import json, sys, time
import numpy as np
from lerobot_safety.diagnostics.stats import _fit_logistic
if sys.argv[1] == "shared":
    from lerobot_safety.reproduce.base import share_threads
    share_threads(int(sys.argv[2]))
rng = np.random.default_rng(0)
x = rng.normal(size=(9000, 128))
y = (x[:, 0] + 0.5 * rng.normal(size=9000) > 0).astype(float)
wall, cpu = time.perf_counter(), time.process_time()
for l2 in (1e-3, 1e-2, 1e-1):
    _fit_logistic(x, y, l2=l2, max_iter=200)
print(json.dumps({"wall": time.perf_counter() - wall, "cpu": time.process_time() - cpu}))
"""


def _spin(stop) -> None:
    while not stop.is_set():
        sum(i * i for i in range(10_000))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, default=1, help="spinning processes beside the fits")
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    stop = mp.Event()
    spinners = [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(args.busy)]
    for p in spinners:
        p.start()
    time.sleep(1.0)
    times = {"default": [], "shared": []}
    try:
        for _ in range(args.reps):
            for mode in times:  # alternate, so drifts in the machine's load hit both alike
                out = subprocess.run([sys.executable, "-c", CHILD, mode, str(1 + args.busy)], capture_output=True,
                                     text=True, check=True)
                times[mode].append(json.loads(out.stdout.strip().splitlines()[-1]))
    finally:
        stop.set()
        for p in spinners:
            p.join(timeout=5)
    for mode, runs in times.items():
        print(f"{mode:8s} wall {statistics.median(r['wall'] for r in runs):6.2f} s   "
              f"cpu {statistics.median(r['cpu'] for r in runs):6.2f} s")
    ratio = statistics.median(r["wall"] for r in times["default"]) / statistics.median(r["wall"] for r in times["shared"])
    print(f"default / shared wall time: {ratio:.1f}x (busy processes: {args.busy})")


if __name__ == "__main__":
    main()
