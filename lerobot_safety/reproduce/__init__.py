"""End-to-end reproductions of the method's case studies (``lerobot-safety reproduce <study>``).

:mod:`~lerobot_safety.reproduce.stages` is the resumable, checksummed stage graph; each study registers a
:class:`~lerobot_safety.reproduce.base.StudySpec` from its own package under ``studies/``.
"""


def study_names() -> list[str]:
    """Names of the registered studies (``reproduce`` choices)."""
    import lerobot_safety.reproduce.studies  # noqa: F401  (registers the built-in studies)
    from lerobot_safety.registry import STUDIES

    return STUDIES.names()
