"""Assemble the study's ``report.md`` / ``report.json`` from the stages' own Markdown, JSON and PNG outputs."""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lerobot_safety.reproduce.base import StudySpec
from lerobot_safety.reproduce.stages import MANIFEST

_IMAGE = re.compile(r"!\[([^\]]*)\]\(([^)]+)\)")


def _rebase_images(markdown: str, md_dir: str) -> str:
    """Make image links of a stage's Markdown relative to the study folder."""
    return _IMAGE.sub(lambda m: f"![{m.group(1)}]({m.group(2) if '/' in m.group(2) or ':' in m.group(2) else md_dir + '/' + m.group(2)})",
                      markdown)


def _demote_headings(markdown: str) -> str:
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 2) + " ", markdown, flags=re.MULTILINE)


def _collect_json(study: Path, result_files: Mapping[str, str]) -> dict[str, Any]:
    """Every number of the study: the stages' result JSONs (from a stage's manifest, e.g. a dataset's summary,
    its ``data``); a file that a run did not write (e.g. a stage its profile leaves out) is skipped."""
    numbers: dict[str, Any] = {}
    for name, rel in result_files.items():
        path = study / rel
        if path.is_file():
            data = json.loads(path.read_text())
            numbers[name] = data["data"] if Path(rel).name == MANIFEST else data
    return numbers


def write_report(study: Path, out: Path, timings: dict[str, float], profile: str, spec: StudySpec,
                 elapsed_s: float | None = None) -> None:
    """The report of ``spec``'s study folder ``study`` into ``out``.

    Every PNG beside a section's Markdown file and in its sub-folders is shown after it. ``elapsed_s``:
    wall-clock time of this invocation (stages overlap, so it is less than their sum).
    """
    md = [f"# {spec.title} study (profile `{profile}`)", "",
          "Every number below was measured by this run; the method's expected findings are quoted in italics.", ""]
    for title, rel, expectation in ((s.title, s.markdown, s.expectation) for s in spec.sections):
        path = study / rel
        md += [f"## {title}", ""]
        if expectation:
            md += [f"*Expected: {expectation}*", ""]
        md += [_demote_headings(_rebase_images(path.read_text(), str(Path(rel).parent))) if path.is_file()
               else f"(missing: `{rel}`)", ""]
        for png in sorted(path.parent.rglob("*.png")) if path.is_file() else []:
            link = png.relative_to(study).as_posix()
            if link not in "\n".join(md):
                md += [f"![{png.stem}]({link})", ""]
    total = sum(timings.values())
    md += ["## Wall time per stage", "", "| stage | wall time |", "|---|---|"]
    md += [f"| {name} | {seconds:.0f} s |" for name, seconds in timings.items()]
    md += [f"| **sum of stages** | **{total:.0f} s ({total / 60:.1f} min)** |"]
    if elapsed_s is not None:
        md += [(f"| **elapsed** (trainings ran side by side; skipped stages cost nothing) | **{elapsed_s:.0f} s "
               f"({elapsed_s / 60:.1f} min)** |")]
    md += [""]
    (out / "report.md").write_text("\n".join(md))
    (out / "report.json").write_text(json.dumps(
        {"profile": profile, "wall_time_s": timings, "total_wall_time_s": total, "elapsed_wall_time_s": elapsed_s,
         "results": _collect_json(study, spec.result_files)},
        indent=2, default=str))
