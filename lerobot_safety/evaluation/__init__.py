"""Closed-loop evaluation: LeRobot's rollout with privileged safety records, rates, reports and plots.

* :mod:`~lerobot_safety.evaluation.rollout`: :func:`closed_loop_episodes` and :class:`EpisodeRecord`;
* :mod:`~lerobot_safety.evaluation.report`: rates with Wilson intervals, Markdown / JSON reports,
  :func:`evaluate_policy` and :func:`compare_policies`;
* :mod:`~lerobot_safety.evaluation.plots`: the safety quantity over time.
"""

from lerobot_safety.evaluation.report import (
    Rate,
    compare_policies,
    episode_summary,
    evaluate_policy,
    format_report_markdown,
    rate_names,
    summarize_records,
)
from lerobot_safety.evaluation.rollout import EpisodeRecord, closed_loop_episodes

__all__ = [
    "EpisodeRecord",
    "Rate",
    "closed_loop_episodes",
    "compare_policies",
    "episode_summary",
    "evaluate_policy",
    "format_report_markdown",
    "rate_names",
    "summarize_records",
]
