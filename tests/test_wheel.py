"""The built wheel is self-contained: shipped configs and dataset cards are package data.

The wheel is built from a copy of the sources (so the checkout gets no ``build/`` or ``egg-info``), installed
with ``pip install --no-deps --target`` (the dependencies are the test environment's own), and used from
another folder with only the install on ``PYTHONPATH``: the checkout must not be what gets imported.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import REPO_ROOT

from lerobot_safety.reproduce.configs import shipped_configs

CHECK = r"""
import contextlib, io, json, sys
from pathlib import Path
import lerobot_safety
from lerobot_safety.cli import main
from lerobot_safety.data.hub import card_template, render_dataset_card
from lerobot_safety.data.recording import record_dataset
from lerobot_safety.reproduce.configs import shipped_configs

site, work = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
configs = shipped_configs()
paths = [p for names in configs.values() for p in names.values()]
contents = {}
for path in paths:
    assert path.resolve().is_relative_to(site), path
    contents[f"{path.parent.parent.name}/{path.stem}"] = json.loads(path.read_text())
assert card_template("thermal_unicycle").resolve().is_relative_to(site)
from lerobot_safety.reproduce.studies.thermal_unicycle import ThermalUnicycleStudy
assert ThermalUnicycleStudy(work / "study", profile="cpu", device="cpu").stage_costs()  # the scheduler's hints
root = record_dataset(episodes=2, root=work / "dataset", seed=0, image_size=16, progress=False)
card = render_dataset_card(root, "someone/thermal-unicycle-test")
listing = io.StringIO()
with contextlib.redirect_stdout(listing):
    assert main(["configs"]) == 0
print(json.dumps({"file": lerobot_safety.__file__, "configs": {s: sorted(n) for s, n in configs.items()},
                  "contents": contents, "card": card, "listing": listing.getvalue()}))
"""


@pytest.fixture(scope="module")
def installed_wheel(tmp_path_factory) -> Path:
    """``--target`` folder holding the installed wheel of this checkout."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    src.mkdir()
    shutil.copy(REPO_ROOT / "pyproject.toml", src)
    shutil.copy(REPO_ROOT / "README.md", src)
    shutil.copytree(REPO_ROOT / "lerobot_safety", src / "lerobot_safety",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "--no-input"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q", "-w", str(tmp / "dist"),
                    str(src)], check=True, capture_output=True, timeout=300, cwd=tmp)
    (wheel,) = (tmp / "dist").glob("lerobot_safety-*.whl")
    site = tmp / "site"
    subprocess.run([*pip, "install", "--no-deps", "--no-index", "-q", "--target", str(site), str(wheel)],
                   check=True, capture_output=True, timeout=300, cwd=tmp)
    return site


def _env(site: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(site), HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled",
               OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    return env


def test_wheel_ships_configs_and_cards_and_imports_from_the_install(installed_wheel, tmp_path):
    site = installed_wheel
    proc = subprocess.run([sys.executable, "-c", CHECK, str(site), str(tmp_path)], check=False, env=_env(site), cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(out["file"]).resolve().is_relative_to(site.resolve()), out["file"]
    # the same configs as in the checkout, with the same contents (tests/reproduce/test_configs.py parses them)
    checkout = shipped_configs()
    assert out["configs"] == {s: sorted(n) for s, n in checkout.items()}
    assert out["contents"] == {f"{s}/{n}": json.loads(p.read_text()) for s, names in checkout.items()
                               for n, p in names.items()}
    assert out["contents"]["thermal_unicycle/rssm_mm_cpu"]["policy"]["type"] == "safety_rssm"
    # `lerobot-safety configs` lists them per study
    listed = out["listing"].split()
    assert [t for t in listed if t.endswith(":")] == [f"{study}:" for study in checkout]
    assert [t for t in listed if not t.endswith(":")] == [f"{s}/{n}" for s, names in checkout.items()
                                                         for n in sorted(names)]
    assert {"thermal_unicycle/rssm_mm_cpu", "thermal_unicycle/hj_filter_cpu", "wax_melting/rssm_mm_cpu",
            "rice_pouring/vit_wm_cpu"} <= set(listed)
    # the env's template, filled from the recorded dataset (substitute raises on any unfilled placeholder)
    assert "# Thermal Unicycle safety dataset (`someone/thermal-unicycle-test`)" in out["card"]


def test_wheel_console_script_lists_studies_and_prints_config_paths(installed_wheel, tmp_path):
    site = installed_wheel
    script = site / "bin" / "lerobot-safety"
    assert script.is_file(), sorted(p.name for p in (site / "bin").iterdir())
    env = _env(site)
    rep = subprocess.run([sys.executable, str(script), "reproduce", "--help"], check=False, env=env, cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert rep.returncode == 0, rep.stderr[-3000:]
    assert "thermal_unicycle" in rep.stdout
    one = subprocess.run([sys.executable, str(script), "configs", "thermal_unicycle/rssm_mm_cpu"], check=False,
                         env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert one.returncode == 0, one.stderr[-3000:]
    path = Path(one.stdout.strip())
    assert path.is_absolute() and path.resolve().is_relative_to(site.resolve()) and path.is_file()
    assert json.loads(path.read_text())["policy"]["type"] == "safety_rssm"
