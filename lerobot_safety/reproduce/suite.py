"""``lerobot-safety reproduce all``: every registered study on one stage graph, with a report index.

Each study keeps its own folder ``OUT/<study>`` (the same stages, manifests and report as
``reproduce <study> --out OUT/<study>``, so either command resumes the other's work); their stages are
scheduled together by :func:`lerobot_safety.reproduce.stages.run_graph`, so one study's trainings run beside
another's evaluations. ``OUT/index.md`` / ``OUT/index.json`` link the reports and give every stage's wall time.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from lerobot_safety.reproduce.base import PipelineStudy, default_jobs, share_threads
from lerobot_safety.reproduce.stages import run_graph


def _studies(names: list[str] | None) -> list[str]:
    import lerobot_safety.reproduce.studies  # noqa: F401  (the built-in studies register at import)
    from lerobot_safety.registry import STUDIES

    return list(names) if names else list(STUDIES)


def reproduce_all(out: str | Path, profile: str = "cpu", seed: int = 0, device: str | None = None,
                  jobs: int | None = None, studies: list[str] | None = None, progress: bool = True) -> Path:
    """Run ``studies`` (default: all registered) on ``profile`` into ``out/<study>``; returns ``out/index.md``."""
    from lerobot_safety.registry import get_study

    out = Path(out)
    names = _studies(studies)
    specs = [get_study(n) for n in names]
    lacking = [s.name for s in specs if profile not in s.profiles]
    if lacking:
        raise ValueError(f"profile {profile!r} is not defined for {', '.join(lacking)}")
    built = [s.build(out / s.name, profile=profile, seed=seed, device=device, jobs=jobs, progress=progress)
             for s in specs]
    not_graphs = [s.name for s, b in zip(specs, built, strict=True) if not isinstance(b, PipelineStudy)]
    if not_graphs:
        raise TypeError(f"reproduce all needs stage-graph studies (PipelineStudy); not: {', '.join(not_graphs)}")
    jobs = jobs or default_jobs(built[0].device)
    share_threads(jobs)
    start = time.perf_counter()
    run_graph([(b.pipeline, stage) for b in built for stage in b.graph(start)], jobs=jobs, workers=jobs > 1)
    reports = {b.study: b.finish() for b in built}
    return write_index(out, built, reports, profile, elapsed_s=time.perf_counter() - start)


def write_index(out: Path, built: list[PipelineStudy], reports: dict[str, Path], profile: str,
                elapsed_s: float) -> Path:
    md = [f"# lerobot_safety case studies (profile `{profile}`)", "",
          ("Each study's report holds its tables, plots and the method's expected findings; its stages ran on one "
          "graph with the other studies' stages (trainings and evaluations side by side, each in a process of "
          "its own)."), "",
          "| study | report | its stages' wall time (sum) | done after |", "|---|---|---|---|"]
    index: dict = {"profile": profile, "elapsed_wall_time_s": elapsed_s, "studies": {}}
    for study in built:
        data = json.loads((study.out / "report.json").read_text())
        stage_s = data["wall_time_s"]
        link = reports[study.study].relative_to(out).as_posix()
        done = data.get("elapsed_wall_time_s")
        md.append(f"| {study.spec.title} | [{link}]({link}) | {sum(stage_s.values()) / 60:.1f} min | "
                  f"{(done or 0) / 60:.1f} min |")
        index["studies"][study.study] = {"report": link, "wall_time_s": stage_s, "done_after_s": done}
    md += ["", f"**Elapsed for all studies: {elapsed_s:.0f} s ({elapsed_s / 60:.1f} min).**", "",
           "## Wall time per stage", "", "| study | stage | wall time |", "|---|---|---|"]
    for study in built:
        md += [f"| {study.study} | {name} | {seconds:.0f} s |"
               for name, seconds in index["studies"][study.study]["wall_time_s"].items()]
    md.append("")
    (out / "index.md").write_text("\n".join(md))
    (out / "index.json").write_text(json.dumps(index, indent=2))
    return out / "index.md"
