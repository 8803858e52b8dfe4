"""Local stages in worker processes of their own (``run_graph(..., workers=True)``): they overlap, their results
are the ones a rerun trusts, a worker's failure comes back with its traceback, and a rebuilt graph that
disagrees with the parent's is refused."""

import json
import os
import sys
import textwrap

import pytest

from lerobot_safety.reproduce.stages import Pipeline, Rebuild, StageWorkerError, run_graph

# A graph module the worker imports by name: "data" writes a file; "eval_a" and "eval_b" each announce
# themselves and then wait for the other (a rendezvous through files), so they finish only if they ran at the
# same time; "broken" raises. Each computing stage records the process it ran in.
GRAPH_MODULE = '''
import json, os, time
from pathlib import Path

from lerobot_safety.reproduce.stages import Pipeline, Rebuild, Stage


def _record(tmp, **extra):
    (tmp / "ran.json").write_text(json.dumps({"pid": os.getpid(), **extra}))


def data(tmp):
    (tmp / "numbers.txt").write_text("1 2 3")
    _record(tmp)
    return "three numbers", {"n": 3}


def evaluation(me, other, rendezvous):
    def run(tmp):
        rendezvous.mkdir(parents=True, exist_ok=True)
        (rendezvous / me).write_text("here")
        deadline = time.monotonic() + 60
        while not (rendezvous / other).exists():
            if time.monotonic() > deadline:
                raise TimeoutError(f"{me} waited 60 s for {other}: the two stages did not run at the same time")
            time.sleep(0.05)
        numbers = (tmp.parent / "data" / "numbers.txt").read_text()
        _record(tmp, read=numbers)
        return f"{me} read {numbers}", {"me": me}
    return run


def broken(tmp):
    (tmp / "half.txt").write_text("half")
    raise ValueError("the broken stage fails on purpose")


def graph(out, tag="a", with_broken=False):
    out = Path(out)
    rebuild = Rebuild("stage_graph_for_workers:graph", {"out": str(out), "tag": tag, "with_broken": with_broken})
    rendezvous = out / "rendezvous"
    stages = [Stage("data", data, {"tag": tag}, rebuild=rebuild),
              Stage("eval_a", evaluation("eval_a", "eval_b", rendezvous), {"tag": tag}, ("data",), rebuild=rebuild),
              Stage("eval_b", evaluation("eval_b", "eval_a", rendezvous), {"tag": tag}, ("data",), rebuild=rebuild)]
    if with_broken:
        stages.append(Stage("broken", broken, {}, ("eval_a",), rebuild=rebuild))
        stages.append(Stage("after", data, {}, ("broken",), rebuild=rebuild))
    return Pipeline(out, log=lambda m: None), stages
'''


@pytest.fixture
def graph_module(tmp_path, monkeypatch):
    """The graph module above, importable here and in the worker processes (through PYTHONPATH)."""
    folder = tmp_path / "modules"
    folder.mkdir()
    (folder / "stage_graph_for_workers.py").write_text(textwrap.dedent(GRAPH_MODULE))
    monkeypatch.syspath_prepend(str(folder))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(folder), os.environ.get("PYTHONPATH")) if p))
    sys.modules.pop("stage_graph_for_workers", None)
    import stage_graph_for_workers

    yield stage_graph_for_workers
    sys.modules.pop("stage_graph_for_workers", None)


def _ran(out, stage):
    return json.loads((out / stage / "ran.json").read_text())


def test_local_stages_run_side_by_side_in_their_own_processes(tmp_path, graph_module):
    out = tmp_path / "run"
    logged: list[str] = []
    pipeline, stages = graph_module.graph(out)
    pipeline.log = logged.append
    run_graph([(pipeline, s) for s in stages], jobs=2, workers=True)
    pids = {name: _ran(out, name)["pid"] for name in ("data", "eval_a", "eval_b")}
    assert os.getpid() not in pids.values() and len(set(pids.values())) == 3  # three workers, none of them us
    # the two evaluations met at the rendezvous (else one raised after 60 s), and read the data stage's file
    assert _ran(out, "eval_a")["read"] == _ran(out, "eval_b")["read"] == "1 2 3"
    assert {n: r.skipped for n, r in pipeline.results.items()} == {"data": False, "eval_a": False, "eval_b": False}
    assert pipeline.results["eval_a"].summary == "eval_a read 1 2 3"
    assert pipeline.results["data"].data["n"] == 3
    assert sum("(worker process)" in line for line in logged) == 3
    assert not list(out.glob(".partial-*")) and not list(out.glob(".worker-*"))

    # a rerun in this process trusts what the workers wrote: every stage is up to date
    again, stages = graph_module.graph(out)
    again.run_all(stages, jobs=1)
    assert all(r.skipped for r in again.results.values()) and set(again.results) == {"data", "eval_a", "eval_b"}


def test_without_workers_or_without_a_recipe_a_stage_computes_here(tmp_path, graph_module):
    from dataclasses import replace

    pipeline, stages = graph_module.graph(tmp_path / "a")
    pipeline.run_all(stages[:1], jobs=2)  # workers off (the default)
    assert _ran(tmp_path / "a", "data")["pid"] == os.getpid()
    pipeline, stages = graph_module.graph(tmp_path / "b")
    run_graph([(pipeline, replace(stages[0], rebuild=None))], jobs=2, workers=True)
    assert _ran(tmp_path / "b", "data")["pid"] == os.getpid()


def test_a_failing_worker_raises_its_traceback_and_nothing_downstream_runs(tmp_path, graph_module):
    out = tmp_path / "run"
    pipeline, stages = graph_module.graph(out, with_broken=True)
    with pytest.raises(StageWorkerError, match="the broken stage fails on purpose") as err:
        run_graph([(pipeline, s) for s in stages], jobs=2, workers=True)
    assert "'broken' failed in its worker process (exit 1)" in str(err.value) and "Traceback" in str(err.value)
    assert not (out / "broken").exists() and not (out / "after").exists()
    assert (out / "eval_a" / "manifest.json").is_file()  # what finished before the failure is kept
    assert not list(out.glob(".worker-*"))


def test_a_worker_whose_rebuilt_stage_differs_refuses_to_run(tmp_path, graph_module):
    """The parent's stage has other parameters than the one the recipe rebuilds: the worker must not compute
    (nor write) a stage under a key it was not asked for."""
    out = tmp_path / "run"
    pipeline, stages = graph_module.graph(out)
    pipeline.run_in_worker(stages[0])
    stages[1].params = {"tag": "something else"}
    with pytest.raises(StageWorkerError, match="other parameters or inputs"):
        pipeline.run_in_worker(stages[1])
    assert not (out / "eval_a").exists() and not (out / ".partial-eval_a").exists()


def test_adopting_a_changed_input_fails(tmp_path, graph_module):
    out = tmp_path / "run"
    pipeline, stages = graph_module.graph(out)
    done = pipeline.run(stages[0].name, stages[0].fn, stages[0].params)
    fresh = Pipeline(out, log=lambda m: None)
    assert fresh.adopt("data", done.data["_key"]).data["n"] == 3
    (out / "data" / "numbers.txt").write_text("1 2 4")
    with pytest.raises(StageWorkerError, match="missing or changed"):
        Pipeline(out, log=lambda m: None).adopt("data", done.data["_key"])


def test_a_stage_without_a_recipe_cannot_go_to_a_worker(tmp_path):
    from lerobot_safety.reproduce.stages import Stage

    with pytest.raises(ValueError, match="no rebuild recipe"):
        Pipeline(tmp_path, log=lambda m: None).run_in_worker(Stage("x", lambda tmp: ("x", {}), {}))
    assert Rebuild("m:f", {}).target == "m:f"


def test_a_built_in_study_sends_its_computing_stages_to_workers_and_an_unregistrable_one_does_not(tmp_path):
    """Only a study whose module registers it at import can be rebuilt by a fresh process (a study registered
    inside a function, e.g. a test fixture, cannot); the report always stays here."""
    import importlib

    from lerobot_safety.registry import get_study
    from lerobot_safety.reproduce.base import rebuild_study
    from lerobot_safety.reproduce.studies.thermal_unicycle.study import ThermalUnicycleStudy

    study = ThermalUnicycleStudy(tmp_path, profile="tiny", device="cpu", progress=False, jobs=2)
    graph = study.graph()
    local = {s.name for s in graph if s.local}
    sent = {s.name for s in graph if s.rebuild is not None}
    # the diagnostics' parts compute in workers; gathering them takes seconds, here
    assert sent == local - {"report", "diagnostics"}
    assert {"dataset", "probe_dataset", "diagnostics_raw", "diagnostics_mm", "closed_loop", "mps"} <= sent
    modules = {s.rebuild.kwargs["module"] for s in graph if s.rebuild is not None}
    assert modules == {"lerobot_safety.reproduce.studies.thermal_unicycle"}
    assert get_study(importlib.import_module(modules.pop()).STUDY_SPEC.name).build is ThermalUnicycleStudy
    # what a worker rebuilds has the same parameters stage by stage
    pipeline, rebuilt = rebuild_study(**next(s.rebuild.kwargs for s in graph if s.rebuild is not None))
    assert pipeline.out == study.out
    assert {s.name: s.params for s in rebuilt if s.name != "report"} == {
        s.name: s.params for s in graph if s.name != "report"}

    class Unregistrable(ThermalUnicycleStudy):
        registered_by = None

    assert all(s.rebuild is None for s in Unregistrable(tmp_path, profile="tiny", device="cpu", jobs=2).graph())
