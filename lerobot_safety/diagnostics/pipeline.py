"""World-model-facing diagnostics: the ``diagnose observability``, ``rollout`` and ``horizon`` pipelines.

Both pipelines read a LeRobot v3 safety dataset with the stock :class:`LeRobotDataset` (columns of its
``hf_dataset``, images decoded in batches), restrict it to trajectories the world model never saw, and
write JSON + a Markdown table + PNG plots to an output folder.

* :func:`diagnose_observability` -- per image modality (and their concatenation) an embedding of every
  frame, either the world model's encoder branch of that modality (``Enc_m(o^m_t)``, the CNN + MLP the
  RSSM feeds into its posterior) or, without a world model, the raw signal (area-downsampled pixels);
  then :func:`~lerobot_safety.diagnostics.stats.observability_probe` per modality with the trajectory as
  group. One row per modality: normalised MI, MI bits, accuracy, balanced accuracy, n.
* :func:`diagnose_rollout` -- windows of ``history + horizon`` frames of held-out trajectories; the
  first ``history`` frames are filtered (posterior mean), the RSSM imagines ``horizon`` steps open loop
  under the recorded actions, and every imagined step is classified unsafe iff ``l(f) < 0``; compared
  with the recorded labels via :func:`~lerobot_safety.diagnostics.stats.safety_confusion`. With two
  world models also the tables restricted to the (window, step) samples where their predictions
  disagree. Latent-state check: classification of the posterior after ``latent_history`` filtered steps.
  Strips of real vs imagined (decoded) frames with true and predicted labels.
* :func:`diagnose_horizon` -- from held-out safe states, the imagined time to failure under a fixed action
  sequence against the env's, reset to the same recorded state (:mod:`~lerobot_safety.diagnostics.horizon`).

Units: images are fed to the RSSM in ``[0, 1]`` (the model normalises each modality itself);
``action`` (and ``observation.state`` when the model uses it) go through the checkpoint's LeRobot
preprocessor (mean/std of the training data), exactly as in training.

Action convention (see :mod:`lerobot_safety.world_models.rssm`): the window ``s .. s+history+horizon-1``
is filtered on frames ``s .. s+history-1`` from the zero state (as in training, whose windows also start
from the zero state); imagination from the posterior at ``t = s+history-1`` under
``a_t, ..., a_{t+horizon-1}`` yields the priors at ``t+1 .. t+horizon``, compared with the labels of
those frames. These indices count world-model steps: for a model with ``frame_skip = k`` step ``i`` of a
window is frame ``s + i k`` of the episode and its action the env action at that frame
(:func:`~lerobot_safety.diagnostics.models.wm_actions`, through
:func:`~lerobot_safety.world_models.base.subsample_actions`). The observability probe embeds single frames
(no filtering), so it does not depend on ``frame_skip``.

The code lives in :mod:`~lerobot_safety.diagnostics.frames` (dataset reading, episode selection),
:mod:`~lerobot_safety.diagnostics.models` (world models fed with frames),
:mod:`~lerobot_safety.diagnostics.observability` and :mod:`~lerobot_safety.diagnostics.rollout`; this
module is the pipelines' public face and re-exports their API.
"""

from lerobot_safety.diagnostics.frames import SafetyFrames, load_safety_frames, resolve_episodes
from lerobot_safety.diagnostics.horizon import diagnose_horizon, horizon_metrics
from lerobot_safety.diagnostics.models import (
    WorldModel,
    check_frames,
    load_world_model,
    model_inputs,
    wm_actions,
)
from lerobot_safety.diagnostics.observability import (
    RAW_FEATURES,
    diagnose_observability,
    encoder_embeddings,
    intensity_statistics,
    observability_markdown,
    observability_table,
    raw_signal_embeddings,
)
from lerobot_safety.diagnostics.rollout import (
    confusion_markdown,
    diagnose_rollout,
    disagreement_confusions,
    filter_and_imagine,
    latent_state_predictions,
    make_windows,
    model_windows,
)

__all__ = [
    "RAW_FEATURES",
    "SafetyFrames",
    "WorldModel",
    "check_frames",
    "confusion_markdown",
    "diagnose_horizon",
    "diagnose_observability",
    "diagnose_rollout",
    "disagreement_confusions",
    "encoder_embeddings",
    "filter_and_imagine",
    "horizon_metrics",
    "intensity_statistics",
    "latent_state_predictions",
    "load_safety_frames",
    "load_world_model",
    "make_windows",
    "model_inputs",
    "model_windows",
    "observability_markdown",
    "observability_table",
    "raw_signal_embeddings",
    "resolve_episodes",
    "wm_actions",
]
