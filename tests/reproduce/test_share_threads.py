"""``share_threads``: the reproduce process's torch and BLAS pools get their share of the cores."""

import json
import os
import subprocess
import sys

CODE = """
import json, os
import numpy, scipy.linalg, torch  # numpy's and scipy's OpenBLAS are loaded before the limit
from threadpoolctl import threadpool_info
before = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
from lerobot_safety.reproduce import base
base.os.cpu_count = lambda: 4
base.share_threads(4)  # 4 jobs on 4 cores: one thread each
after = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
print(json.dumps({"before": before, "after": after, "torch": torch.get_num_threads(),
                  "openblas_env": os.environ.get("OPENBLAS_NUM_THREADS"), "mkl_env": os.environ.get("MKL_NUM_THREADS")}))
"""


def test_share_threads_limits_the_blas_pools_already_loaded_and_sets_the_default_for_later_ones():
    env = {k: v for k, v in os.environ.items() if k not in ("MKL_NUM_THREADS", "OMP_NUM_THREADS")}
    env["OPENBLAS_NUM_THREADS"] = "2"  # the user's setting: the loaded pools start with 2 threads
    out = subprocess.run([sys.executable, "-c", CODE], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["before"] and all(n == 2 for n in got["before"]), got
    assert len(got["after"]) == len(got["before"]) and all(n == 1 for n in got["after"]), got
    assert got["torch"] == 1
    assert got["openblas_env"] == "2" and got["mkl_env"] == "1", got  # a user's value is kept, a default is set
