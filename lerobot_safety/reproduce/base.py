"""The study contract: what a case study declares so that ``lerobot-safety reproduce <name>`` can run it.

A study package (``lerobot_safety/reproduce/studies/<name>/``) registers one :class:`StudySpec`
(:func:`lerobot_safety.registry.register_study`) at import: its stage graph lives in its own ``build``
(an object with ``run() -> report path``, usually built on :class:`lerobot_safety.reproduce.stages.Pipeline`),
its profiles, its report sections and the result files whose numbers go into ``report.json``.

Most studies subclass :class:`PipelineStudy`: they declare their profiles and their stage graph
(:meth:`PipelineStudy.stages`), and the base class adds the report stage, runs the graph alone
(``reproduce <study>``) or lets ``reproduce all`` schedule every study's stages on one graph.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Mapping
from copy import deepcopy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

from lerobot_safety.reproduce.stages import Pipeline, Stage

__all__ = ["PipelineStudy", "ReportSection", "Study", "StudySpec", "default_jobs", "share_threads"]


class Study(Protocol):
    def run(self) -> Path: ...


@dataclass(frozen=True)
class ReportSection:
    """One report section: a stage's Markdown file (relative to the study folder) and the method's expectation."""

    title: str
    markdown: str
    expectation: str = ""


@dataclass(frozen=True)
class StudySpec:
    name: str
    env: str
    title: str
    description: str
    profiles: tuple[str, ...]
    # (out, profile=..., seed=..., device=..., jobs=...) -> Study
    build: Callable[..., Study]
    sections: tuple[ReportSection, ...] = ()
    # result name -> JSON file (relative to the study folder) copied into report.json's "results"
    result_files: Mapping[str, str] = field(default_factory=dict)
    extra: Mapping[str, Any] = field(default_factory=dict)


def default_jobs(device: str) -> int:
    """Trainings that may run at once: on a CPU each takes a share of the cores (``train.py``'s thread
    default), so two on a machine with >= 2 cores; on a GPU they would only queue for it."""
    return min(2, os.cpu_count() or 1) if device == "cpu" else 1


def share_threads(jobs: int) -> None:
    """This process's evaluations share the machine with ``jobs - 1`` training subprocesses."""
    if jobs > 1:
        import torch

        torch.set_num_threads(max(1, (os.cpu_count() or 1) // jobs))


class PipelineStudy:
    """A study on the stage graph: subclasses set ``study`` (the registered name) and ``profiles`` (name ->
    profile dataclass with a ``name`` field) and implement :meth:`stages`.

    ``run()`` runs the graph plus the report stage into ``out`` and copies ``report.md`` / ``report.json`` to
    ``out``; :func:`lerobot_safety.reproduce.suite.reproduce_all` runs several studies' :meth:`graph` together.
    """

    study: ClassVar[str]
    profiles: ClassVar[Mapping[str, Any]]
    configs: ClassVar[Path]  # the study's shipped ``configs/`` folder

    def __init__(self, out: str | Path, profile: str = "cpu", seed: int = 0, device: str | None = None,
                 progress: bool = True, jobs: int | None = None):
        if profile not in self.profiles:
            raise ValueError(f"unknown profile {profile!r} for the {self.study} study; choose one of "
                             f"{sorted(self.profiles)}")
        import torch

        self.profile = deepcopy(self.profiles[profile])
        self.seed = seed
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.progress = progress
        self.jobs = jobs or default_jobs(self.device)
        self.pipeline = Pipeline(out)
        self.out = self.pipeline.out
        self._start = time.perf_counter()

    @property
    def spec(self) -> StudySpec:
        from lerobot_safety.registry import get_study

        return get_study(self.study)

    def _params(self, **extra) -> dict[str, Any]:
        return {"profile": self.profile.__dict__, "seed": self.seed, "device": self.device, **extra}

    def path(self, stage: str, *parts: str) -> Path:
        return self.out / stage / Path(*parts) if parts else self.out / stage

    def config(self, name: str) -> Path:
        """The shipped config ``configs/<name>_<profile.wm_profile>.json`` a stage starts from."""
        return self.configs / f"{name}_{self.profile.wm_profile}.json"

    def train(self, tmp: Path, config: Path, dataset: Path, steps: int, overrides: dict[str, Any], desc: str,
              policy: dict[str, Any] | None = None) -> dict[str, float]:
        """A stage's ``lerobot-train`` run (:func:`~lerobot_safety.reproduce.train.train_into`) on the study's
        device and seed; ``policy``'s raw policy fields replace the config's, and the image fields follow the
        profile's ``image_size``. Returns the metrics of the last logged step."""
        from lerobot_safety.reproduce.train import policy_for_image_size, train_into

        return train_into(tmp, config, dataset, steps, {"policy.device": self.device, "seed": self.seed, **overrides},
                          desc=desc, progress=self.progress,
                          policy={**(policy or {}), **policy_for_image_size(config, self.profile.image_size)})

    def stages(self) -> list[Stage]:
        """The study's stages (without the report), as a graph."""
        raise NotImplementedError

    def stage_report(self, tmp: Path) -> tuple[str, dict]:
        from lerobot_safety.reproduce.report import write_report

        timings = {name: r.wall_s for name, r in self.pipeline.results.items()}
        write_report(self.out, tmp, timings, self.profile.name, self.spec, elapsed_s=time.perf_counter() - self._start)
        return "report.md and report.json written", {}

    def graph(self, start: float | None = None) -> list[Stage]:
        """:meth:`stages` plus the report stage, which waits for all of them; elapsed time counts from ``start``."""
        self._start = time.perf_counter() if start is None else start
        stages = self.stages()
        return [*stages, Stage("report", self.stage_report, self._params(time=time.time()),
                               inputs=tuple(s.name for s in stages))]

    def finish(self) -> Path:
        """Copy the report stage's files to the study folder; returns ``report.md``."""
        report = self.out / "report.md"
        shutil.copyfile(self.path("report", "report.md"), report)
        shutil.copyfile(self.path("report", "report.json"), self.out / "report.json")
        self.pipeline.log(f"{self.study} study finished in {time.perf_counter() - self._start:.0f} s: {report}")
        return report

    def run(self) -> Path:
        share_threads(self.jobs)
        self.pipeline.run_all(self.graph(), jobs=self.jobs)
        return self.finish()
