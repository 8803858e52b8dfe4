"""The diagnostics of a world-model study computed in one stage or as stages of their own give the same folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from lerobot_safety.reproduce.stages import MANIFEST, Stage
from lerobot_safety.reproduce.studies.thermal_unicycle.study import ThermalUnicycleStudy

INPUTS = ("dataset", "probe_dataset", "wm_rgb", "wm_mm", "wm_rgb_mm")


def _study(out: Path, in_stages: bool) -> ThermalUnicycleStudy:
    class Study(ThermalUnicycleStudy):
        """The real graph and gathering; each part writes what it was asked to compute instead of computing it."""

        diagnostics_in_stages = in_stages

        def stage_probe(self, variant):
            def run(tmp):
                (tmp / "observability.json").write_text(json.dumps({"probe": variant}))
                (tmp / "observability.md").write_text(f"probe of {variant}\n")
                return "probed", {}

            return run

        def stage_rollout(self, stage):
            def run(tmp):
                (tmp / "rollout.json").write_text(json.dumps({"models": list(self.ROLLOUT_MODELS[stage])}))
                (tmp / "strip.png").write_bytes(stage.encode())
                return "rolled out", {}

            return run

        def stage_horizon(self, tmp):
            (tmp / "horizon.json").write_text(json.dumps({"starts": self.profile.horizon_starts, **self.HORIZON},
                                                         default=list))
            (tmp / "horizon_scatter.png").write_bytes(b"scatter")
            return "horizon", {}

    return Study(out, profile="tiny", device="cpu", progress=False, jobs=2)


def _diagnostics(out: Path, in_stages: bool) -> tuple[dict[str, bytes], list[Stage]]:
    study = _study(out, in_stages)
    stages = study.diagnostics_stages()
    inputs = [Stage(name, lambda tmp: ("", {}), {}) for name in INPUTS]
    study.pipeline.run_all([*inputs, *stages], jobs=2, workers=False)
    folder = out / "diagnostics"
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name != MANIFEST}, stages


def test_one_stage_and_stages_of_their_own_write_the_same_diagnostics(tmp_path):
    alone, one = _diagnostics(tmp_path / "one", in_stages=False)
    split, many = _diagnostics(tmp_path / "many", in_stages=True)
    assert alone == split
    assert json.loads(alone["diagnostics.json"]) == {
        "observability_raw": {"probe": None},
        "observability": {"rgb": {"probe": "rgb"}, "mm": {"probe": "mm"}, "rgb_mm": {"probe": "rgb_mm"}},
        "rollout": {"models": ["mm", "rgb"]},
        "rollout_rgb_mm": {"models": ["rgb_mm"]},
        "horizon": {"starts": 20, "actions": "demo:goal", "options": {"goal": [0.0, 0.0]},
                    "quantity_range": [0.6, 0.8], "env_horizon": 240, "history": 3},
    }
    assert set(alone) == {"diagnostics.json", "observability_raw/observability.json", "observability_raw/observability.md",
                          *(f"observability_{v}/observability.{ext}" for v in ("rgb", "mm", "rgb_mm")
                            for ext in ("json", "md")),
                          "rollout/rollout.json", "rollout/strip.png", "rollout_rgb_mm/rollout.json",
                          "rollout_rgb_mm/strip.png", "horizon/horizon.json", "horizon/horizon_scatter.png"}
    # one stage reads every input; as stages, each part reads only what it needs
    assert [(s.name, set(s.inputs)) for s in one] == [("diagnostics", set(INPUTS))]
    reads = {s.name: s.inputs for s in many}
    assert reads["diagnostics_raw"] == ("probe_dataset",)
    assert reads["diagnostics_mm"] == ("probe_dataset", "wm_mm")
    assert reads["diagnostics_rollout"] == ("dataset", "wm_mm", "wm_rgb")
    assert reads["diagnostics_horizon"] == ("dataset", "wm_rgb", "wm_mm", "wm_rgb_mm")
    assert reads["diagnostics"] == tuple(s.name for s in many[:-1])


@pytest.mark.parametrize("in_stages", [False, True])
def test_only_the_gathering_stage_stays_in_this_process(tmp_path, in_stages):
    graph = {s.name: s for s in _study(tmp_path, in_stages).graph()}
    assert (graph["diagnostics"].rebuild is None) is in_stages  # gathering: seconds; computing: a worker
    assert all(graph[name].rebuild is not None for name in graph if name.startswith("diagnostics_"))
