"""The study contract: what a case study declares so that ``lerobot-safety reproduce <name>`` can run it.

A study package (``lerobot_safety/reproduce/studies/<name>/``) registers one :class:`StudySpec`
(:func:`lerobot_safety.registry.register_study`) at import: its stage graph lives in its own ``build``
(an object with ``run() -> report path``, usually built on :class:`lerobot_safety.reproduce.stages.Pipeline`),
its profiles, its report sections and the result files whose numbers go into ``report.json``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

__all__ = ["ReportSection", "Study", "StudySpec"]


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
