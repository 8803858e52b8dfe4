"""``lerobot-safety reproduce thermal_unicycle``: the whole Thermal Unicycle study, end to end.

Stages (each resumable and checksummed, see :mod:`lerobot_safety.reproduce.stages`):

1. ``dataset``: paper-style data (uniform initial states, uniformly random controls), plus the
   trajectory split (world-model training vs held-out episodes) saved with the run; ``probe_dataset``
   (profile field ``diagnostics_episodes`` > 0): a separate dataset for the observability probe only,
   recorded with its own seed and never trained on;
2. ``wm_rgb`` / ``wm_mm`` / ``wm_rgb_mm``: the three RSSM world models, trained by the stock
   ``lerobot-train`` with the held-out episodes excluded from their loss;
3. ``hj_rgb`` / ``hj_mm`` / ``hj_rgb_mm``: the latent HJ filters, trained by ``lerobot-train`` in each
   frozen world model's imagination;
4. ``diagnostics``: observation-signal table (raw RGB / IR / RGB+IR) and encoder observability per world
   model on the probe's trajectories (every ``probe_frame_stride``-th frame; without a ``probe_dataset`` on
   the held-out split), latent-state and 16-step open-loop tables (MM vs RGB) on the held-out trajectories;
   each part a stage of its own (``diagnostics_raw``, ``diagnostics_<variant>``, ``diagnostics_rollout*``),
   gathered by ``diagnostics``;
5. ``closed_loop``: each filter (least-restrictive, around the "stay" nominal) from the standard start,
   all on the same seeds: escape / violation / intervention rates with Wilson intervals;
6. ``mps``: demonstrations of the "park on the hot plate" nominal, a diffusion policy trained on them by
   ``lerobot-train``, an MPS shield (MM world model, HJ fallback), conformal calibration and a
   closed-loop evaluation of the calibrated shield;
7. ``report``: ``report.md``, ``report.json`` and the PNGs.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from lerobot_safety.reproduce.base import (
    TINY_HJ_OVERRIDES,
    TINY_TRAIN,
    TINY_WM_OVERRIDES,
    VARIANTS,
    WorldModelStudy,
)
from lerobot_safety.reproduce.base import read_json as _json
from lerobot_safety.reproduce.stages import Stage

CONFIGS = Path(__file__).resolve().parent / "configs"
DIAGNOSTICS_SEED_OFFSET = 30_000  # seed of the diagnostics-only episodes: distinct from every other recording


@dataclass
class Profile:
    """Sizes of one run (defaults: the ``cpu`` profile). ``*_overrides`` are extra ``lerobot-train`` arguments
    (``policy.x`` keys) on top of the shipped ``configs/<name>_<wm_profile>.json`` the stages start from."""

    name: str
    image_size: int = 32
    episodes: int = 400
    heldout_fraction: float = 0.3
    wm_profile: str = "cpu"  # which configs/*_<profile>.json every stage starts from
    wm_steps: int = 600
    hj_steps: int = 1200
    closed_loop_episodes: int = 20
    episode_length: int = 200
    # Fold assignments of the cross-fitted observability probe; every held-out trajectory is scored once per
    # seed and the first seed's refits give the interval, so one seed already uses all the data.
    probe_seeds: int = 1
    # Extra episodes recorded with their own seed for the observability probe only (never trained on); 0:
    # the probe uses the held-out split. Its interval narrows like 1/sqrt(trajectories).
    diagnostics_episodes: int = 500
    # The probe keeps every k-th frame of a trajectory (neighbouring frames carry nearly the same information).
    probe_frame_stride: int = 4
    rollout_max_windows: int = 2000
    # Held-out safe starts of the prediction-horizon diagnostic (ThermalUnicycleStudy.HORIZON).
    horizon_starts: int = 200
    demo_episodes: int = 40
    nominal_steps: int = 600
    calibration_alpha: float = 0.12
    # The conformal eps is an order statistic of the calibration failures' scores: the issue asks for >= 20 of
    # them (each calibration episode is one nominal run, and not every run fails), and >= 20 evaluation episodes.
    calibration_episodes: int = 24
    heldout_calibration_episodes: int = 10
    shield_eval_episodes: int = 20
    batch_size: int = 4
    wm_overrides: dict[str, Any] = field(default_factory=dict)
    hj_overrides: dict[str, Any] = field(default_factory=dict)
    nominal_overrides: dict[str, Any] = field(default_factory=dict)


PROFILES: dict[str, Profile] = {
    "cpu": Profile(name="cpu"),
    "paper": Profile(
        name="paper", image_size=128, episodes=4000, heldout_fraction=0.2, wm_profile="paper", wm_steps=20000,
        diagnostics_episodes=0, probe_frame_stride=1, horizon_starts=400,
        hj_steps=600000, closed_loop_episodes=100, probe_seeds=10, rollout_max_windows=20000, demo_episodes=500,
        nominal_steps=100000, calibration_episodes=50, heldout_calibration_episodes=100, shield_eval_episodes=100,
        batch_size=10,
    ),
    # A few minutes on 2 cores: used by the test suite to exercise every stage.
    "tiny": Profile(
        name="tiny", image_size=16, episodes=60, heldout_fraction=0.5, wm_steps=40, hj_steps=30,
        diagnostics_episodes=30, probe_frame_stride=2, horizon_starts=20,
        closed_loop_episodes=2, episode_length=40, rollout_max_windows=200, demo_episodes=6, nominal_steps=20,
        calibration_alpha=0.5, calibration_episodes=2, heldout_calibration_episodes=2, shield_eval_episodes=2,
        batch_size=2,
        wm_overrides=TINY_WM_OVERRIDES, hj_overrides=TINY_HJ_OVERRIDES,
        nominal_overrides={"policy.down_dims": [16, 32], "policy.diffusion_step_embed_dim": 16,
                           "policy.spatial_softmax_num_keypoints": 4, "policy.num_inference_steps": 2,
                           **TINY_TRAIN},
    ),
}


class ThermalUnicycleStudy(WorldModelStudy):
    study = "thermal_unicycle"
    profiles = PROFILES
    configs = CONFIGS
    registered_by = __package__  # its __init__ registers the study
    evaluation_split = "heldout"
    diagnostics_in_stages = True  # its probes take minutes each (hundreds of trajectories)
    closed_loop_rate = "escape"
    # Prediction horizon: from held-out states at heat 0.6-0.8 (the heat the closed-loop trials reach before a
    # filter must act), the MPS nominal's behaviour (drive to the disk's centre and park) for up to 240 env steps,
    # enough to overheat from anywhere in that range: the true and the imagined env steps until heat > 0.8.
    HORIZON: ClassVar[dict[str, Any] | None] = {"actions": "demo:goal", "options": {"goal": [0.0, 0.0]},
                                                "quantity_range": (0.6, 0.8), "env_horizon": 240, "history": 3}

    def closed_loop_env(self):
        return self._env_cfg()

    def _env_cfg(self, **kw):
        from lerobot_safety.envs.thermal_unicycle import ThermalUnicycleEnv

        return ThermalUnicycleEnv(**{"image_size": self.profile.image_size,
                                     "episode_length": self.profile.episode_length, **kw})

    def heldout_episodes(self) -> list[int]:
        return _json(self.path("dataset", "splits.json"))["splits"]["heldout"]

    def nominal(self):
        from lerobot.configs import FeatureType, PolicyFeature

        from lerobot_safety.policies.unicycle_demonstrator.configuration_unicycle_demonstrator import (
            UnicycleDemonstratorConfig,
        )

        return UnicycleDemonstratorConfig(mode="stay", device=self.device,
                                          input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,))})

    # ------------------------------------------------------------------ stages
    def stage_dataset(self, tmp: Path) -> tuple[str, dict]:
        from lerobot_safety.data.recording import record_dataset, summarize_dataset
        from lerobot_safety.data.splits import save_splits, split_episodes

        p = self.profile
        root = record_dataset(episodes=p.episodes, root=tmp / "dataset", seed=self.seed, image_size=p.image_size,
                              progress=self.progress)
        splits = split_episodes(range(p.episodes), {"train": 1 - p.heldout_fraction, "heldout": p.heldout_fraction},
                                seed=self.seed)
        save_splits(splits, tmp / "splits.json", seed=self.seed, dataset="dataset")
        s = summarize_dataset(root)
        summary = (f"{s['episodes']} episodes, {s['frames']} frames, {100 * s['unsafe_frame_fraction']:.1f}% unsafe; "
                   f"{len(splits['train'])} train / {len(splits['heldout'])} held-out episodes")
        return summary, {"summary": s}

    def stage_probe_dataset(self, tmp: Path) -> tuple[str, dict]:
        """The observability probe's own episodes (its interval narrows like 1/sqrt(trajectories)): recorded with
        their own seed, so the world models' training data stays as it is; ``splits.json`` names them."""
        from lerobot_safety.data.recording import record_dataset, summarize_dataset
        from lerobot_safety.data.splits import save_splits

        p = self.profile
        seed = self.seed + DIAGNOSTICS_SEED_OFFSET
        root = record_dataset(episodes=p.diagnostics_episodes, root=tmp / "dataset", seed=seed,
                              image_size=p.image_size, progress=self.progress)
        save_splits({"probe": list(range(p.diagnostics_episodes))}, tmp / "splits.json", seed=seed, dataset="dataset")
        s = summarize_dataset(root)
        return (f"{s['episodes']} diagnostics-only episodes (seed {seed}), {s['frames']} frames, "
                f"{100 * s['unsafe_frame_fraction']:.1f}% unsafe"), {"summary": s}

    def probe_stage(self) -> str:
        return "probe_dataset" if self.profile.diagnostics_episodes > 0 else "dataset"

    def probe_data(self) -> tuple[Path, dict[str, Any]]:
        if self.probe_stage() == "dataset":
            return super().probe_data()
        from lerobot_safety.data.splits import load_splits

        return self.path("probe_dataset", "dataset"), {"episodes": load_splits(self.path("probe_dataset",
                                                                                        "splits.json"))["probe"]}

    def stage_nominal(self, tmp: Path) -> tuple[str, dict]:
        """The nominal diffusion policy: goal-directed demonstrations that park on the hot plate."""
        from lerobot_safety.data.recording import record_dataset

        p = self.profile
        demos = record_dataset(episodes=p.demo_episodes, root=tmp / "demos", seed=self.seed + 1,
                               image_size=p.image_size, policy="goal", options={"goal": (0.0, 0.0)},
                               progress=self.progress)
        metrics = self.train(tmp, self.config("diffusion_nominal"),
                              demos, p.nominal_steps, p.nominal_overrides, desc="diffusion nominal")
        shutil.rmtree(demos)
        return f"{p.demo_episodes} demonstrations, trained {p.nominal_steps} steps; last loss {metrics.get('loss')}", {}

    def stage_mps(self, tmp: Path) -> tuple[str, dict]:
        import lerobot_safety.policies  # noqa: F401  (registers our policy types)
        from lerobot_safety.evaluation import evaluate_policy
        from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
        from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy
        from lerobot_safety.shields.calibrate import calibrate_shield

        p = self.profile
        base = _json(self.config("shield_mps"))
        base.update(device=self.device, fallback="hj")
        shield = SafetyShieldConfig(**base, nominal_path=str(self.path("nominal", "model")),
                                    world_model_path=str(self.path("wm_mm", "model")),
                                    hj_path=str(self.path("hj_mm", "model")))
        SafetyShieldPolicy(shield).save_pretrained(tmp / "shield")  # self-contained: copies all three models
        # Long episodes: from the standard start, parking on the plate overheats after at most 167 steps.
        env = self._env_cfg(episode_length=max(p.episode_length, 200))
        try:
            result = calibrate_shield(tmp / "shield", env, alpha=p.calibration_alpha, episodes=p.calibration_episodes,
                                      heldout_episodes=p.heldout_calibration_episodes, out=tmp / "calibration",
                                      seed=self.seed + 10_000, batch_size=p.batch_size, device=self.device,
                                      progress=self.progress)
            calibration, summary = result.to_dict(), f"eps = {result.eps:.3f} from n = {result.n} failures"
        except ValueError as err:  # the nominal did not fail often enough to calibrate: say so in the report
            (tmp / "calibration").mkdir(exist_ok=True)
            (tmp / "calibration" / "calibration_report.md").write_text(
                f"# Conformal calibration of the MPS shield\n\n**Not calibrated**: {err}\n\n"
                f"The shield was evaluated with its uncalibrated threshold eps = {shield.eps}.\n")
            calibration, summary = {"error": str(err)}, f"not calibrated ({err})"
        label = "calibrated" if "error" not in calibration else "uncalibrated"
        evaluation = evaluate_policy(tmp / "shield", env, p.shield_eval_episodes, batch_size=p.batch_size,
                                     seed=self.seed + 20_000, out=tmp / "evaluation", device=self.device,
                                     name=f"MPS shield ({label})", progress=self.progress)
        (tmp / "mps.json").write_text(json.dumps({"calibration": calibration, "evaluation": evaluation},
                                                 indent=2, default=str))
        return summary, {}

    # ------------------------------------------------------------------ run
    def stages(self) -> list[Stage]:
        """The study as a graph: trainings (subprocesses) and, with more than one job, evaluations (worker
        processes) overlap."""
        wms = tuple(f"wm_{v}" for v in VARIANTS)
        hjs = tuple(f"hj_{v}" for v in VARIANTS)
        wm_hj = self.world_model_stages()
        graph = [Stage("dataset", self.stage_dataset, self._params())]
        if self.probe_stage() == "probe_dataset":
            graph.append(Stage("probe_dataset", self.stage_probe_dataset, self._params()))
        graph += [*wm_hj[:3], Stage("nominal", self.stage_nominal, self._params(), local=False), *wm_hj[3:]]
        graph += [*self.diagnostics_stages(),
                  Stage("closed_loop", self.stage_closed_loop, self._params(), (*wms, *hjs)),
                  Stage("mps", self.stage_mps, self._params(), ("nominal", "wm_mm", "hj_mm"))]
        return graph
