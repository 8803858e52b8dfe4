"""The launcher (``reproduce/launcher.py``): stage workers and ``lerobot-train`` forked from one process that imported
LeRobot once must behave like the fresh processes they replace, and compute the same."""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

import pytest

from lerobot_safety.reproduce import launcher as launcher_mod
from lerobot_safety.reproduce import train as train_mod
from lerobot_safety.reproduce.launcher import DEFAULT_PRELOAD, Launcher, current, serving, stage_env

HELPERS = textwrap.dedent('''
    """Targets for the launcher tests; importing this module appends a line to $IMPORT_LOG."""
    import json, os, sys

    with open(os.environ["IMPORT_LOG"], "a") as f:
        f.write(f"{os.getpid()}\\n")


    def report():
        print(json.dumps({"pid": os.getpid(), "ppid": os.getppid(), "argv": sys.argv, "cwd": os.getcwd(),
                          "env": os.environ.get("LAUNCHER_TEST_VAR")}), flush=True)
        print("to stderr", file=sys.stderr, flush=True)


    def fail_with_three():
        sys.exit(3)


    def raise_error():
        raise ValueError("broken on purpose")


    def die():
        os.kill(os.getpid(), 9)


    def nested():
        """A child that starts a grandchild through its own launcher, as a worker stage starts lerobot-train."""
        from lerobot_safety.reproduce.launcher import current, stage_env

        client = current(stage_env())
        if client is None:
            print("no launcher", flush=True)
            return 2
        r, w = os.pipe()
        handle = client.start("launcher_test_helpers:report", ["grandchild"], stdout=w)
        os.close(w)  # at once: the grandchild must hold its own copy
        out = os.read(r, 65536).decode()
        print(json.dumps({"code": client.wait(handle), "out": out}), flush=True)
        return 0
''')


@pytest.fixture(scope="module")
def helpers(tmp_path_factory):
    folder = tmp_path_factory.mktemp("launcher_helpers")
    (folder / "launcher_test_helpers.py").write_text(HELPERS)
    log = folder / "imports.log"
    saved = {k: os.environ.get(k) for k in ("PYTHONPATH", "IMPORT_LOG", "LAUNCHER_TEST_VAR")}
    os.environ["PYTHONPATH"] = os.pathsep.join([str(folder), *filter(None, [saved["PYTHONPATH"]])])
    os.environ["IMPORT_LOG"] = str(log)
    os.environ["LAUNCHER_TEST_VAR"] = "from the parent"
    yield folder, log
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def launcher(helpers):
    with serving(["launcher_test_helpers"]) as started:
        yield started


def _run(launcher, target, argv, tmp_path):
    out, err = tmp_path / "out.txt", tmp_path / "err.txt"
    with open(out, "w") as o, open(err, "w") as e:
        code = launcher.call(f"launcher_test_helpers:{target}", argv, stdout=o.fileno(), stderr=e.fileno())
    return code, out.read_text(), err.read_text()


def test_a_child_gets_the_callers_argv_cwd_env_and_output_and_imports_nothing_again(launcher, helpers, tmp_path,
                                                                                    monkeypatch):
    _, log = helpers
    monkeypatch.chdir(tmp_path)
    results = []
    for i in range(2):
        code, out, err = _run(launcher, "report", ["prog", f"--run={i}"], tmp_path)
        assert code == 0
        assert err == "to stderr\n"
        results.append(json.loads(out))
    for i, r in enumerate(results):
        assert r["argv"] == ["prog", f"--run={i}"]
        assert r["cwd"] == str(tmp_path)
        assert r["env"] == "from the parent"
        assert r["pid"] != os.getpid() and r["ppid"] != os.getpid()  # a child of the launcher, not of this process
    assert results[0]["pid"] != results[1]["pid"]
    assert results[0]["ppid"] == results[1]["ppid"]  # both forked by the one launcher ...
    assert log.read_text().split() == [str(results[0]["ppid"])]  # ... which imported the module once, for both


def test_exit_statuses_are_those_of_a_fresh_process(launcher, tmp_path):
    assert _run(launcher, "fail_with_three", ["x"], tmp_path)[0] == 3
    code, _, err = _run(launcher, "raise_error", ["x"], tmp_path)
    assert code == 1 and "ValueError: broken on purpose" in err
    assert _run(launcher, "die", ["x"], tmp_path)[0] == -1  # killed: no status came back


def test_a_child_starts_a_grandchild_through_the_same_launcher(launcher, tmp_path):
    code, out, _ = _run(launcher, "nested", ["child"], tmp_path)
    assert code == 0, out
    reply = json.loads(out)
    assert reply["code"] == 0
    grandchild = json.loads(reply["out"].splitlines()[0])
    assert grandchild["argv"] == ["grandchild"]


def test_a_child_runs_in_the_callers_environment_unless_a_start_up_variable_differs(launcher, tmp_path,
                                                                                     monkeypatch, capfd):
    monkeypatch.setenv("LAUNCHER_TEST_VAR", "changed after the launcher started")
    assert current(stage_env()) is launcher  # read at run time: the child takes the caller's value
    code, out, _ = _run(launcher, "report", ["x"], tmp_path)
    assert code == 0 and json.loads(out)["env"] == "changed after the launcher started"
    monkeypatch.setenv("OMP_NUM_THREADS", "5" if os.environ.get("OMP_NUM_THREADS") != "5" else "6")
    assert current(stage_env()) is None  # read when torch was imported: the caller starts a plain process
    assert "OMP_NUM_THREADS" in capfd.readouterr().err


def test_variables_that_the_imports_set_are_not_a_difference():
    served = {"A": "1", "LD_LIBRARY_PATH": "/cv2/lib64:", "OMP_NUM_THREADS": "1", "PYTEST_CURRENT_TEST": "t (setup)"}
    caller = {"A": "2", "OMP_NUM_THREADS": "1", "PYTEST_CURRENT_TEST": "t (call)"}
    # LD_LIBRARY_PATH was set by the launcher's import of cv2; A and PYTEST_CURRENT_TEST are not start-up variables
    assert launcher_mod.env_mismatch(caller, served, {"LD_LIBRARY_PATH"}) == set()
    assert launcher_mod.env_mismatch(caller, served, set()) == {"LD_LIBRARY_PATH"}
    assert launcher_mod.env_mismatch({**caller, "HF_HOME": "/x"}, served, {"LD_LIBRARY_PATH"}) == {"HF_HOME"}


def _no_launcher(monkeypatch):
    """As if no launcher were running here (the module's own one is set aside until the test ends)."""
    monkeypatch.setattr(launcher_mod, "_current", None)
    monkeypatch.delenv(launcher_mod.ADDRESS_VAR, raising=False)


def test_serving_names_its_socket_only_inside_the_block_and_stops_the_process(helpers, monkeypatch):
    _no_launcher(monkeypatch)
    with serving(["launcher_test_helpers"]) as started:
        assert os.environ[launcher_mod.ADDRESS_VAR] == started.address
        assert started.ready()
        proc = started._proc
    assert launcher_mod.ADDRESS_VAR not in os.environ
    assert proc.poll() is not None and not Path(started.address).exists()
    assert current(stage_env()) is None


def test_a_launcher_that_cannot_start_serves_nothing(helpers, capfd, monkeypatch):
    broken = Launcher(["no_such_module_for_the_launcher"])
    try:
        assert not broken.ready()
        monkeypatch.setattr(launcher_mod, "_current", broken)
        assert current(broken.env) is None  # its callers start plain processes
        assert "failed to start" in capfd.readouterr().err
    finally:
        broken.close()


def test_stage_env_is_offline_and_keeps_a_users_thread_setting(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    env = stage_env()
    assert env["HF_HUB_OFFLINE"] == env["HF_DATASETS_OFFLINE"] == "1" and env["WANDB_MODE"] == "disabled"
    assert env["OMP_NUM_THREADS"] == "7"
    monkeypatch.delenv("OMP_NUM_THREADS")
    assert stage_env()["OMP_NUM_THREADS"] == str(max(1, (os.cpu_count() or 2) // 2))


def test_what_the_launcher_imports_and_runs_still_exists_in_lerobot():
    """Fails loudly when LeRobot moves its training entry point or its plugin registration."""
    assert train_mod.entry_point("lerobot-train") == "lerobot.scripts.lerobot_train:main"
    for spec in DEFAULT_PRELOAD:
        obj = launcher_mod._resolve(spec)
        assert not (":" in spec and not callable(obj)), spec


def test_a_forked_lerobot_train_trains_the_same_model_as_a_fresh_one(tiny_unicycle_dataset, tmp_path, monkeypatch):
    from lerobot_safety.reproduce.base import TINY_WM_OVERRIDES
    from lerobot_safety.reproduce.studies.thermal_unicycle.study import CONFIGS

    overrides = {"policy.device": "cpu", "seed": 3, **TINY_WM_OVERRIDES, "num_workers": 1}
    config = CONFIGS / "rssm_rgb_cpu.json"
    policy = train_mod.policy_for_image_size(config, 16)

    def train(folder: Path):
        folder.mkdir()
        metrics = train_mod.train_into(folder, config, tiny_unicycle_dataset, 12, overrides, desc="t", progress=False,
                                       policy=policy)
        return metrics, (folder / "model" / "model.safetensors").read_bytes()

    _no_launcher(monkeypatch)
    fresh = train(tmp_path / "fresh")
    popen = train_mod.subprocess.Popen

    def no_subprocess(*args, **kwargs):
        raise AssertionError(f"lerobot-train started as a subprocess under the launcher: {args}")

    with serving():
        monkeypatch.setattr(train_mod.subprocess, "Popen", no_subprocess)
        forked = train(tmp_path / "forked")
        monkeypatch.setattr(train_mod.subprocess, "Popen", popen)
    timing = {"updt_s", "data_s", "s"}  # LeRobot's update / data times and samples per second
    assert {k: v for k, v in forked[0].items() if k not in timing} == {k: v for k, v in fresh[0].items()
                                                                       if k not in timing}
    assert "loss" in forked[0]
    assert forked[1] == fresh[1]  # the same weights, bit for bit
    log = (tmp_path / "forked" / "train.log").read_text()
    assert log.startswith(train_mod._console_script("lerobot-train")) and "End of training" in log


def test_a_launcher_whose_parent_was_killed_exits(tmp_path):
    """A killed ``reproduce`` leaves no launcher process behind."""
    import subprocess
    import sys
    import time

    script = ("import os, sys\n"
              "from lerobot_safety.reproduce.launcher import Launcher\n"
              "la = Launcher(['json'])\n"
              "assert la.ready()\n"
              "print(la._proc.pid, flush=True)\n"
              "os._exit(0)  # as if killed: nothing closes the launcher\n")
    with open(tmp_path / "stderr.txt", "w") as err:  # the launcher keeps its copy of stderr: not a pipe to wait on
        done = subprocess.run([sys.executable, "-c", script], check=False, stdout=subprocess.PIPE, stderr=err,
                              text=True, timeout=300)
    assert done.returncode == 0, (tmp_path / "stderr.txt").read_text()
    pid = int(done.stdout.split()[0])
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.5)
    os.kill(pid, 9)
    pytest.fail(f"the launcher {pid} outlived the process that started it by 30 s")
