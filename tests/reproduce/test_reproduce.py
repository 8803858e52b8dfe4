"""The main job: resumable checksummed stages, and the whole Thermal Unicycle study on the tiny profile."""

import json
import math
import re
import subprocess

import pytest
from conftest import cli, walk_json

from lerobot_safety.reproduce.stages import Pipeline


def _stage(calls, text="x"):
    def run(tmp):
        calls.append(tmp.name)
        (tmp / "out.txt").write_text(text)
        return f"wrote {text}", {"text": text}

    return run


def test_stages_skip_when_valid_and_recompute_when_changed(tmp_path):
    calls = []
    pl = Pipeline(tmp_path, log=lambda m: None)
    pl.run("a", _stage(calls), {"p": 1})
    pl.run("b", _stage(calls, "y"), {"p": 1}, inputs=("a",))
    assert calls == [".partial-a", ".partial-b"] and (tmp_path / "a" / "manifest.json").is_file()

    pl = Pipeline(tmp_path, log=lambda m: None)  # a rerun: both up to date
    assert pl.run("a", _stage(calls), {"p": 1}).skipped
    assert pl.run("b", _stage(calls, "y"), {"p": 1}, inputs=("a",)).skipped
    assert len(calls) == 2

    (tmp_path / "a" / "out.txt").write_text("tampered")  # a modified output is never trusted...
    pl = Pipeline(tmp_path, log=lambda m: None)
    assert not pl.run("a", _stage(calls), {"p": 1}).skipped
    assert (tmp_path / "a" / "out.txt").read_text() == "x"
    assert pl.run("b", _stage(calls, "y"), {"p": 1}, inputs=("a",)).skipped  # ...same content: b still valid

    pl = Pipeline(tmp_path, log=lambda m: None)
    pl.run("a", _stage(calls, "z"), {"p": 2})  # new parameters -> new output -> dependents recompute
    assert not pl.run("b", _stage(calls, "y"), {"p": 1}, inputs=("a",)).skipped


def test_interrupted_stage_leaves_nothing_a_rerun_trusts(tmp_path):
    def crash(tmp):
        (tmp / "half.txt").write_text("half")
        raise KeyboardInterrupt

    pl = Pipeline(tmp_path, log=lambda m: None)
    with pytest.raises(KeyboardInterrupt):
        pl.run("a", crash, {})
    assert not (tmp_path / "a").exists() and (tmp_path / ".partial-a").exists()
    calls = []
    Pipeline(tmp_path, log=lambda m: None).run("a", _stage(calls), {})
    assert calls == [".partial-a"] and not (tmp_path / ".partial-a").exists()
    assert not (tmp_path / "a" / "half.txt").exists()
    with pytest.raises(RuntimeError, match="needs"):
        Pipeline(tmp_path, log=lambda m: None).run("b", _stage(calls), {}, inputs=("a",))


def test_finished_stage_never_points_at_its_temporary_folder(tmp_path):
    def run(tmp):
        (tmp / "sub").mkdir()
        (tmp / "sub" / "report.md").write_text(f"policy: `{tmp / 'shield'}`")
        (tmp / "weights.bin").write_bytes(str(tmp).encode())  # binary files are left alone
        return f"evaluated {tmp / 'shield'}", {"path": str(tmp / "shield"), "nested": [str(tmp)]}

    result = Pipeline(tmp_path, log=lambda m: None).run("mps", run, {})
    final = tmp_path / "mps"
    assert (final / "sub" / "report.md").read_text() == f"policy: `{final / 'shield'}`"
    assert result.summary == f"evaluated {final / 'shield'}"
    assert result.data["path"] == str(final / "shield") and result.data["nested"] == [str(final)]
    manifest = json.loads((final / "manifest.json").read_text())
    assert ".partial-" not in json.dumps(manifest["data"]) + manifest["summary"]
    assert (final / "weights.bin").read_bytes() == str(tmp_path / ".partial-mps").encode()
    assert Pipeline(tmp_path, log=lambda m: None).run("mps", run, {}).skipped  # checksums cover the rewrite


def test_run_all_overlaps_subprocess_stages_but_never_two_local_ones(tmp_path):
    import threading
    import time

    from lerobot_safety.reproduce.stages import Stage

    active: dict[str, int] = {"local": 0, "any": 0}
    peak: dict[str, int] = {"local": 0, "any": 0}
    order: list[str] = []
    lock = threading.Lock()

    def stage(name, local, seconds=0.2):
        def run(tmp):
            with lock:
                for k in ("any", "local") if local else ("any",):
                    active[k] += 1
                    peak[k] = max(peak[k], active[k])
                order.append(name)
            time.sleep(seconds)
            with lock:
                for k in ("any", "local") if local else ("any",):
                    active[k] -= 1
            return name, {}

        return Stage(name, run, {}, (), local)

    graph = [stage("data", True), stage("train_a", False), stage("train_b", False),
             stage("eval_a", True), stage("eval_b", True)]
    graph[1].inputs = ("data",)
    graph[2].inputs = ("data",)
    graph[3].inputs = ("train_a",)
    graph[4].inputs = ("train_b",)
    results = Pipeline(tmp_path, log=lambda m: None).run_all(graph, jobs=3)
    assert set(results) == {"data", "train_a", "train_b", "eval_a", "eval_b"}
    assert order[0] == "data" and set(order[1:3]) == {"train_a", "train_b"}
    assert peak["any"] == 2 and peak["local"] == 1  # the trainings overlapped; the evaluations did not

    def boom(tmp):
        raise ValueError("stage failed")

    graph = [Stage("x", boom, {}), Stage("y", _stage([]), {}, ("x",))]
    with pytest.raises(ValueError, match="stage failed"):
        Pipeline(tmp_path / "b", log=lambda m: None).run_all(graph, jobs=2)
    assert not (tmp_path / "b" / "y").exists()  # nothing downstream of a failure runs
    with pytest.raises(ValueError, match="unknown inputs"):
        Pipeline(tmp_path / "c", log=lambda m: None).run_all([Stage("z", boom, {}, ("nope",))])


def test_run_graph_schedules_several_pipelines_together(tmp_path):
    """Two studies' graphs on one schedule: inputs resolve inside each pipeline (both have a stage "data"),
    trainings of different pipelines overlap, local stages never overlap across pipelines."""
    import threading
    import time

    from lerobot_safety.reproduce.stages import Stage, run_graph

    active, peak, lock = {"local": 0, "any": 0}, {"local": 0, "any": 0}, threading.Lock()
    seen: list[tuple[str, str]] = []

    def stage(name, local, inputs=()):
        def run(tmp):
            with lock:
                seen.append((tmp.parent.name, name))
                for k in ("any", "local") if local else ("any",):
                    active[k] += 1
                    peak[k] = max(peak[k], active[k])
            time.sleep(0.2)
            with lock:
                for k in ("any", "local") if local else ("any",):
                    active[k] -= 1
            return name, {}

        return Stage(name, run, {}, inputs, local)

    a, b = Pipeline(tmp_path / "a", log=lambda m: None), Pipeline(tmp_path / "b", log=lambda m: None)
    nodes = [(p, s) for p in (a, b) for s in (stage("data", True), stage("train", False, ("data",)),
                                                stage("eval", True, ("train",)))]
    run_graph(nodes, jobs=4)
    assert set(a.results) == set(b.results) == {"data", "train", "eval"}
    assert (tmp_path / "a" / "eval" / "manifest.json").is_file() and (tmp_path / "b" / "eval").is_dir()
    for p in ("a", "b"):  # within a pipeline, the order of its own inputs holds
        own = [n for folder, n in seen if folder == p]
        assert own == ["data", "train", "eval"]
    assert peak["local"] == 1 and peak["any"] == 2  # a training ran beside a local stage of the other study
    with pytest.raises(ValueError, match="unknown inputs"):
        run_graph([(Pipeline(tmp_path / "c", log=lambda m: None), stage("x", True, ("data",)))])


def test_run_graph_starts_the_stage_most_work_waits_on_first(tmp_path):
    from lerobot_safety.reproduce.stages import Stage, run_graph

    order: list[str] = []

    def stage(name, inputs=()):
        def run(tmp):
            order.append(f"{tmp.parent.name}/{name}")
            return name, {}

        return Stage(name, run, {}, inputs, local=False)

    a, b = Pipeline(tmp_path / "a", log=lambda m: None), Pipeline(tmp_path / "b", log=lambda m: None)
    # listed first, but nothing waits on a/leaf; b/data unlocks two trainings and an evaluation after them
    nodes = [(a, stage("leaf")), (b, stage("data")), (b, stage("t1", ("data",))), (b, stage("t2", ("data",))),
             (b, stage("eval", ("t1", "t2")))]
    run_graph(nodes, jobs=1)
    assert order == ["b/data", "b/t1", "b/t2", "a/leaf", "b/eval"]


def test_run_graph_starts_the_longest_remaining_path_of_costs_first(tmp_path):
    """With cost hints, the stage whose chain of costs to the end is longest starts first, whatever the number
    of stages waiting on it: here a long nominal (10 + 5) before a dataset (2) that two short stages need
    (2 + 3 = 5); with one job, the order of the runs is the order of the choices."""
    from lerobot_safety.reproduce.stages import Stage, run_graph

    order: list[str] = []

    def stage(name, cost, inputs=()):
        def run(tmp):
            order.append(name)
            return name, {}

        return Stage(name, run, {}, inputs, local=False, cost=cost)

    p = Pipeline(tmp_path / "p", log=lambda m: None)
    nodes = [(p, stage("data", 2)), (p, stage("probe", 3, ("data",))), (p, stage("table", 1, ("data",))),
             (p, stage("nominal", 10)), (p, stage("mps", 5, ("nominal",))), (p, stage("table2", 0.5, ("probe",)))]
    run_graph(nodes, jobs=1)
    # paths: nominal 15, mps 5, data 2 + 3 + 0.5 = 5.5, probe 3.5, table 1, table2 0.5
    assert order == ["nominal", "data", "mps", "probe", "table", "table2"]
    # without costs, the dependents decide as before: data (3 wait on it) first
    order.clear()
    q = Pipeline(tmp_path / "q", log=lambda m: None)
    run_graph([(q, Stage(s.name, s.fn, {}, s.inputs, local=False)) for _, s in nodes], jobs=1)
    assert order == ["data", "probe", "nominal", "table", "mps", "table2"]


@pytest.mark.parametrize("study", ["thermal_unicycle", "wax_melting", "rice_pouring"])
def test_every_stage_of_a_cpu_study_has_a_cost_hint(tmp_path, study):
    """The shipped ``stage_costs_cpu.json`` names exactly the `cpu` graph's stages (a renamed or new stage
    fails here), every cost positive; other profiles have none (the dependents decide)."""
    from lerobot_safety.registry import get_study

    build = get_study(study).build
    graph = build(tmp_path, profile="cpu", device="cpu", progress=False, jobs=2).graph()
    assert {s.name for s in graph if s.cost is not None} == {s.name for s in graph} - {"report"}
    assert all(s.cost > 0 for s in graph if s.cost is not None)
    assert set(build(tmp_path, profile="cpu", device="cpu", progress=False).stage_costs()) == {
        s.name for s in graph} - {"report"}
    assert all(s.cost is None for s in build(tmp_path, profile="tiny", device="cpu", progress=False).graph())


@pytest.mark.parametrize("field, value", [("probe_frame_stride", 3), ("probe_seeds", 2), ("rollout_max_windows", 7),
                                          ("horizon_starts", 9)])
def test_a_diagnostics_setting_changes_only_the_diagnostics_stage(tmp_path, field, value):
    """Changing a probe / rollout setting of the profile reruns the diagnostics, not the data or the trainings."""
    from lerobot_safety.reproduce.studies.thermal_unicycle.study import ThermalUnicycleStudy

    def params(**profile):
        study = ThermalUnicycleStudy(tmp_path, profile="tiny", device="cpu", progress=False)
        for k, v in profile.items():
            setattr(study.profile, k, v)
        return {s.name: s.params for s in study.stages()}

    before, after = params(), params(**{field: value})
    diagnostics = {"diagnostics", "diagnostics_raw", "diagnostics_rgb", "diagnostics_mm", "diagnostics_rgb_mm",
                   "diagnostics_rollout", "diagnostics_rollout_rgb_mm", "diagnostics_horizon"}
    assert set(before) == set(after) and diagnostics <= set(before) and len(before) > 5
    changed = {name for name in before if before[name] != after[name]}
    assert changed == diagnostics
    assert all(after[name]["diagnostics"][field] == value for name in diagnostics)
    # a setting every stage reads still changes every stage
    widened = params(episodes=61)
    assert {name for name in before if before[name] != widened[name]} == set(before)


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    proc = subprocess.run([cli("lerobot-safety"), "reproduce", "thermal_unicycle", "--profile", "tiny",
                           "--out", str(out), "--seed", "0", "--device", "cpu"],
                          check=False, capture_output=True, text=True, timeout=3000)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return out, proc


def test_report_has_every_table_and_consistent_numbers(study):
    out, proc = study
    report = (out / "report.md").read_text()
    for heading in ("Observation signals", "World-model encoders: RGB", "Latent-state and 16-step open-loop",
                    "Prediction horizon", "Closed loop", "MPS shield: conformal calibration", "Wall time per stage"):
        assert heading in report, heading
    assert "(missing:" not in report
    for link in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (out / link).is_file(), f"broken image link {link}"
    numbers = json.loads((out / "report.json").read_text())
    assert set(numbers["results"]) == {"dataset", "probe_dataset", "diagnostics", "closed_loop", "mps"}
    assert numbers["results"]["probe_dataset"]["summary"]["episodes"] == 30  # the tiny profile's
    assert numbers["total_wall_time_s"] == pytest.approx(sum(numbers["wall_time_s"].values()))
    assert 0 < numbers["elapsed_wall_time_s"] <= numbers["total_wall_time_s"] + 5  # stages overlap
    assert "**elapsed**" in report
    checked_fractions = checked_intervals = 0
    for path, value in walk_json(numbers["results"]):
        if isinstance(value, dict) and {"ts", "fs", "fu", "tu"} <= set(value) and value.get("n"):
            assert value["ts"] + value["fs"] + value["fu"] + value["tu"] == pytest.approx(1.0), path
            checked_fractions += 1
        if (isinstance(value, dict) and {"rate", "low", "high"} <= set(value) and value["rate"] is not None
                and not math.isnan(value["rate"])):
            assert value["low"] - 1e-9 <= value["rate"] <= value["high"] + 1e-9, path
            checked_intervals += 1
    assert checked_fractions >= 4 and checked_intervals >= 6
    assert "up to date" not in proc.stdout  # a fresh run computed every stage
    for text in [*out.rglob("*.md"), *out.rglob("*.json")]:
        assert ".partial-" not in text.read_text(), f"{text} mentions a temporary stage folder"


def test_rerun_skips_finished_stages(study):
    out, _ = study
    before = (out / "report.json").read_text()
    proc = subprocess.run([cli("lerobot-safety"), "reproduce", "thermal_unicycle", "--profile", "tiny",
                           "--out", str(out), "--seed", "0", "--device", "cpu"],
                          check=False, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    skipped = re.findall(r"\[(\w+)\] up to date", proc.stdout)
    assert set(skipped) >= {"dataset", "probe_dataset", "wm_rgb", "wm_mm", "wm_rgb_mm", "hj_rgb", "hj_mm",
                            "hj_rgb_mm", "nominal", "diagnostics_raw", "diagnostics_mm", "diagnostics_rollout",
                            "diagnostics_horizon", "diagnostics", "closed_loop", "mps"}
    after = json.loads((out / "report.json").read_text())
    assert after["results"] == json.loads(before)["results"]


@pytest.mark.parametrize("foreign", ["user_folder", "other_manifest", "file"])
def test_stage_never_deletes_what_is_not_its_own(tmp_path, foreign):
    """Only folders with a stage manifest (or the .partial- prefix) are deleted; anything else is an error."""
    target = tmp_path / "dataset"
    if foreign == "file":
        target.write_text("keep me")
        keep = target
    else:
        target.mkdir()
        keep = target / "precious.txt"
        keep.write_text("keep me")
        if foreign == "other_manifest":
            (target / "manifest.json").write_text(json.dumps({"name": "someone else's"}))
    calls = []
    with pytest.raises(FileExistsError, match=r"dataset is in the way of the stage 'dataset'.*refusing to delete"):
        Pipeline(tmp_path, log=lambda m: None).run("dataset", _stage(calls), {})
    assert calls == [] and keep.read_text() == "keep me"
