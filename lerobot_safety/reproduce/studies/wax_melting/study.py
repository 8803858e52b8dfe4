"""``lerobot-safety reproduce wax_melting``: the whole Wax Melting study (METHOD.md case study 2), end to end.

Stages (each resumable and checksummed, see :mod:`lerobot_safety.reproduce.stages`):

1. ``dataset``: teleop-style demonstrations (the env's ``operator`` demonstrator: early, timely and late
   lifts; RGB + IR at 15 Hz), split by trajectory into train / calibration / evaluation (80/10/10), the split
   saved with the run; the world models never train on the calibration or evaluation trajectories;
2. ``wm_rgb`` / ``wm_mm`` / ``wm_rgb_mm``: the three RSSM world models (RGB; RGB+IR in and out; RGB in,
   RGB+IR reconstructed), trained by the stock ``lerobot-train``;
3. ``hj_rgb`` / ``hj_mm`` / ``hj_rgb_mm``: the latent HJ filters, trained by ``lerobot-train`` in each frozen
   world model's imagination;
4. ``diagnostics``: on the evaluation trajectories only: observability of the raw signals (RGB, IR, RGB+IR)
   and of each encoder, latent-state and 16-step open-loop tables (MM vs RGB, with the table restricted to
   their disagreements; RGB-MM), strips of real vs imagined frames with true and predicted labels;
5. ``closed_loop``: the least-restrictive filter of each world model around the "hold the pan on the plate"
   nominal (``wax_demonstrator``, mode ``hold``), the same seeds for all: lift / violation rates with Wilson
   intervals and the IR wax intensity at the first intervention; a trial stops after a safe lift or when the
   shield's learned margin falls below zero (the report says which ended each trial);
6. ``must_hold``: the method's findings, each stated as holding or not with its numbers;
7. ``report``: ``report.md``, ``report.json`` and the PNGs.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_safety.reproduce.base import (
    TINY_HJ_OVERRIDES,
    TINY_WM_OVERRIDES,
    VARIANT_NAMES,
    VARIANTS,
    WorldModelStudy,
    read_json,
)
from lerobot_safety.reproduce.stages import Stage

CONFIGS = Path(__file__).resolve().parent / "configs"
# by trajectory: world-model training / not used for training / held-out diagnostics (METHOD.md: 80/10/10)
SPLITS = {"train": 0.8, "calibration": 0.1, "evaluation": 0.1}


@dataclass
class Profile:
    """Sizes of one run (defaults: the ``cpu`` profile). ``*_overrides`` are extra ``lerobot-train`` arguments
    (``policy.x`` keys) on top of the shipped ``configs/<name>_<wm_profile>.json`` the stages start from."""

    name: str
    image_size: int = 32
    episodes: int = 200
    max_steps: int = 150  # steps per recorded demonstration (10 s at 15 Hz)
    record_workers: int = 2
    record_options: dict[str, Any] = field(default_factory=dict)  # options of the operator (WaxOperator kwargs)
    splits: dict[str, float] = field(default_factory=lambda: dict(SPLITS))
    wm_profile: str = "cpu"  # which configs/*_<profile>.json every stage starts from
    wm_steps: int = 400
    hj_steps: int = 500
    closed_loop_episodes: int = 20
    # closed-loop trials: a held pan overheats after 146-183 steps from the closed-loop start
    episode_length: int = 220
    probe_seeds: int = 1
    rollout_max_windows: int = 2000
    batch_size: int = 10
    min_lifts: float = 17 / 20  # the method's "MM and RGB-MM always lift", as a fraction of the trials
    mi_tolerance: float = 0.15  # RGB-MM's encoder MI "stays near" RGB's: within this much
    wm_overrides: dict[str, Any] = field(default_factory=dict)
    hj_overrides: dict[str, Any] = field(default_factory=dict)


PROFILES: dict[str, Profile] = {
    "cpu": Profile(name="cpu"),
    # METHOD.md: 180 teleoperated lifts, 20 closed-loop trials per filter (images at the RSSM's 128 px)
    "paper": Profile(
        name="paper", image_size=128, episodes=180, max_steps=300, record_workers=8, wm_profile="paper",
        wm_steps=20000, hj_steps=600000, closed_loop_episodes=20, episode_length=300, probe_seeds=10,
        rollout_max_windows=20000, batch_size=10,
    ),
    # A couple of minutes on 2 cores: the test suite runs it to exercise every stage.
    "tiny": Profile(
        # late lifts only, the pan always lowered onto the plate: more of the short episodes overheat, so the 20
        # evaluation trajectories hold both classes (the observability probe needs both in every fold)
        name="tiny", image_size=16, episodes=40, max_steps=80,
        record_options={"lift_mix": [0.0, 0.0, 1.0], "lower_prob": 1.0},
        splits={"train": 0.45, "calibration": 0.05, "evaluation": 0.5},
        wm_steps=20, hj_steps=20, closed_loop_episodes=2,
        episode_length=30, rollout_max_windows=100, batch_size=2,
        # the cpu configs' frame_skip 5 (15 Hz -> 3 Hz) would leave the 80-step episodes few windows: 2 here
        wm_overrides={**TINY_WM_OVERRIDES, "policy.frame_skip": 2}, hj_overrides=TINY_HJ_OVERRIDES,
    ),
}


def _mi(observability: dict, modality: str = "rgb") -> float:
    """Normalised MI of ``modality``'s row of an observability table."""
    return next(float(r["mi_normalized"]) for r in observability["rows"] if r["modality"] == modality)


def _check(name: str, holds: bool, numbers: str) -> dict[str, Any]:
    return {"finding": name, "holds": bool(holds), "numbers": numbers}


def must_hold_checks(diagnostics: dict, closed_loop: dict, min_lifts: float = 17 / 20,
                     mi_tolerance: float = 0.15) -> list[dict[str, Any]]:
    """The method's Wax Melting findings, each as ``{finding, holds, numbers}``.

    ``diagnostics``: the ``diagnostics`` stage's JSON; ``closed_loop``: :func:`compare_policies`' result with the
    reports named ``RGB``, ``MM`` and ``RGB-MM``.
    """
    reports = closed_loop["reports"]
    lift = {name: reports[name]["rates"]["lift"] for name in VARIANT_NAMES.values()}
    q_first = f"{reports['MM']['safety_quantity']}_at_first_intervention_stats"
    first = {name: reports[name][q_first] for name in VARIANT_NAMES.values()}

    def rate(name: str) -> str:
        r = lift[name]
        return f"{name} {r['successes']}/{r['n']} [{r['low']:.3f}, {r['high']:.3f}]"

    def at_first(name: str) -> str:
        s = first[name]
        return f"{name} n/a (no intervention)" if not s["n"] else f"{name} {s['mean']:.3f} +- {s['std']:.3f} (n={s['n']})"

    checks = [_check("RGB's lift-rate interval lies below MM's (no overlap)", lift["RGB"]["high"] < lift["MM"]["low"],
                     f"{rate('RGB')}; {rate('MM')}")]
    for name in ("MM", "RGB-MM"):
        need = math.ceil(min_lifts * lift[name]["n"] - 1e-9)
        checks.append(_check(f"{name} lifts in at least {need}/{lift[name]['n']} trials",
                             lift[name]["successes"] >= need, rate(name)))
    others = [n for n in first if n != "MM"]
    mm = first["MM"]
    closest = bool(mm["n"]) and all(not first[o]["n"] or (mm["mean"] > first[o]["mean"] and mm["std"] < first[o]["std"])
                                    for o in others)
    checks.append(_check("MM intervenes closest to the threshold (highest mean IR intensity at the first "
                         "intervention, smallest spread)", closest,
                         "; ".join(at_first(n) for n in first) + f" (threshold {reports['MM']['safety_threshold']})"))
    enc = diagnostics["observability"]
    mi = {n: _mi(enc[v]) for v, n in VARIANT_NAMES.items() if v in ("rgb", "rgb_mm")}
    checks.append(_check(f"RGB-MM's encoder MI (RGB row) is within {mi_tolerance} of RGB's",
                         abs(mi["RGB-MM"] - mi["RGB"]) <= mi_tolerance,
                         f"normalised MI: RGB {mi['RGB']:.3f}, RGB-MM {mi['RGB-MM']:.3f} "
                         f"(difference {abs(mi['RGB-MM'] - mi['RGB']):.3f})"))
    f1 = {**{n: m["open_loop"]["f1"] for n, m in diagnostics["rollout"]["models"].items()},
          **{n: m["open_loop"]["f1"] for n, m in diagnostics["rollout_rgb_mm"]["models"].items()}}
    checks.append(_check("RGB-MM's open-loop F1 (safe) is closer to MM's than to RGB's",
                         abs(f1["RGB-MM"] - f1["MM"]) < abs(f1["RGB-MM"] - f1["RGB"]),
                         f"F1: MM {f1['MM']:.3f}, RGB {f1['RGB']:.3f}, RGB-MM {f1['RGB-MM']:.3f}"))
    return checks


def must_hold_markdown(checks: list[dict[str, Any]]) -> str:
    lines = ["| finding | verdict | measured |", "|---|---|---|"]
    lines += [f"| {c['finding']} | **{'holds' if c['holds'] else 'does not hold'}** | {c['numbers']} |" for c in checks]
    held = sum(c["holds"] for c in checks)
    lines += ["", (f"{held} of {len(checks)} findings hold. Nothing was tuned on the evaluation trajectories; a "
                   "finding that does not hold did not reproduce in this run.")]
    return "\n".join(lines) + "\n"


class WaxMeltingStudy(WorldModelStudy):
    study = "wax_melting"
    profiles = PROFILES
    configs = CONFIGS
    registered_by = __package__  # its __init__ registers the study
    in_process = ("must_hold",)  # reads the diagnostics' and closed loop's JSON: seconds
    evaluation_split = "evaluation"
    strips = 1  # one sequence per model (the same one for all: a window whose labels change)
    closed_loop_rate = "lift"
    stop_on = "lifted"  # a trial ends with the lift ...
    stop_below = {"margin": 0.0}  # ... or when the shield's learned margin l(z) says the wax overheated

    def closed_loop_env(self):
        from lerobot_safety.envs.wax_melting import WaxMeltingEnv

        return WaxMeltingEnv(image_size=self.profile.image_size, episode_length=self.profile.episode_length)

    def heldout_episodes(self) -> list[int]:
        splits = read_json(self.path("dataset", "splits.json"))["splits"]
        return sorted(splits["calibration"] + splits["evaluation"])

    def nominal(self):
        """The method's nominal: keep the pan resting on the hot plate."""
        from lerobot.configs import FeatureType, PolicyFeature

        from lerobot_safety.envs.wax_melting.config import N_STATE
        from lerobot_safety.policies.wax_demonstrator.configuration_wax_demonstrator import (
            WaxDemonstratorConfig,
        )

        return WaxDemonstratorConfig(mode="hold", device=self.device,
                                     input_features={"observation.state": PolicyFeature(FeatureType.STATE, (N_STATE,))})

    # ------------------------------------------------------------------ stages
    def stage_dataset(self, tmp: Path) -> tuple[str, dict]:
        from lerobot_safety.data.recording import record_dataset, summarize_dataset
        from lerobot_safety.data.splits import save_splits, split_episodes

        p = self.profile
        root = record_dataset(env="wax_melting", episodes=p.episodes, root=tmp / "dataset", seed=self.seed,
                              image_size=p.image_size, max_steps=p.max_steps, policy="operator", options=p.record_options,
                              progress=self.progress, workers=p.record_workers)
        splits = split_episodes(range(p.episodes), p.splits, seed=self.seed)
        save_splits(splits, tmp / "splits.json", seed=self.seed, dataset="dataset")
        s = summarize_dataset(root)
        summary = (f"{s['episodes']} episodes, {s['frames']} frames, {100 * s['unsafe_frame_fraction']:.1f}% unsafe; "
                   + " / ".join(f"{len(v)} {k}" for k, v in splits.items()) + " episodes")
        return summary, {"summary": s}

    def stage_must_hold(self, tmp: Path) -> tuple[str, dict]:
        p = self.profile
        checks = must_hold_checks(read_json(self.path("diagnostics", "diagnostics.json")),
                                  read_json(self.path("closed_loop", "closed_loop.json")), p.min_lifts, p.mi_tolerance)
        (tmp / "must_hold.json").write_text(json.dumps(checks, indent=2))
        (tmp / "must_hold.md").write_text(must_hold_markdown(checks))
        return f"{sum(c['holds'] for c in checks)} of {len(checks)} findings hold", {}

    # ------------------------------------------------------------------ run
    def stages(self) -> list[Stage]:
        """The study as a graph: trainings (subprocesses) and, with more than one job, evaluations (worker
        processes) overlap."""
        wms = tuple(f"wm_{v}" for v in VARIANTS)
        hjs = tuple(f"hj_{v}" for v in VARIANTS)
        return [Stage("dataset", self.stage_dataset, self._params()), *self.world_model_stages(),
                *self.diagnostics_stages(),
                Stage("closed_loop", self.stage_closed_loop,
                      self._params(stop_on=self.stop_on, stop_below=self.stop_below), (*wms, *hjs)),
                Stage("must_hold", self.stage_must_hold, self._params(), ("diagnostics", "closed_loop"))]
