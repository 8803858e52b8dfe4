"""Coverage, error and speed of the observability probe on grouped data with a known MI.

Run on demand: ``.venv/bin/python benchmarks/bench_probe.py [--reps 50] [--dims 32 128 1024]``.
For each embedding dimension and each true ``I/H(Y)`` level, ``--reps`` independent data sets of
:func:`lerobot_safety.diagnostics.synthetic.grouped_gaussian_data` (``--groups`` trajectories of
``--frames`` correlated frames, the studies' held-out sizes) go through
:func:`lerobot_safety.diagnostics.stats.observability_probe`. Printed per level: the coverage of the
true value by the 95 % interval, the median absolute error and the mean signed error of the point
estimate, the mean interval width, the spread of the estimates over the repetitions and the median run
time of one probe call. ``--json`` also writes the table.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lerobot_safety.diagnostics.stats import observability_probe
from lerobot_safety.diagnostics.synthetic import grouped_gaussian_data


def run(levels, dims, reps, groups, frames, decay, seed) -> list[dict]:
    rows = []
    for dim in dims:
        for level in levels:
            est, low, high, secs, truth = [], [], [], [], None
            for r in tqdm(range(reps), desc=f"D={dim} I/H={level}", leave=False):
                data = grouped_gaussian_data(level, n_groups=groups, frames=frames, dim=dim, spectrum_decay=decay,
                                             seed=seed + 1000 * r)
                t0 = time.perf_counter()
                res = observability_probe(data.embeddings, data.labels, data.groups, seed=seed + r)
                secs.append(time.perf_counter() - t0)
                truth = data.true_normalized_mi
                est.append(res.mi_normalized)
                low.append(res.ci_low)
                high.append(res.ci_high)
            est_a, low_a, high_a = np.array(est), np.array(low), np.array(high)
            rows.append({
                "dim": dim, "level": level, "truth": truth, "reps": reps,
                "coverage": float(np.mean((low_a <= truth) & (truth <= high_a))),
                "misses_below": int(np.sum(truth < low_a)), "misses_above": int(np.sum(truth > high_a)),
                "median_abs_error": float(np.median(np.abs(est_a - truth))),
                "mean_error": float(np.mean(est_a - truth)),
                "sd_estimate": float(np.std(est_a, ddof=1)),
                "mean_width": float(np.mean(high_a - low_a)),
                "median_seconds": statistics.median(secs),
            })
            r_ = rows[-1]
            print(f"D={dim:5d} I/H={level:.2f}: coverage {r_['coverage']:.2f} (truth below/above the interval: "
                  f"{r_['misses_below']}/{r_['misses_above']})  MAE(median) {r_['median_abs_error']:.3f}  "
                  f"bias {r_['mean_error']:+.3f}  sd {r_['sd_estimate']:.3f}  width {r_['mean_width']:.3f}  "
                  f"{r_['median_seconds']:.2f} s/probe", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", type=float, nargs="+", default=[0.1, 0.3, 0.6, 0.9])
    ap.add_argument("--dims", type=int, nargs="+", default=[32, 128, 1024])
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--groups", type=int, default=110, help="trajectories per data set")
    ap.add_argument("--frames", type=int, default=75, help="frames per trajectory")
    ap.add_argument("--decay", type=float, default=1.0, help="covariance spectrum i^-decay (see synthetic.py)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="also write the table here")
    args = ap.parse_args()
    rows = run(args.levels, args.dims, args.reps, args.groups, args.frames, args.decay, args.seed)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
