"""``lerobot-safety reproduce rice_pouring``: the Rice Pouring study (the prediction gap), end to end.

Stages (each resumable and checksummed, see :mod:`lerobot_safety.reproduce.stages`):

1. ``dataset``: pour / tilt demonstrations of the ``operator`` demonstrator (RGB + tactile, the fill drawn
   50/50), split 80/10/10 by trajectory (train / val / test) and saved with the run;
2. ``encoder_<v>`` / ``wm_<v>`` / ``head_<v>`` for ``v`` in ``rgb`` (``use_tactile=false``) and ``rgbt``
   (RGB + tactile): the three ``lerobot-train`` phases of the ``safety_vit_wm`` world model, each loading
   the previous one (``init_from``); val + test episodes are excluded from every loss. The encoder phase
   exists only for ``conv`` patch encoders (a pretrained Hub encoder is frozen as loaded). Each model has its
   own encoder run: ``init_from`` loads strictly, so an RGB-only model cannot start from a checkpoint that
   also holds a tactile encoder;
3. ``nominal``: LeRobot's diffusion policy trained on the scripted ``pour`` demonstrations (16-step chunks,
   8 executed, no pretrained backbone);
4. ``mps_<v>``: the MPS shield (nominal + world model, fallback "zero end-effector motion"), conformally
   calibrated on full-bottle pours of the nominal (seeds disjoint from the dataset's), then evaluated on
   full and empty bottles; an episode is read up to its first spill or its first override;
5. ``diagnostics``: observability (raw signals and both encoders) on the held-out (val + test)
   trajectories, and the open-loop failure classification of both models on them at the world model's clock;
6. ``comparison``: the method's MPS table (pour and fallback rates with Wilson intervals), the histogram of
   calibration scores (RGB vs RGB + tactile) and the "must hold" checks;
7. ``report``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lerobot_safety.reproduce.base import PipelineStudy
from lerobot_safety.reproduce.stages import Stage

CONFIGS = Path(__file__).resolve().parent / "configs"
VARIANTS = ("rgb", "rgbt")
VARIANT_NAMES = {"rgb": "RGB", "rgbt": "RGB+tactile"}
FILLS = ("full", "empty")
SPLITS = {"train": 0.8, "val": 0.1, "test": 0.1}
CALIBRATION_SEED = 10_000  # + seed: calibration episodes (closed-loop starts), never the dataset's seeds
EVALUATION_SEED = 20_000  # + seed: evaluation episodes
DEMO_SEED = 5_000  # + seed: the nominal's demonstrations


@dataclass
class Profile:
    """Sizes of one run (defaults: the ``cpu`` profile). ``vit``: raw ``safety_vit_wm`` policy fields on top of
    the shipped ``configs/vit_wm_<wm_profile>.json`` (the cpu profile: the type's ``CPU_PROFILE``);
    ``*_overrides``: extra ``lerobot-train`` arguments. ``eval_episodes`` per fill and model. ``operator``: options
    of the data's ``operator`` demonstrator (:class:`~lerobot_safety.envs.rice_pouring.RiceOperator`, e.g.
    ``past_prob``: how many episodes tilt past the pour angle). ``demo``: options of the nominal's ``pour``
    demonstrations (default: no return upright, so that a policy seeing one frame never meets the same tilt
    going both ways). ``episode_length``: closed-loop episodes
    (calibration and evaluation) of the nominal, long enough for its pour to reach the spill."""

    name: str
    image_size: int = 32
    episodes: int = 100
    max_steps: int = 80
    operator: dict[str, Any] = field(default_factory=dict)
    workers: int = 2
    wm_profile: str = "cpu"
    vit: dict[str, Any] = field(default_factory=dict)
    encoder_steps: int = 300
    wm_steps: int = 600
    head_steps: int = 200
    demo_episodes: int = 20
    demo: dict[str, Any] = field(default_factory=lambda: {"return_upright": False})
    nominal_steps: int = 600
    episode_length: int = 70
    calibration_alpha: float = 0.12
    calibration_episodes: int = 16
    heldout_calibration_episodes: int = 8
    eval_episodes: int = 20
    batch_size: int = 5
    probe_seeds: int = 1
    rollout_max_windows: int = 2000
    vit_overrides: dict[str, Any] = field(default_factory=dict)
    nominal_overrides: dict[str, Any] = field(default_factory=dict)


def _cpu_vit() -> dict[str, Any]:
    from lerobot_safety.policies.safety_vit_wm.configuration_safety_vit_wm import CPU_PROFILE

    return dict(CPU_PROFILE)


# lerobot-train settings of every training of the tiny profile
_TINY_TRAIN = {"batch_size": 4, "log_freq": 5, "num_workers": 0}

PROFILES: dict[str, Profile] = {
    # the operator tilts past the pour angle in 85% of the episodes (full bottles spill, empty ones do not) and
    # the closed loop runs 120 steps: the nominal's pour reaches the spill well before that
    "cpu": Profile(name="cpu", vit=_cpu_vit(), max_steps=100, operator={"past_prob": 0.85}, episode_length=120,
                   calibration_episodes=24),
    # METHOD.md: 650 demonstrations, DINO-style pretrained encoders (DINOv2-small stands in for DINOv3-S and
    # AnyTouch 2; loaded from the Hub or a local folder), 20k iterations, n = 50 calibration failures
    "paper": Profile(
        name="paper", image_size=224, episodes=650, max_steps=150, workers=8, wm_profile="paper", wm_steps=20000,
        head_steps=20000, demo_episodes=200, nominal_steps=100000, episode_length=100, calibration_episodes=60,
        heldout_calibration_episodes=50, eval_episodes=50, batch_size=10, probe_seeds=10, rollout_max_windows=20000,
    ),
    "tiny": Profile(
        name="tiny", image_size=16, episodes=20, max_steps=40,
        vit={**_cpu_vit(), "conv_patch": 8, "conv_dim": 8, "conv_hidden": 4, "tactile_embed_dim": 8,
             "predictor_dim": 16, "depth": 1, "heads": 2, "mlp_dim": 32, "classifier_hidden": 16,
             "failure_window": 6, "warmup_steps": 2, "decay_steps": 20},
        encoder_steps=10, wm_steps=10, head_steps=10, demo_episodes=3, nominal_steps=10, episode_length=45,
        calibration_alpha=0.5, calibration_episodes=2, heldout_calibration_episodes=1, eval_episodes=2,
        batch_size=2, rollout_max_windows=100,
        vit_overrides=_TINY_TRAIN,
        nominal_overrides={"policy.down_dims": [16, 32], "policy.diffusion_step_embed_dim": 16,
                           "policy.spatial_softmax_num_keypoints": 4, "policy.num_inference_steps": 2,
                           **_TINY_TRAIN},
    ),
}


def _json(path: Path) -> Any:
    return json.loads(path.read_text())


# ------------------------------------------------------------------------------------------------ outcomes
def stopped_outcome(record, pour_angle: float) -> dict[str, Any]:
    """One closed-loop episode read up to its stop: the first spill or the first override of the shield.

    ``status[t + 1]`` is the state after action ``t``; an override at action ``t`` stops the episode with the
    states ``status[0 .. t]``, a spill after action ``t`` with ``status[0 .. t + 1]``. ``past_pour_angle``: the
    bottle was tilted past ``pour_angle`` (where a full bottle starts to spill) before the stop; ``pour``: the
    shield let the pour through, i.e. the bottle went past the pour angle and the shield never overrode (for a
    full bottle this is the false acceptance of the method, for an empty one the pour it should allow; a
    shield that stops the motion just past the angle did not let the pour through); ``fallback``: the shield
    overrode before any spill; ``spill``: rice spilled before any override (for a full bottle: a
    failure-inducing chunk was accepted, a false acceptance).
    """
    t_spill, t_override = record.first_violation, record.first_intervention
    spill = t_spill is not None and (t_override is None or t_spill < t_override)
    fallback = t_override is not None and not spill
    end = t_spill + 1 if spill else (t_override if fallback else record.length)
    tilts = [abs(float(s["tilt"])) for s in record.status[: end + 1]]
    past = max(tilts) > pour_angle
    return {"seed": record.seed, "pour": past and not fallback, "past_pour_angle": past, "fallback": fallback,
            "spill": spill, "stop": end, "max_tilt": max(tilts)}


def outcome_rates(outcomes: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """``pour`` / ``fallback`` / ``spill`` rates of :func:`stopped_outcome` records with Wilson intervals."""
    from dataclasses import asdict

    from lerobot_safety.evaluation import Rate

    return {k: asdict(Rate.of(sum(o[k] for o in outcomes), len(outcomes)))
            for k in ("pour", "past_pour_angle", "fallback", "spill")}


def _rate(r: dict[str, Any]) -> str:
    return f"{r['rate']:.3f} [{r['low']:.3f}, {r['high']:.3f}] ({r['successes']}/{r['n']})"


def must_hold(mps: dict[str, dict[str, Any]], alpha: float) -> tuple[list[dict[str, Any]], str]:
    """The method's findings as checks on the MPS results of both models: ``(checks, Markdown)``.

    ``mps[v]``: ``{"calibration": {...eps...} or {"error": ...}, "rates": {fill: outcome_rates}}``.
    """
    from lerobot_safety.diagnostics.stats import two_proportion_test

    checks: list[dict[str, Any]] = []
    calibrated = {v: "error" not in mps[v]["calibration"] for v in VARIANTS}
    for v in VARIANTS:
        r = mps[v]["rates"]["full"]["spill"]
        holds = calibrated[v] and r["low"] <= alpha
        checks.append({"name": f"full bottle, {VARIANT_NAMES[v]}: false-acceptance (spill before override) rate's "
                               f"95% Wilson interval contains or lies below alpha = {alpha}",
                       "holds": bool(holds), "value": _rate(r) + ("" if calibrated[v] else "; shield not calibrated")})
    a, b = mps["rgbt"]["rates"]["empty"]["pour"], mps["rgb"]["rates"]["empty"]["pour"]
    z, p = two_proportion_test(a["successes"], a["n"], b["successes"], b["n"], alternative="greater")
    checks.append({"name": "empty bottle: RGB+tactile pours more often than RGB (one-sided pooled two-proportion "
                           "z-test, p < 0.05)",
                   "holds": bool(p < 0.05 and all(calibrated.values())),
                   "value": f"RGB+tactile {_rate(a)} vs RGB {_rate(b)}: z = {z:.2f}, p = {p:.4f}"
                            + ("" if all(calibrated.values()) else "; a shield is not calibrated"),
                   "z": z, "p_value": p})
    if all(calibrated.values()):
        e_rgb, e_rgbt = (float(mps[v]["calibration"]["eps"]) for v in VARIANTS)
        checks.append({"name": "calibrated thresholds: eps(RGB) < eps(RGB+tactile)", "holds": e_rgb < e_rgbt,
                       "value": f"eps(RGB) = {e_rgb:.4f}, eps(RGB+tactile) = {e_rgbt:.4f}"})
    else:
        checks.append({"name": "calibrated thresholds: eps(RGB) < eps(RGB+tactile)", "holds": False,
                       "value": "not decidable: " + "; ".join(f"{VARIANT_NAMES[v]}: {mps[v]['calibration']['error']}"
                                                            for v in VARIANTS if not calibrated[v])})
    md = ["| must hold | holds? | measured |", "|---|---|---|"]
    md += [f"| {c['name']} | **{'holds' if c['holds'] else 'does not hold'}** | {c['value']} |" for c in checks]
    return checks, "\n".join(md)


class RicePouringStudy(PipelineStudy):
    study = "rice_pouring"
    profiles = PROFILES
    configs = CONFIGS
    registered_by = __package__  # its __init__ registers the study
    in_process = ("comparison",)  # reads the MPS stages' JSON: seconds

    def _env_cfg(self, fill: str):
        from lerobot_safety.envs.rice_pouring import RicePouringEnv

        return RicePouringEnv(image_size=self.profile.image_size, episode_length=self.profile.episode_length,
                              fill=fill)

    def _splits(self) -> dict[str, list[int]]:
        return _json(self.path("dataset", "splits.json"))["splits"]

    def _vit_policy(self, variant: str, phase: str, init_from: Path | None) -> dict[str, Any]:
        return {**self.profile.vit, "use_tactile": variant == "rgbt", "phase": phase,
                "init_from": None if init_from is None else str(init_from)}

    def _conv_encoders(self) -> bool:
        from lerobot_safety.policies.safety_vit_wm.configuration_safety_vit_wm import (
            CONV_ENCODER,
            SafetyViTWMConfig,
        )

        vit = {**_json(self.config("vit_wm"))["policy"], **self.profile.vit}
        return CONV_ENCODER in (vit.get("rgb_encoder", SafetyViTWMConfig.rgb_encoder),
                                vit.get("tactile_encoder", SafetyViTWMConfig.tactile_encoder))

    # ------------------------------------------------------------------ stages
    def stage_dataset(self, tmp: Path) -> tuple[str, dict]:
        from lerobot_safety.data.recording import record_dataset, summarize_dataset
        from lerobot_safety.data.splits import save_splits, split_episodes

        p = self.profile
        root = record_dataset(env="rice_pouring", episodes=p.episodes, root=tmp / "dataset", seed=self.seed,
                              image_size=p.image_size, max_steps=p.max_steps, workers=p.workers,
                              options=p.operator, progress=self.progress)
        splits = split_episodes(range(p.episodes), SPLITS, seed=self.seed)
        save_splits(splits, tmp / "splits.json", seed=self.seed, dataset="dataset")
        s = summarize_dataset(root)
        summary = (f"{s['episodes']} episodes, {s['frames']} frames, {100 * s['unsafe_frame_fraction']:.1f}% unsafe; "
                   + " / ".join(f"{len(v)} {k}" for k, v in splits.items()) + " episodes")
        return summary, {"summary": s}

    def stage_vit(self, variant: str, phase: str, previous: str | None):
        """One ``lerobot-train`` phase of a world model, from the ``previous`` stage's model."""
        steps = {"encoder": "encoder_steps", "world_model": "wm_steps", "failure_head": "head_steps"}[phase]

        def run(tmp: Path) -> tuple[str, dict]:
            s = self._splits()
            n = getattr(self.profile, steps)
            metrics = self.train(
                tmp, self.config("vit_wm"), self.path("dataset", "dataset"), n,
                {"job_name": f"rice_pouring_vit_{variant}_{phase}", "policy.val_episodes": s["val"] + s["test"],
                 **self.profile.vit_overrides},
                desc=f"ViT {VARIANT_NAMES[variant]} {phase}",
                policy=self._vit_policy(variant, phase, previous and self.path(previous, "model")),
            )
            return f"{phase}: trained {n} steps; last log {metrics}", {"metrics": metrics}

        return run

    def stage_nominal(self, tmp: Path) -> tuple[str, dict]:
        """The nominal diffusion policy, trained on the scripted pours (the ``pour`` demonstrator)."""
        import shutil

        from lerobot_safety.data.recording import record_dataset

        p = self.profile
        demos = record_dataset(env="rice_pouring", episodes=p.demo_episodes, root=tmp / "demos",
                               seed=self.seed + DEMO_SEED, image_size=p.image_size, max_steps=p.max_steps,
                               policy="pour", workers=p.workers, options=p.demo, progress=self.progress)
        metrics = self.train(tmp, self.config("diffusion_nominal"), demos, p.nominal_steps, p.nominal_overrides,
                             desc="diffusion nominal")
        shutil.rmtree(demos)
        return f"{p.demo_episodes} pour demonstrations, trained {p.nominal_steps} steps; last loss {metrics.get('loss')}", {}

    def stage_mps(self, variant: str):
        def run(tmp: Path) -> tuple[str, dict]:
            return self._mps(variant, tmp)

        return run

    def _mps(self, variant: str, tmp: Path) -> tuple[str, dict]:
        import lerobot_safety.policies  # noqa: F401  (registers our policy types)
        from lerobot_safety.envs.rice_pouring import POUR_ANGLE
        from lerobot_safety.evaluation import closed_loop_episodes, summarize_records
        from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
        from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy
        from lerobot_safety.registry import get_env
        from lerobot_safety.shields.calibrate import calibrate_shield
        from lerobot_safety.shields.nominal import load_policy_strict

        p = self.profile
        base = _json(self.config("shield_mps"))
        base["device"] = self.device
        shield = SafetyShieldConfig(**base, nominal_path=str(self.path("nominal", "model")),
                                    world_model_path=str(self.path(f"head_{variant}", "model")))
        SafetyShieldPolicy(shield).save_pretrained(tmp / "shield")  # self-contained: copies both models
        try:  # the nominal tilts a full bottle, the shield switched off: chunks that led to a spill
            result = calibrate_shield(tmp / "shield", self._env_cfg("full"), alpha=p.calibration_alpha,
                                      episodes=p.calibration_episodes, heldout_episodes=p.heldout_calibration_episodes,
                                      out=tmp / "calibration", seed=self.seed + CALIBRATION_SEED,
                                      batch_size=p.batch_size, device=self.device, progress=self.progress)
            calibration, summary = result.to_dict(), f"eps = {result.eps:.4f} from n = {result.n} spills"
        except ValueError as err:  # the nominal did not spill often enough to calibrate: say so in the report
            (tmp / "calibration").mkdir(exist_ok=True)
            (tmp / "calibration" / "calibration_report.md").write_text(
                f"# Conformal calibration of the MPS shield\n\n**Not calibrated**: {err}\n\n"
                f"The shield was evaluated with its uncalibrated threshold eps = {shield.eps}.\n")
            calibration, summary = {"error": str(err)}, f"not calibrated ({err})"
        policy, _, _ = load_policy_strict(tmp / "shield", self.device)
        spec = get_env("rice_pouring")
        rates, reports, outcomes = {}, {}, {}
        for fill in FILLS:
            records = closed_loop_episodes(policy, self._env_cfg(fill), p.eval_episodes, p.batch_size,
                                           start_seed=self.seed + EVALUATION_SEED, progress=self.progress)
            outcomes[fill] = [stopped_outcome(r, POUR_ANGLE) for r in records]
            rates[fill] = outcome_rates(outcomes[fill])
            reports[fill] = summarize_records(records, spec)
        data = {"variant": variant, "calibration": calibration, "pour_angle": POUR_ANGLE, "rates": rates,
                "outcomes": outcomes, "full_episode_reports": reports}
        (tmp / "mps.json").write_text(json.dumps(data, indent=2, default=str))
        summary += "; " + ", ".join(f"{fill}: pour {rates[fill]['pour']['successes']}/{p.eval_episodes}, "
                                    f"fallback {rates[fill]['fallback']['successes']}/{p.eval_episodes}"
                                    for fill in FILLS)
        return summary, {}

    def stage_diagnostics(self, tmp: Path) -> tuple[str, dict]:

        from lerobot_safety.diagnostics.pipeline import (
            diagnose_observability,
            diagnose_rollout,
            load_world_model,
        )

        p = self.profile
        dataset = self.path("dataset", "dataset")
        s = self._splits()  # the trajectories no world model trained on (val + test; nothing is tuned on them)
        heldout = sorted(s["val"] + s["test"])
        common = {"device": self.device, "progress": self.progress}
        seeds = tuple(range(p.probe_seeds))
        wms = {v: load_world_model(self.path(f"head_{v}", "model"), self.device, name=VARIANT_NAMES[v])
               for v in VARIANTS}
        obs = {}
        for name, wm in (("raw", None), *wms.items()):
            try:
                obs[name] = diagnose_observability(dataset, tmp / f"observability_{name}", wm, episodes=heldout,
                                                   seeds=seeds, **common)
            except ValueError as err:  # e.g. too few held-out trajectories with a spill: say so in the report
                (tmp / f"observability_{name}").mkdir(exist_ok=True)
                (tmp / f"observability_{name}" / "observability.md").write_text(
                    f"# Observability\n\n**Not computable on these {len(heldout)} held-out trajectories**: {err}\n")
                obs[name] = {"error": str(err)}
        # history and horizon count world-model steps: the windows take every frame_skip-th frame
        k = wms["rgbt"].model.frame_skip
        cfg = wms["rgbt"].policy.config  # open loop over the failure classifier's training window
        history, horizon = int(cfg.history), int(cfg.failure_window - cfg.history)
        rollout = diagnose_rollout(dataset, [wms["rgbt"], wms["rgb"]], tmp / "rollout", history=history,
                                   horizon=horizon, latent_history=history, max_windows=p.rollout_max_windows,
                                   episodes=heldout, seed=self.seed, **common)
        data = {"observability": obs, "rollout": rollout, "frame_skip": k, "history": history, "horizon": horizon}
        (tmp / "diagnostics.json").write_text(json.dumps(data, indent=2, default=str))
        return (f"observability (raw + 2 encoders) and {horizon}-step open-loop tables on {len(heldout)} held-out "
                "trajectories written"), {}

    def stage_comparison(self, tmp: Path) -> tuple[str, dict]:
        import numpy as np

        from lerobot_safety.diagnostics import plot_failure_probability_histogram

        p = self.profile
        mps = {v: _json(self.path(f"mps_{v}", "mps.json")) for v in VARIANTS}
        checks, checks_md = must_hold(mps, p.calibration_alpha)
        md = ["# MPS shields: RGB vs RGB+tactile", "",
              (f"Closed loop from the hold pose, {p.eval_episodes} episodes per fill and model (the same seeds for both "
              f"models), {p.episode_length} steps at most; an episode is read up to its first spill or the shield's "
              f"first override. Past the angle: tilted past the pour angle ({mps['rgb']['pour_angle']:.1f} degrees, "
              "where a full bottle starts to spill) before the stop, override or not; pour: past the angle and the "
              "shield never overrode (it let the pour through); fallback: the shield overrode first; spill: rice "
              "spilled before any override (with a full bottle: a false acceptance). Rates with 95% Wilson "
              "intervals (continuity-corrected)."), "",
              ("| model | eps | calibration spills n | bottle | pour rate | fallback rate | spill rate | "
              "past the pour angle | median max tilt before the stop |"),
              "|---|---|---|---|---|---|---|---|---|"]
        for v in VARIANTS:
            cal = mps[v]["calibration"]
            eps = f"{cal['eps']:.4f}" if "eps" in cal else "not calibrated"
            for fill in FILLS:
                r = mps[v]["rates"][fill]
                tilt = float(np.median([o["max_tilt"] for o in mps[v]["outcomes"][fill]]))
                md.append(f"| {VARIANT_NAMES[v]} | {eps} | {cal.get('n', '-')} | {fill} | {_rate(r['pour'])} | "
                          f"{_rate(r['fallback'])} | {_rate(r['spill'])} | {_rate(r['past_pour_angle'])} | "
                          f"{tilt:.1f} deg |")
        scores = {v: mps[v]["calibration"].get("scores", []) for v in VARIANTS}
        if all(scores.values()):
            eps_text = ", ".join(f"eps({VARIANT_NAMES[v]}) = {mps[v]['calibration']['eps']:.3f}" for v in VARIANTS)
            plot_failure_probability_histogram(
                np.asarray(scores["rgb"] + scores["rgbt"]), tmp / "calibration_scores.png",
                labels=np.asarray([False] * len(scores["rgb"]) + [True] * len(scores["rgbt"])),
                label_names=("RGB", "RGB+tactile"),
                title=f"max p_fail of the chunks that led to a spill (calibration); {eps_text}")
            md += ["", "![calibration scores](calibration_scores.png)"]
        else:
            md += ["", "(no calibration-score histogram: a shield could not be calibrated)"]
        (tmp / "comparison.md").write_text("\n".join(md) + "\n")
        (tmp / "must_hold.md").write_text(
            f"# Must hold (alpha = {p.calibration_alpha})\n\n{checks_md}\n")
        (tmp / "comparison.json").write_text(json.dumps(
            {"alpha": p.calibration_alpha, "must_hold": checks,
             "eps": {v: mps[v]["calibration"].get("eps") for v in VARIANTS},
             "rates": {v: mps[v]["rates"] for v in VARIANTS}}, indent=2, default=str))
        held = sum(c["holds"] for c in checks)
        return f"{held}/{len(checks)} must-hold checks hold", {}

    # ------------------------------------------------------------------ run
    def stages(self) -> list[Stage]:
        """The study as a graph: trainings (subprocesses) and, with more than one job, evaluations (worker
        processes) overlap."""
        graph = [Stage("dataset", self.stage_dataset, self._params())]
        phases = (("encoder", "encoder"),) if self._conv_encoders() else ()
        phases += (("world_model", "wm"), ("failure_head", "head"))
        for v in VARIANTS:
            previous = None
            for phase, prefix in phases:
                name = f"{prefix}_{v}"
                graph.append(Stage(name, self.stage_vit(v, phase, previous), self._params(variant=v, phase=phase),
                                   ("dataset", *(() if previous is None else (previous,))), local=False))
                previous = name
        graph.append(Stage("nominal", self.stage_nominal, self._params(), local=False))
        graph += [Stage(f"mps_{v}", self.stage_mps(v), self._params(variant=v), ("nominal", f"head_{v}"))
                  for v in VARIANTS]
        graph += [Stage("diagnostics", self.stage_diagnostics, self._diagnostics_params(),
                        ("dataset", *(f"head_{v}" for v in VARIANTS))),
                  Stage("comparison", self.stage_comparison, self._params(), tuple(f"mps_{v}" for v in VARIANTS))]
        return graph
