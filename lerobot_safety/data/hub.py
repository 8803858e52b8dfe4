"""Dataset cards and pushing safety datasets to the Hugging Face Hub (``lerobot-safety push``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from string import Template

from lerobot_safety.data.recording import summarize_dataset

# Folders LeRobotDataset.push_to_hub leaves out (temporary PNGs of image features), and files that describe
# only this machine's recording process (the writer's lock).
_PUSH_IGNORED = ("images",)
_PUSH_IGNORED_FILES = ("meta/.safety_recording.lock",)


def card_template(name: str) -> Path:
    """The dataset-card template of the registered env ``name`` (shipped inside the env's package)."""
    from lerobot_safety.registry import ENVS, get_env

    path = get_env(name).card
    if path is None or not Path(path).is_file():
        available = [n for n in ENVS if ENVS.get(n).card is not None]
        raise FileNotFoundError(f"env {name!r} ships no dataset card template ({path}); envs with a card: {available}")
    return Path(path)


def render_dataset_card(root: str | Path, repo_id: str) -> str:
    """Fill the card template of the dataset's env with the dataset's own metadata and statistics."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    recording_file = root / "meta" / "safety_recording.json"
    if not recording_file.is_file():
        raise FileNotFoundError(
            f"{recording_file} is missing: the card describes how the data was generated, "
            "so only datasets recorded by `lerobot-safety record` (completed) can be carded"
        )
    recording = json.loads(recording_file.read_text())
    summary = summarize_dataset(root, repo_id)
    rows = []
    for key, ft in info["features"].items():
        names = ft.get("names")
        rows.append(f"| `{key}` | {ft['dtype']} | {tuple(ft['shape'])} | {', '.join(map(str, names)) if names else ''} |")
    values = {
        "repo_id": repo_id,
        "codebase_version": info.get("codebase_version", "v3.0"),
        "episodes": summary["episodes"],
        "frames": summary["frames"],
        "fps": summary["fps"],
        "unsafe_pct": f"{100 * summary['unsafe_frame_fraction']:.1f}",
        "episodes_with_failure": summary["episodes_with_failure"],
        "features_table": "\n".join(rows),
        **{k: recording[k] for k in ("image_size", "max_steps", "policy", "seed")},
    }
    return Template(card_template(recording["env"]).read_text()).substitute(values)


@dataclass
class UploadPlan:
    repo_id: str
    private: bool
    files: list[tuple[str, int]]  # (path in repo, size in bytes)
    card: str

    def describe(self) -> str:
        total = sum(size for _, size in self.files)
        lines = [f"would push {len(self.files)} files ({total / 1e6:.2f} MB) to dataset repo "
                 f"{self.repo_id} ({'private' if self.private else 'public'}):"]
        lines += [f"  {path}  ({size} B)" for path, size in self.files]
        lines.append(f"  README.md  (dataset card, {len(self.card.encode())} B, uploaded last)")
        return "\n".join(lines)


def upload_plan(root: str | Path, repo_id: str, private: bool = False) -> UploadPlan:
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"no LeRobot dataset at {root}")
    files = sorted(
        (p.relative_to(root).as_posix(), p.stat().st_size)
        for p in root.rglob("*")
        if p.is_file() and p.relative_to(root).parts[0] not in _PUSH_IGNORED
        and p.relative_to(root).as_posix() not in _PUSH_IGNORED_FILES
    )
    return UploadPlan(repo_id, private, files, render_dataset_card(root, repo_id))


def push_dataset(root: str | Path, repo_id: str, private: bool = False, dry_run: bool = False) -> UploadPlan:
    """Push with ``LeRobotDataset.push_to_hub``, then replace LeRobot's generated README with our card.

    Nothing local is modified. Without a token or without network access this fails with a clear
    message (the token itself is never printed).
    """
    plan = upload_plan(root, repo_id, private)
    if dry_run:
        return plan
    from huggingface_hub import HfApi, get_token
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if not get_token():
        raise PermissionError(
            "no Hugging Face token found: run `hf auth login` or set HF_TOKEN, then retry "
            f"(the local dataset at {root} is untouched)"
        )
    try:
        dataset = LeRobotDataset(repo_id, root=root)
        dataset.push_to_hub(private=private, allow_patterns=[path for path, _size in plan.files])  # the plan, exactly
        HfApi().upload_file(
            path_or_fileobj=plan.card.encode(), path_in_repo="README.md", repo_id=repo_id,
            repo_type="dataset", commit_message="Add lerobot_safety dataset card",
        )
    except Exception as err:  # network errors come in many types (requests, httpx, OSError, HfHubHTTPError)
        raise ConnectionError(
            f"pushing {root} to {repo_id} failed ({type(err).__name__}: {err}); "
            "the local dataset is intact"
        ) from err
    return plan
