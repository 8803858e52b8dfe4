"""Safety labels from a rule over a recorded stream (``lerobot-safety label``).

A dataset recorded on a real robot (e.g. by the stock ``lerobot-record``) holds only what the robot
observes. An :class:`ImageRule` turns one recorded image stream into the per-frame label
``observation.failure`` and its privileged quantity (stored as ``observation.environment_state``), e.g. the
method's wax rule "mean IR intensity over the wax region > 0.75". :func:`label_dataset` writes a *new*
dataset with every source feature, frame, episode boundary, task and fps plus those two features; the
source is only read.

Writing is all-or-nothing: the new dataset is built in a hidden sibling folder of ``out`` and renamed to
``out`` once complete (and committed, :mod:`lerobot_safety.data.durability`); any error removes it, and an
existing ``out`` (replaced only with ``overwrite``) stays untouched until the new one is complete.

Images are decoded and stored as lossless PNG frames; a video source is decoded (the frames its codec kept)
and stored as PNG frames too, so labelling never adds a second lossy encoding.
"""

from __future__ import annotations

import contextlib
import json
import math
import numbers
import os
import shutil
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lerobot_safety.data.schema import ENV_STATE_KEY, FAILURE_KEY, check_safety_dataset_features

__all__ = ["LABELLING_FILE", "STATISTICS", "ImageRule", "label_dataset", "read_labelling"]

STATISTICS = ("mean", "max")
LABELLING_FILE = "meta/safety_labelling.json"
# Columns LeRobot adds to every dataset itself (never copied as user features).
_DEFAULT_COLUMNS = ("timestamp", "frame_index", "episode_index", "index", "task_index")


@dataclass(frozen=True)
class ImageRule:
    """``failure = statistic(image[roi]) / 255 > threshold`` on one recorded image stream.

    * ``key``: the dataset feature, e.g. ``"observation.images.ir"`` (``HxWxC`` uint8 frames);
    * ``roi``: ``(x0, y0, x1, y1)`` as fractions of the image width (x) and height (y), ``0 <= x0 < x1 <= 1``;
      a pixel belongs to it iff its centre ``((col + 0.5) / W, (row + 0.5) / H)`` lies in the closed box;
    * ``channel``: the channel the rule reads, or ``None`` for grey (the mean over the channels);
    * ``statistic``: ``"mean"`` or ``"max"`` over the ROI's pixels, on the ``[0, 1]`` intensity scale;
    * ``threshold``: in ``[0, 1]``; a frame is unsafe iff the statistic is strictly above it;
    * ``quantity``: the name of the statistic in ``observation.environment_state``.
    """

    key: str
    roi: tuple[float, float, float, float]
    threshold: float
    channel: int | None = None
    statistic: str = "mean"
    quantity: str = "roi_intensity"

    def __post_init__(self) -> None:
        if not isinstance(self.key, str) or not self.key:
            raise ValueError(f"the rule's image key must be a feature name, got {self.key!r}")
        try:
            roi = tuple(float(v) for v in self.roi)
        except (TypeError, ValueError):
            raise ValueError(f"ROI must be 4 numbers x0,y0,x1,y1, got {self.roi!r}") from None
        if len(roi) != 4 or not all(math.isfinite(v) for v in roi):
            raise ValueError(f"ROI must be 4 finite numbers x0,y0,x1,y1, got {self.roi!r}")
        x0, y0, x1, y1 = roi
        if not all(0.0 <= v <= 1.0 for v in roi):
            raise ValueError(f"ROI {roi} lies outside the image: every coordinate must be a fraction in [0, 1]")
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"ROI {roi} is empty: it needs x0 < x1 and y0 < y1")
        object.__setattr__(self, "roi", roi)
        if isinstance(self.threshold, bool) or not isinstance(self.threshold, numbers.Real) \
                or not math.isfinite(self.threshold) or not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be a number in [0, 1] (the intensity scale), got {self.threshold!r}")
        object.__setattr__(self, "threshold", float(self.threshold))
        if self.channel is not None and (isinstance(self.channel, bool) or not isinstance(self.channel, int)
                                         or self.channel < 0):
            raise ValueError(f"channel must be a non-negative integer or None (grey), got {self.channel!r}")
        if self.statistic not in STATISTICS:
            raise ValueError(f"unknown statistic {self.statistic!r}; choose one of {STATISTICS}")
        if not isinstance(self.quantity, str) or not self.quantity:
            raise ValueError(f"the quantity needs a name, got {self.quantity!r}")

    # ------------------------------------------------------------------ geometry
    def mask(self, height: int, width: int) -> np.ndarray:
        """``[H, W]`` bool: the pixels whose centres lie in the ROI; an error if there is none."""
        x0, y0, x1, y1 = self.roi
        cols = (np.arange(width) + 0.5) / width
        rows = (np.arange(height) + 0.5) / height
        mask = ((rows >= y0) & (rows <= y1))[:, None] & ((cols >= x0) & (cols <= x1))[None, :]
        if not mask.any():
            raise ValueError(f"ROI {self.roi} contains no pixel centre of a {height}x{width} image; enlarge it")
        return mask

    def check_features(self, features: Mapping[str, Mapping[str, Any]]) -> None:
        """Raise a clear ``ValueError`` unless ``features`` has the rule's image stream and the ROI fits it."""
        if self.key not in features:
            images = [k for k, f in features.items() if f.get("dtype") in ("image", "video")]
            raise ValueError(f"the rule reads {self.key!r}, which the dataset does not have; its image streams: "
                             f"{images or 'none'}")
        feature = features[self.key]
        shape = tuple(feature.get("shape", ()))
        if feature.get("dtype") not in ("image", "video") or len(shape) != 3:
            raise ValueError(f"{self.key!r} is not an image stream (dtype {feature.get('dtype')!r}, shape {shape})")
        height, width, channels = _hwc(shape, feature.get("names"))
        if self.channel is not None and self.channel >= channels:
            raise ValueError(f"channel {self.channel} does not exist: {self.key!r} has {channels} channel(s)")
        self.mask(height, width)

    # ------------------------------------------------------------------ evaluation
    def value(self, image: np.ndarray, mask: np.ndarray | None = None) -> float:
        """The statistic of one ``HxW`` or ``HxWxC`` uint8 frame, in ``[0, 1]``."""
        img = np.asarray(image)
        if img.dtype != np.uint8:
            raise ValueError(f"{self.key}: frames must be uint8 (0..255), got {img.dtype}")
        if img.ndim == 3:
            if self.channel is None:
                img = img.mean(axis=-1)
            elif self.channel < img.shape[-1]:
                img = img[..., self.channel]
            else:
                raise ValueError(f"channel {self.channel} does not exist: the frames have {img.shape[-1]}")
        elif img.ndim != 2 or (self.channel or 0) > 0:
            raise ValueError(f"{self.key}: expected HxW or HxWxC frames, got shape {img.shape}")
        mask = self.mask(*img.shape) if mask is None else mask
        pixels = img[mask]
        return float(pixels.mean() if self.statistic == "mean" else pixels.max()) / 255.0

    def apply(self, frames: Iterable[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """``(failure [N] bool, quantity [N] float64)`` of a sequence of frames of one stream."""
        values, mask = [], None
        for frame in frames:
            frame = np.asarray(frame)
            if mask is None:
                mask = self.mask(*frame.shape[:2])
            values.append(self.value(frame, mask))
        quantity = np.asarray(values, dtype=np.float64)
        return quantity > self.threshold, quantity

    def describe(self) -> str:
        channel = "grey" if self.channel is None else f"channel {self.channel}"
        return (f"observation.failure = 1 iff the {self.statistic} {channel} intensity of {self.key} over the ROI "
                f"{self.roi} (fractions x0, y0, x1, y1) exceeds {self.threshold:g} on [0, 1]")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "roi": list(self.roi)}


def _hwc(shape: Sequence[int], names: Sequence[str] | None) -> tuple[int, int, int]:
    """``(height, width, channels)`` of an image feature (LeRobot stores ``HxWxC``; ``names`` may say CHW)."""
    if names is not None and list(names)[:1] == ["channels"]:
        return int(shape[1]), int(shape[2]), int(shape[0])
    return int(shape[0]), int(shape[1]), int(shape[2])


# ---------------------------------------------------------------------------------------------- datasets
def _is_dataset(path: Path) -> bool:
    return (path / "meta" / "info.json").is_file()


def _check_paths(source: Path, out: Path, overwrite: bool) -> None:
    if not _is_dataset(source):
        raise FileNotFoundError(f"{source} is not a LeRobot dataset (no meta/info.json)")
    src, dst = source.resolve(), out.resolve()
    if dst == src or dst in src.parents or src in dst.parents:
        raise ValueError(f"--out {out} must be a new folder outside the source dataset {source} (and not contain "
                         "it): the source is never modified")
    if out.is_file():
        raise FileExistsError(f"{out} is a file, not a dataset folder")
    if out.exists() and any(out.iterdir()):
        if not _is_dataset(out):
            raise FileExistsError(f"{out} exists, is not empty and is not a LeRobot dataset; refusing to touch it")
        if not overwrite:
            raise FileExistsError(f"a dataset already exists at {out}; pass --overwrite to replace it")


def _output_features(source_features: Mapping[str, Mapping[str, Any]], rule: ImageRule) -> dict[str, dict]:
    clash = [k for k in (FAILURE_KEY, ENV_STATE_KEY) if k in source_features]
    if clash:
        raise ValueError(f"the source dataset already has {clash}; labelling adds these features and never "
                         "replaces recorded ones")
    features: dict[str, dict] = {}
    for key, feature in source_features.items():
        if key in _DEFAULT_COLUMNS:
            continue
        feature = {k: v for k, v in feature.items() if k != "info"}  # video info describes the source's files
        if feature["dtype"] == "video":
            feature["dtype"] = "image"
        feature["shape"] = tuple(feature["shape"])
        features[key] = feature
    features[ENV_STATE_KEY] = {"dtype": "float32", "shape": (1,), "names": [rule.quantity]}
    features[FAILURE_KEY] = {"dtype": "float32", "shape": (1,), "names": ["failure"]}
    check_safety_dataset_features(features)
    return features


def _image_frame(feature: Mapping[str, Any], value: Any) -> np.ndarray:
    """A frame as LeRobot returns it (``CxHxW``: float in [0, 1] for PNG frames, uint8 for videos with
    ``return_uint8``) as the ``HxWxC`` uint8 array it was recorded as (``round(255 x)`` is exact for PNG frames)."""
    arr = np.asarray(value)
    if arr.dtype != np.uint8:
        arr = np.round(np.clip(arr.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)
    shape = tuple(feature["shape"])
    if arr.shape != shape and arr.ndim == 3 and np.moveaxis(arr, 0, -1).shape == shape:
        arr = np.moveaxis(arr, 0, -1)
    if arr.shape != shape:
        raise ValueError(f"a frame has shape {arr.shape}, the dataset declares {shape}")
    return np.ascontiguousarray(arr)


def _frame_value(feature: Mapping[str, Any], value: Any) -> Any:
    if feature["dtype"] in ("image", "video"):
        return _image_frame(feature, value)
    if feature["dtype"] == "string":
        return value
    return np.asarray(value).reshape(tuple(feature["shape"])).astype(feature["dtype"])


def label_dataset(
    source: str | Path,
    out: str | Path,
    rule: ImageRule,
    *,
    source_repo_id: str | None = None,
    repo_id: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> Path:
    """Write ``out``: the dataset at ``source`` with ``observation.failure`` and the rule's quantity added.

    Every source feature (videos become PNG frames), frame, episode, task, fps and robot type is kept;
    timestamps are LeRobot's ``frame_index / fps``. ``meta/safety_labelling.json`` records the rule and the
    source. Raises a clear error before anything is written if the rule does not fit the source (see
    :meth:`ImageRule.check_features`) or ``out`` exists (unless ``overwrite``).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm.auto import tqdm

    from lerobot_safety.data import durability

    source, out = Path(source), Path(out)
    _check_paths(source, out, overwrite)
    src = LeRobotDataset(source_repo_id or f"local/{source.name}", root=source, video_backend="pyav",
                         return_uint8=True)
    rule.check_features(src.meta.features)
    features = _output_features(src.meta.features, rule)
    repo_id = repo_id or f"local/{out.name}"
    tasks = {int(i): str(t) for t, i in zip(src.meta.tasks.index, src.meta.tasks["task_index"], strict=True)}
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.labelling-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    if progress:  # one bar for the labelling, not one per saved episode from `datasets`
        import datasets

        datasets.disable_progress_bars()
    dst = None
    try:
        dst = LeRobotDataset.create(repo_id=repo_id, fps=src.fps, features=features, root=tmp,
                                    robot_type=src.meta.robot_type, use_videos=False)
        mask = None
        bar = tqdm(total=src.num_frames, desc=f"labelling {source.name}", unit="frame", disable=not progress)
        for ep in range(src.meta.total_episodes):
            episode = src.meta.episodes[ep]
            for idx in range(int(episode["dataset_from_index"]), int(episode["dataset_to_index"])):
                item = src[idx]
                frame = {k: _frame_value(f, item[k]) for k, f in features.items() if k in src.meta.features}
                image = frame[rule.key]
                if mask is None:
                    mask = rule.mask(*image.shape[:2])
                value = rule.value(image, mask)
                frame[ENV_STATE_KEY] = np.array([value], dtype=np.float32)
                frame[FAILURE_KEY] = np.array([float(value > rule.threshold)], dtype=np.float32)
                frame["task"] = tasks[int(item["task_index"])]
                dst.add_frame(frame)
                bar.update()
            dst.save_episode()
        bar.close()
        dst.finalize()
        durability.write_json_atomically(tmp / LABELLING_FILE, {
            "rule": rule.to_dict(), "description": rule.describe(), "source": str(source.resolve()),
            "source_repo_id": src.repo_id, "episodes": src.meta.total_episodes, "frames": src.num_frames})
        durability.write_commit(tmp)
        _replace(tmp, out)
    except BaseException:
        if dst is not None:  # close LeRobot's open writers first: closing later would write into tmp again
            with contextlib.suppress(Exception):
                dst.finalize()
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _replace(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` to ``out``; an old ``out`` is removed only once the new one is in place."""
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.replaced-{os.getpid()}"
        os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        if old is not None:
            os.replace(old, out)
        raise
    if old is not None:
        shutil.rmtree(old)


def read_labelling(root: str | Path) -> dict | None:
    """The rule and source a labelled dataset was made from (``None`` for other datasets)."""
    path = Path(root) / LABELLING_FILE
    return json.loads(path.read_text()) if path.is_file() else None
