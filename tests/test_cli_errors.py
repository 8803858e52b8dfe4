"""Every `lerobot-safety` command turns bad input and bad files into one line naming the problem and exit 2;
`--debug` shows the traceback instead."""

from __future__ import annotations

import subprocess

import pytest
from conftest import cli, cli_env
from factories import save_with_processors, tiny_diffusion_config, tiny_rssm_config

IMG = 16


def _run(*args):
    return subprocess.run([cli("lerobot-safety"), *args], capture_output=True, text=True, timeout=600, env=cli_env())


def _one_line_error(proc, *needles):
    lines = [line for line in proc.stderr.splitlines() if line.startswith("lerobot-safety ")]
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    assert len(lines) == 1 and all(n in lines[0] for n in needles), proc.stderr[-3000:]


@pytest.fixture(scope="module")
def parts(tiny_unicycle_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("cli_parts")
    nominal = save_with_processors(tiny_diffusion_config(IMG), tiny_unicycle_dataset, root / "diffusion")
    world_model = save_with_processors(tiny_rssm_config("mm", IMG), tiny_unicycle_dataset, root / "rssm")
    return nominal, world_model


def test_truncated_weights_are_one_line_naming_the_file(parts, tmp_path):
    nominal, world_model = parts
    broken = tmp_path / "rssm"
    broken.mkdir()
    for f in world_model.iterdir():
        (broken / f.name).write_bytes(f.read_bytes())
    weights = broken / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    proc = _run("shield", "--nominal", str(nominal), "--world-model", str(broken), "--eps", "0.3",
                "--out", str(tmp_path / "shield"))
    _one_line_error(proc, "shield: error:", str(weights))
    assert not (tmp_path / "shield").exists()
    debug = _run("--debug", "shield", "--nominal", str(nominal), "--world-model", str(broken), "--eps", "0.3",
                 "--out", str(tmp_path / "shield"))
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_bad_config_json_names_the_file(parts, tmp_path):
    nominal, world_model = parts
    bad = tmp_path / "rssm"
    bad.mkdir()
    for f in world_model.iterdir():
        (bad / f.name).write_bytes(f.read_bytes())
    (bad / "config.json").write_text("{ not json")
    proc = _run("shield", "--nominal", str(nominal), "--world-model", str(bad), "--eps", "0.3",
                "--out", str(tmp_path / "shield"))
    _one_line_error(proc, "shield: error:", "config.json")


def test_unwritable_root_is_one_line(tmp_path):
    """A --root that cannot be created (here: below a file; a read-only folder fails the same way for users
    who are not root) is one line naming the path, and nothing is written."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    proc = _run("record", "--episodes", "1", "--root", str(blocker / "ds"), "--image-size", "16")
    _one_line_error(proc, "record: error:", str(blocker))
    assert blocker.read_text() == "not a folder"


def test_unknown_study_profile_and_bad_option_are_one_line(tmp_path):
    _one_line_error(_run("reproduce", "thermal_unicycle", "--profile", "huge", "--out", str(tmp_path / "s")),
                    "no profile 'huge'")
    _one_line_error(_run("record", "--episodes", "1", "--root", str(tmp_path / "d"), "--option", "1x=2"),
                    "--option expects KEY=VALUE")
