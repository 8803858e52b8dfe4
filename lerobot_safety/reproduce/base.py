"""The study contract: what a case study declares so that ``lerobot-safety reproduce <name>`` can run it.

A study package (``lerobot_safety/reproduce/studies/<name>/``) registers one :class:`StudySpec`
(:func:`lerobot_safety.registry.register_study`) at import: its stage graph lives in its own ``build``
(an object with ``run() -> report path``, usually built on :class:`lerobot_safety.reproduce.stages.Pipeline`),
its profiles, its report sections and the result files whose numbers go into ``report.json``.

Most studies subclass :class:`PipelineStudy`: they declare their profiles and their stage graph
(:meth:`PipelineStudy.stages`), and the base class adds the report stage, runs the graph alone
(``reproduce <study>``) or lets ``reproduce all`` schedule every study's stages on one graph.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Mapping
from copy import deepcopy
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar, Protocol

from lerobot_safety.reproduce.stages import MANIFEST, Pipeline, Rebuild, Stage

__all__ = ["VARIANTS", "VARIANT_NAMES", "PipelineStudy", "ReportSection", "Study", "StudySpec", "WorldModelStudy",
           "default_jobs", "read_json", "rebuild_study", "share_threads"]

# The method's three world models: RGB-only, RGB+IR (MM), RGB in + IR reconstructed (RGB-MM)
VARIANTS = ("rgb", "mm", "rgb_mm")
VARIANT_NAMES = {"rgb": "RGB", "mm": "MM", "rgb_mm": "RGB-MM"}

# The tiny profiles' sizes (a few seconds per training; only for exercising every stage): lerobot-train settings,
# then the RSSM's and the HJ filter's networks.
TINY_TRAIN = {"batch_size": 4, "save_freq": 1000, "log_freq": 10, "num_workers": 0}
TINY_WM_OVERRIDES = {"policy.cnn_depth": 4, "policy.cnn_multipliers": [1, 2], "policy.mlp_layers": 1,
                     "policy.mlp_units": 16, "policy.deter": 16, "policy.stoch": 4, "policy.hidden": 16,
                     "policy.margin_units": 16, "policy.seq_len": 6, **TINY_TRAIN}
TINY_HJ_OVERRIDES = {"policy.critic_hidden_dims": [16, 16], "policy.actor_hidden_dims": [16, 16],
                     "policy.hj_batch_size": 32, **TINY_TRAIN}


def read_json(path: Path) -> Any:
    import json

    return json.loads(Path(path).read_text())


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


def default_jobs(device: str) -> int:
    """Trainings that may run at once: on a CPU each takes a share of the cores (``train.py``'s thread
    default), so two on a machine with >= 2 cores; on a GPU they would only queue for it."""
    return min(2, os.cpu_count() or 1) if device == "cpu" else 1


def share_threads(jobs: int) -> None:
    """This process's evaluations share the machine with ``jobs - 1`` training subprocesses: torch and the
    BLAS libraries (numpy's and scipy's OpenBLAS, the probes' linear algebra) get the same share of the cores.
    An OpenBLAS pool with more threads than its share of free cores spins while it waits for them, so a
    probe fit beside a training then takes several times its single-thread time. Libraries already loaded are
    limited through ``threadpoolctl``; ones loaded later read ``OPENBLAS_NUM_THREADS`` / ``MKL_NUM_THREADS``
    (set here unless the user set them)."""
    if jobs > 1:
        import torch
        from threadpoolctl import threadpool_limits

        share = max(1, (os.cpu_count() or 1) // jobs)
        torch.set_num_threads(share)
        for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, str(share))
        threadpool_limits(limits=share, user_api="blas")


def rebuild_study(module: str, study: str, out: str, profile: str, seed: int, device: str, jobs: int,
                  progress: bool) -> tuple[Pipeline, list[Stage]]:
    """A registered study's pipeline and graph, as a stage's worker process rebuilds them
    (:class:`~lerobot_safety.reproduce.stages.Rebuild`): importing ``module`` registers the study (its
    :attr:`PipelineStudy.registered_by`); the worker's threads get the same share as here."""
    import importlib

    from lerobot_safety.registry import get_study

    importlib.import_module(module)

    built = get_study(study).build(Path(out), profile=profile, seed=seed, device=device, jobs=jobs, progress=progress)
    share_threads(built.jobs)
    return built.pipeline, built.graph()


class PipelineStudy:
    """A study on the stage graph: subclasses set ``study`` (the registered name) and ``profiles`` (name ->
    profile dataclass with a ``name`` field) and implement :meth:`stages`.

    ``run()`` runs the graph plus the report stage into ``out`` and copies ``report.md`` / ``report.json`` to
    ``out``; :func:`lerobot_safety.reproduce.suite.reproduce_all` runs several studies' :meth:`graph` together.
    With more than one job, and a study that a fresh process can register (:attr:`registered_by`), the
    computing stages each run in a worker process of their own (side by side), except the report and the
    stages named in :attr:`in_process`; otherwise they compute in this process, one at a time.
    """

    study: ClassVar[str]
    profiles: ClassVar[Mapping[str, Any]]
    configs: ClassVar[Path]  # the study's shipped ``configs/`` folder
    in_process: ClassVar[tuple[str, ...]] = ()  # quick local stages not worth a worker process's start
    # The module whose import registers this study (``register_study`` at import), so that a worker process
    # can rebuild its stages; None (e.g. a study registered inside a function): its stages stay in this process
    registered_by: ClassVar[str | None] = None

    def __init__(self, out: str | Path, profile: str = "cpu", seed: int = 0, device: str | None = None,
                 progress: bool = True, jobs: int | None = None):
        if profile not in self.profiles:
            raise ValueError(f"unknown profile {profile!r} for the {self.study} study; choose one of "
                             f"{sorted(self.profiles)}")
        import torch

        self.profile = deepcopy(self.profiles[profile])
        self.seed = seed
        self.device = device or ("cuda" if torch.cuda.is_available() else "cpu")
        self.progress = progress
        self.jobs = jobs or default_jobs(self.device)
        self.pipeline = Pipeline(out)
        self.out = self.pipeline.out
        self._start = time.perf_counter()

    @property
    def spec(self) -> StudySpec:
        from lerobot_safety.registry import get_study

        return get_study(self.study)

    # Profile fields that only the diagnostics stage reads: changing one reruns the diagnostics (and what reads
    # their files), not the data, the trainings or the closed-loop trials.
    diagnostics_fields: ClassVar[tuple[str, ...]] = ("probe_seeds", "probe_frame_stride", "rollout_max_windows",
                                                     "horizon_starts")

    def _params(self, **extra) -> dict[str, Any]:
        """A stage's parameters (its cache key): the profile without :attr:`diagnostics_fields`, seed, device."""
        profile = {k: v for k, v in self.profile.__dict__.items() if k not in self.diagnostics_fields}
        return {"profile": profile, "seed": self.seed, "device": self.device, **extra}

    def _diagnostics_params(self, **extra) -> dict[str, Any]:
        """The diagnostics stage's parameters: :meth:`_params` plus the profile's :attr:`diagnostics_fields`."""
        return self._params(diagnostics={k: getattr(self.profile, k) for k in self.diagnostics_fields
                                         if hasattr(self.profile, k)}, **extra)

    def path(self, stage: str, *parts: str) -> Path:
        return self.out / stage / Path(*parts) if parts else self.out / stage

    def config(self, name: str) -> Path:
        """The shipped config ``configs/<name>_<profile.wm_profile>.json`` a stage starts from."""
        return self.configs / f"{name}_{self.profile.wm_profile}.json"

    def train(self, tmp: Path, config: Path, dataset: Path, steps: int, overrides: dict[str, Any], desc: str,
              policy: dict[str, Any] | None = None) -> dict[str, float]:
        """A stage's ``lerobot-train`` run (:func:`~lerobot_safety.reproduce.train.train_into`) on the study's
        device and seed; ``policy``'s raw policy fields replace the config's, and the image fields follow the
        profile's ``image_size``. Returns the metrics of the last logged step."""
        from lerobot_safety.reproduce.train import policy_for_image_size, train_into

        return train_into(tmp, config, dataset, steps, {"policy.device": self.device, "seed": self.seed, **overrides},
                          desc=desc, progress=self.progress,
                          policy={**(policy or {}), **policy_for_image_size(config, self.profile.image_size)})

    def runs_here(self, stage: str) -> bool:
        """Whether the local stage ``stage`` computes in this process even with workers (:attr:`in_process`)."""
        return stage in self.in_process

    def stages(self) -> list[Stage]:
        """The study's stages (without the report), as a graph."""
        raise NotImplementedError

    def stage_report(self, tmp: Path) -> tuple[str, dict]:
        from lerobot_safety.reproduce.report import write_report

        timings = {name: r.wall_s for name, r in self.pipeline.results.items()}
        write_report(self.out, tmp, timings, self.profile.name, self.spec, elapsed_s=time.perf_counter() - self._start)
        return "report.md and report.json written", {}

    def graph(self, start: float | None = None) -> list[Stage]:
        """:meth:`stages` plus the report stage, which waits for all of them; elapsed time counts from ``start``."""
        self._start = time.perf_counter() if start is None else start
        stages = self.stages()
        if self.registered_by is not None:
            rebuild = Rebuild("lerobot_safety.reproduce.base:rebuild_study",
                              {"module": self.registered_by, "study": self.study, "out": str(self.out),
                               "profile": self.profile.name, "seed": self.seed, "device": self.device,
                               "jobs": self.jobs, "progress": self.progress})
            stages = [replace(s, rebuild=rebuild) if s.local and not self.runs_here(s.name) else s for s in stages]
        costs = self.stage_costs()
        stages = [replace(s, cost=costs.get(s.name, s.cost)) for s in stages]
        return [*stages, Stage("report", self.stage_report, self._params(time=time.time()),
                               inputs=tuple(s.name for s in stages))]

    def stage_costs(self) -> dict[str, float]:
        """Expected wall time per stage (seconds), the scheduler's hint (:attr:`Stage.cost`): the study package's
        ``stage_costs_<profile>.json`` (beside its ``configs/`` folder, which holds only ``lerobot-train``
        configs), measured by a run of that profile; {} where there is none (or the study ships no ``configs``)."""
        configs = getattr(self, "configs", None)
        path = None if configs is None else Path(configs).parent / f"stage_costs_{self.profile.name}.json"
        return {k: float(v) for k, v in read_json(path).items()} if path is not None and path.is_file() else {}

    def finish(self) -> Path:
        """Copy the report stage's files to the study folder; returns ``report.md``."""
        report = self.out / "report.md"
        shutil.copyfile(self.path("report", "report.md"), report)
        shutil.copyfile(self.path("report", "report.json"), self.out / "report.json")
        self.pipeline.log(f"{self.study} study finished in {time.perf_counter() - self._start:.0f} s: {report}")
        return report

    def run(self) -> Path:
        share_threads(self.jobs)
        self.pipeline.run_all(self.graph(), jobs=self.jobs, workers=self.jobs > 1)
        return self.finish()


class WorldModelStudy(PipelineStudy):
    """A :class:`PipelineStudy` that trains the RGB / MM / RGB-MM RSSMs and their HJ filters with ``lerobot-train``
    and wraps each in a least-restrictive shield around a scripted nominal.

    Subclasses set ``configs`` (the folder of their shipped ``<name>_<profile>.json``), record the dataset in
    a ``dataset`` stage (``dataset/dataset`` + ``dataset/splits.json``) and name the world models' held-out
    episodes (:meth:`heldout_episodes`). The profile needs ``image_size``, ``wm_profile``, ``wm_steps``,
    ``hj_steps``, ``wm_overrides`` and ``hj_overrides``.
    """

    configs: ClassVar[Path]
    # True: each part of the diagnostics (DIAGNOSTICS_PARTS) is a stage of its own, so the parts overlap the
    # trainings and each other, and ``diagnostics`` only gathers them. Worth it where the parts take minutes; a
    # stage's worker process takes seconds to start, so where they take seconds one stage computes them all.
    diagnostics_in_stages: ClassVar[bool] = False
    evaluation_split: ClassVar[str]  # the split of ``dataset/splits.json`` the diagnostics score
    strips: ClassVar[int] = 3  # strips of real vs imagined frames per world model
    closed_loop_rate: ClassVar[str]  # the env's episode rate the closed-loop stage's summary names
    stop_on: ClassVar[str | None] = None  # a status key that ends a closed-loop trial (see compare_policies)
    stop_below: ClassVar[Mapping[str, float] | None] = None  # decision values that end it below a threshold

    def heldout_episodes(self) -> list[int]:
        """Episodes the world models never train on (their validation episodes)."""
        raise NotImplementedError

    def stage_world_model(self, variant: str):
        def run(tmp: Path) -> tuple[str, dict]:
            metrics = self.train(
                tmp, self.config(f"rssm_{variant}"), self.path("dataset", "dataset"),
                self.profile.wm_steps, {"policy.val_episodes": self.heldout_episodes(), **self.profile.wm_overrides},
                desc=f"world model {variant}",
            )
            shown = {k: v for k, v in metrics.items() if k in ("loss", "val_loss", "val_margin_acc", "val_kl")}
            return f"trained {self.profile.wm_steps} steps; last log {shown}", {"metrics": metrics}

        return run

    def stage_hj(self, variant: str):
        def run(tmp: Path) -> tuple[str, dict]:
            # one config for the three variants: the run names its job after the variant
            job = f"{self.study}_hj_filter_{variant}_{self.profile.wm_profile}"
            metrics = self.train(
                tmp, self.config("hj_filter"), self.path("dataset", "dataset"), self.profile.hj_steps,
                {"job_name": job, "policy.world_model_path": str(self.path(f"wm_{variant}", "model")),
                 **self.profile.hj_overrides},
                desc=f"HJ filter {variant}",
            )
            return f"trained {self.profile.hj_steps} steps; last loss {metrics.get('loss')}", {"metrics": metrics}

        return run

    def nominal(self) -> Any:
        """The config of the scripted nominal policy the least-restrictive filters wrap."""
        raise NotImplementedError

    def _filter_shield(self, variant: str, folder: Path) -> Path:
        """Least-restrictive HJ filter of ``variant`` around :meth:`nominal`, as one self-contained shield folder."""
        import shutil

        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        import lerobot_safety.policies  # noqa: F401  (registers our policy types)
        from lerobot_safety.policies.safety_shield.configuration_safety_shield import SafetyShieldConfig
        from lerobot_safety.policies.safety_shield.modeling_safety_shield import SafetyShieldPolicy

        nominal_dir = folder.parent / f"{folder.name}_nominal"
        if not nominal_dir.exists():
            cfg = self.nominal()
            get_policy_class(cfg.type)(cfg).save_pretrained(nominal_dir)
            for pipe in make_pre_post_processors(cfg):
                pipe.save_pretrained(nominal_dir)
        base = read_json(self.config("shield_least_restrictive"))
        base["device"] = self.device
        shield_cfg = SafetyShieldConfig(**base, channel_names=self.channel_names(), nominal_path=str(nominal_dir),
                                        world_model_path=str(self.path(f"wm_{variant}", "model")),
                                        hj_path=str(self.path(f"hj_{variant}", "model")))
        SafetyShieldPolicy(shield_cfg).save_pretrained(folder)
        shutil.rmtree(nominal_dir)
        return folder

    def channel_names(self) -> dict[str, list[str]]:
        """The recorded dataset's names of its vector features' channels (``observation.state``, ``action``): the
        shield names an offending channel by them when an input leaves the training envelope."""
        info = read_json(self.path("dataset", "dataset", "meta", "info.json"))
        return {k: list(f["names"]) for k, f in info["features"].items()
                if k in ("observation.state", "action") and isinstance(f.get("names"), list)}

    # The parts of the diagnostics: the probe of the raw signals (it needs only the probe's data), one probe per
    # world model, the two open-loop comparisons. Part -> (its folder in ``diagnostics/``, its JSON file, where
    # that JSON goes in ``diagnostics.json``); with :attr:`diagnostics_in_stages` the part is also a stage name.
    DIAGNOSTICS_PARTS: ClassVar[dict[str, tuple[str, str, tuple[str, ...]]]] = {
        "diagnostics_raw": ("observability_raw", "observability.json", ("observability_raw",)),
        **{f"diagnostics_{v}": (f"observability_{v}", "observability.json", ("observability", v)) for v in VARIANTS},
        "diagnostics_rollout": ("rollout", "rollout.json", ("rollout",)),
        "diagnostics_rollout_rgb_mm": ("rollout_rgb_mm", "rollout.json", ("rollout_rgb_mm",)),
    }
    # the open-loop comparisons: MM against RGB (with their disagreements), RGB-MM alone
    ROLLOUT_MODELS: ClassVar[dict[str, tuple[str, ...]]] = {"diagnostics_rollout": ("mm", "rgb"),
                                                            "diagnostics_rollout_rgb_mm": ("rgb_mm",)}
    # The prediction-horizon part (``diagnose_horizon`` keywords: actions, quantity range, imagined env steps, ...),
    # for a study whose env can be reset to a recorded state; None: no such part. Its starts come from the
    # profile's ``horizon_starts``, drawn among the ``evaluation_split`` trajectories.
    HORIZON: ClassVar[dict[str, Any] | None] = None
    HORIZON_PART: ClassVar[tuple[str, str, tuple[str, ...]]] = ("horizon", "horizon.json", ("horizon",))

    def diagnostics_part_files(self) -> dict[str, tuple[str, str, tuple[str, ...]]]:
        """:attr:`DIAGNOSTICS_PARTS`, with the prediction-horizon part when the study has one (:attr:`HORIZON`)."""
        parts = dict(self.DIAGNOSTICS_PARTS)
        if self.HORIZON is not None:
            parts["diagnostics_horizon"] = self.HORIZON_PART
        return parts

    def runs_here(self, stage: str) -> bool:
        # gathering the diagnostics stages' folders takes seconds
        return super().runs_here(stage) or (stage == "diagnostics" and self.diagnostics_in_stages)

    def probe_stage(self) -> str:
        """The stage whose dataset the observability probe reads (:meth:`probe_data`)."""
        return "dataset"

    def probe_data(self) -> tuple[Path, dict[str, Any]]:
        """The observability probe's dataset and how it picks episodes (keywords of ``diagnose_observability``):
        by default the ``evaluation_split`` trajectories of the world models' own dataset."""
        return self.path("dataset", "dataset"), {"splits_file": str(self.path("dataset", "splits.json")),
                                                 "split": self.evaluation_split}

    def _world_model(self, variant: str):
        from lerobot_safety.diagnostics.pipeline import load_world_model

        return load_world_model(self.path(f"wm_{variant}", "model"), self.device, name=VARIANT_NAMES[variant])

    def stage_probe(self, variant: str | None):
        """Observability of the raw signals (``variant`` None) or of one world model's encoder, on every
        ``probe_frame_stride``-th frame (profile field, default 1) of the probe's trajectories."""
        def run(tmp: Path) -> tuple[str, dict]:
            from lerobot_safety.diagnostics.pipeline import diagnose_observability

            p = self.profile
            dataset, episodes = self.probe_data()
            wm = None if variant is None else self._world_model(variant)
            result = diagnose_observability(dataset, tmp, wm, **episodes, device=self.device, progress=self.progress,
                                            seeds=tuple(range(p.probe_seeds)),
                                            frame_stride=getattr(p, "probe_frame_stride", 1))
            rows = ", ".join(f"{r['modality']} {r['mi_normalized_median']:.3f}" for r in result["rows"])
            return f"observability ({'raw signals' if wm is None else VARIANT_NAMES[variant]}): I/H(Y) {rows}", {}

        return run

    def stage_rollout(self, stage: str):
        """Latent-state and 16-step open-loop tables of :attr:`ROLLOUT_MODELS` ``[stage]`` on the
        ``evaluation_split`` trajectories; every call scores the same windows (same seed), so the strips show
        the same sequences for every model."""
        def run(tmp: Path) -> tuple[str, dict]:
            from lerobot_safety.diagnostics.pipeline import diagnose_rollout

            models = [self._world_model(v) for v in self.ROLLOUT_MODELS[stage]]
            diagnose_rollout(self.path("dataset", "dataset"), models, tmp, history=3, horizon=16, latent_history=5,
                             max_windows=self.profile.rollout_max_windows, n_strips=self.strips, seed=self.seed,
                             splits_file=str(self.path("dataset", "splits.json")), split=self.evaluation_split,
                             device=self.device, progress=self.progress)
            return f"open-loop tables: {', '.join(VARIANT_NAMES[v] for v in self.ROLLOUT_MODELS[stage])}", {}

        return run

    def stage_horizon(self, tmp: Path) -> tuple[str, dict]:
        """Imagined vs true time to failure of the three world models from the same ``evaluation_split`` starts
        (:func:`~lerobot_safety.diagnostics.horizon.diagnose_horizon` with :attr:`HORIZON`)."""
        from lerobot_safety.diagnostics.horizon import diagnose_horizon
        from lerobot_safety.diagnostics.io import fmt

        models = [self._world_model(v) for v in VARIANTS]
        result = diagnose_horizon(self.path("dataset", "dataset"), models, tmp, **(self.HORIZON or {}),
                                  starts=self.profile.horizon_starts, seed=self.seed,
                                  splits_file=str(self.path("dataset", "splits.json")), split=self.evaluation_split,
                                  device=self.device, progress=self.progress)
        return "prediction horizon: " + ", ".join(
            f"{name} median rel. error {fmt(m['median_rel_error'])}, never {fmt(m['never'])}"
            for name, m in result["models"].items()), {}

    def diagnostics_parts(self) -> dict[str, tuple[Callable[[Path], tuple[str, dict]], tuple[str, ...]]]:
        """Part (see :meth:`diagnostics_part_files`) -> (the function that writes it into a folder, the stages it
        reads)."""
        probe_on = self.probe_stage()
        parts = {"diagnostics_raw": (self.stage_probe(None), (probe_on,))}
        parts |= {f"diagnostics_{v}": (self.stage_probe(v), (probe_on, f"wm_{v}")) for v in VARIANTS}
        parts |= {name: (self.stage_rollout(name), ("dataset", *(f"wm_{v}" for v in models)))
                  for name, models in self.ROLLOUT_MODELS.items()}
        if self.HORIZON is not None:
            parts["diagnostics_horizon"] = (self.stage_horizon, ("dataset", *(f"wm_{v}" for v in VARIANTS)))
        return parts

    def _write_diagnostics_json(self, tmp: Path) -> tuple[str, dict]:
        """``diagnostics.json`` from the parts' JSON files in their folders under ``tmp``."""
        import json

        data: dict[str, Any] = {}
        for folder, name, where in self.diagnostics_part_files().values():
            slot = data
            for key in where[:-1]:
                slot = slot.setdefault(key, {})
            slot[where[-1]] = read_json(tmp / folder / name)
        (tmp / "diagnostics.json").write_text(json.dumps(data, indent=2, default=str))
        return "observability (raw + 3 encoders), open-loop and disagreement tables written", {}

    def stage_diagnostics(self, tmp: Path) -> tuple[str, dict]:
        """Every part of the diagnostics, one after the other, each into its folder, and ``diagnostics.json``
        (with :attr:`diagnostics_in_stages`: the parts' stage folders gathered instead)."""
        files = self.diagnostics_part_files()
        for part, (fn, _) in self.diagnostics_parts().items():
            folder = tmp / files[part][0]
            if self.diagnostics_in_stages:
                shutil.copytree(self.path(part), folder, ignore=shutil.ignore_patterns(MANIFEST))
            else:
                folder.mkdir()
                fn(folder)
        return self._write_diagnostics_json(tmp)

    def diagnostics_stages(self) -> list[Stage]:
        """The ``diagnostics`` stage, after the stages of its parts when :attr:`diagnostics_in_stages`."""
        params = self._diagnostics_params
        parts = self.diagnostics_parts()
        if not self.diagnostics_in_stages:
            inputs = tuple(dict.fromkeys(i for _, reads in parts.values() for i in reads))
            return [Stage("diagnostics", self.stage_diagnostics, params(), inputs)]
        return [*(Stage(name, fn, params(part=name), reads) for name, (fn, reads) in parts.items()),
                Stage("diagnostics", self.stage_diagnostics, params(), tuple(parts))]

    def closed_loop_env(self) -> Any:
        """The LeRobot ``EnvConfig`` of the closed-loop trials."""
        raise NotImplementedError

    def stage_closed_loop(self, tmp: Path) -> tuple[str, dict]:
        """Each least-restrictive filter around :meth:`nominal`, all on the same seeds."""
        import json

        from lerobot_safety.evaluation import compare_policies

        p = self.profile
        folders = {VARIANT_NAMES[v]: self._filter_shield(v, tmp / "filters" / v) for v in VARIANTS}
        report = compare_policies({k: str(v) for k, v in folders.items()}, self.closed_loop_env(),
                                  p.closed_loop_episodes, batch_size=p.batch_size, seed=self.seed,
                                  out=tmp / "comparison", device=self.device, progress=self.progress,
                                  stop_on=self.stop_on, stop_below=self.stop_below)
        (tmp / "closed_loop.json").write_text(json.dumps(report, indent=2, default=str))
        key = self.closed_loop_rate
        rates = {name: rep["rates"] for name, rep in report["reports"].items()}
        stops = {name: rep.get("stops") for name, rep in report["reports"].items()}
        return "; ".join(f"{name}: {key} {r[key]['successes']}/{r[key]['n']}, "
                         f"violated {r['violation']['successes']}/{r['violation']['n']}"
                         + (f", ended by {stops[name]}" if self.stop_on or self.stop_below else "")
                         for name, r in rates.items()), {}

    def world_model_stages(self) -> list[Stage]:
        """The three world models and their HJ filters (subprocess trainings, side by side)."""
        graph = [Stage(f"wm_{v}", self.stage_world_model(v), self._params(variant=v), ("dataset",), local=False)
                 for v in VARIANTS]
        graph += [Stage(f"hj_{v}", self.stage_hj(v), self._params(variant=v), ("dataset", f"wm_{v}"), local=False)
                  for v in VARIANTS]
        return graph
