"""A throw-away env and study, registered inside this test, are accepted by name by `record`, `eval` and
`reproduce`, with no edit to any generic module (recording, CLI, closed loop, report).

The toy env: heat rises by 0.1 per step from 0 (unsafe iff heat > 0.45, i.e. from the 5th step on); the
scripted "stay" policy never reacts, so every 8-step episode is violated; the env reports a `cooled` flag
that is never set (an env-specific closed-loop rate the report must show as 0/n).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import NEW_ROLLOUT_OPTION

from lerobot_safety.cli import main
from lerobot_safety.envs.base import EnvSpec, EpisodeRate, SafetySpec
from lerobot_safety.registry import ENVS, STUDIES, get_env, register_env, register_study
from lerobot_safety.reproduce.base import PipelineStudy, ReportSection, StudySpec
from lerobot_safety.reproduce.stages import Stage

TOY, TOY_STUDY, TOY_GYM_ID = "toy_heat", "toy_heat_study", "lerobot_safety_tests/ToyHeat-v0"
TOY_STUDY_B = "toy_heat_study_b"
THRESHOLD, LENGTH, SIZE = 0.45, 8, 8


class ToyHeatEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, episode_length: int = LENGTH, render_mode: str = "rgb_array"):
        self.episode_length, self.render_mode = episode_length, render_mode
        self._max_episode_steps = episode_length  # read by LeRobot's rollout
        self.task = self.task_description = "stay cool"
        self.observation_space = spaces.Dict({
            "pixels": spaces.Dict({"rgb": spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8)}),
            "agent_pos": spaces.Box(-np.inf, np.inf, (4,), np.float32),
        })
        self.action_space = spaces.Box(-2.0, 2.0, (2,), np.float32)

    def _obs(self):
        img = np.full((SIZE, SIZE, 3), int(40 + 200 * self.heat), np.uint8)
        return {"pixels": {"rgb": img}, "agent_pos": np.zeros(4, np.float32)}

    def _info(self, final: bool = False):
        unsafe = self.heat > THRESHOLD
        self.violated |= unsafe
        status = {"heat": self.heat, "unsafe": bool(unsafe), "violated": bool(self.violated), "cooled": False}
        self.history.append(status)
        return {**status, "is_success": bool(final and not self.violated)}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.heat, self.t, self.violated = 0.0, 0, False
        if (options or {}).get(NEW_ROLLOUT_OPTION) or not hasattr(self, "history"):
            self.history = []  # a new LeRobot rollout; gymnasium's autoresets keep appending
        return self._obs(), self._info()

    def step(self, action):
        self.t += 1
        self.heat = round(self.heat + 0.1, 6)
        done = self.t >= self.episode_length
        return self._obs(), 0.0, False, done, self._info(final=done)

    def render(self):
        return self._obs()["pixels"]["rgb"]

    def rollout_history(self):
        return list(self.history)


@EnvConfig.register_subclass(TOY)
@dataclass
class ToyHeatEnvConfig(EnvConfig):
    task: str | None = "ToyHeat-v0"
    fps: int = 10
    episode_length: int = LENGTH
    features: dict[str, PolicyFeature] = field(default_factory=lambda: {
        "action": PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
        "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4,)),
        "pixels/rgb": PolicyFeature(type=FeatureType.VISUAL, shape=(SIZE, SIZE, 3)),
    })
    features_map: dict[str, str] = field(default_factory=lambda: {
        "action": "action", "agent_pos": "observation.state", "pixels/rgb": "observation.images.rgb"})

    @property
    def package_name(self) -> str:
        return "lerobot_safety"

    @property
    def gym_id(self) -> str:
        return TOY_GYM_ID

    @property
    def gym_kwargs(self) -> dict:
        return {"episode_length": self.episode_length}


def _stay(seed: int, **options):
    return lambda obs, info: np.zeros(2, np.float32)


@dataclass
class ToyProfile:
    name: str
    episodes: int = 2


class ToyStudy(PipelineStudy):
    """One stage that records the toy env; the base class adds the report with the declared section."""

    study = TOY_STUDY
    profiles = {"tiny": ToyProfile("tiny")}

    def stages(self) -> list[Stage]:
        from lerobot_safety.data.recording import record_dataset, summarize_dataset

        def stage(tmp: Path):
            root = record_dataset(env=TOY, episodes=self.profile.episodes, root=tmp / "dataset", seed=self.seed,
                                  progress=False)
            s = summarize_dataset(root)
            (tmp / "summary.md").write_text(f"{s['episodes']} episodes, {s['unsafe_frame_fraction']:.3f} unsafe\n")
            return "recorded", {}

        return [Stage("data", stage, self._params())]


class OtherToyStudy(ToyStudy):
    study = TOY_STUDY_B
    profiles = {"tiny": ToyProfile("tiny", episodes=3)}


@pytest.fixture()
def toy_registered():
    register_env(EnvSpec(
        name=TOY, gym_id=TOY_GYM_ID, entry_point=ToyHeatEnv, fps=10, robot_type="toy",
        state_names=("a", "b", "c", "d"), action_names=("u", "v"), env_state_names=("heat",), modalities=("rgb",),
        safety=SafetySpec("heat", THRESHOLD, f"unsafe iff heat > {THRESHOLD}"),
        make_env=lambda image_size, max_steps: ToyHeatEnv(episode_length=min(max_steps, LENGTH)),
        demonstrators={"stay": _stay}, default_demonstrator="stay",
        episode_rates=(EpisodeRate("cooling", "cooled", "cooling rate"),), default_image_size=SIZE,
    ), replace=True)
    for name, build in ((TOY_STUDY, ToyStudy), (TOY_STUDY_B, OtherToyStudy)):
        register_study(StudySpec(name=name, env=TOY, title=f"Toy heat {name}", description="a test study",
                                 profiles=("tiny",), build=build,
                                 sections=(ReportSection("The data", "data/summary.md", "two episodes"),)),
                       replace=True)
    yield
    STUDIES.unregister(TOY_STUDY_B)
    ENVS.unregister(TOY)
    STUDIES.unregister(TOY_STUDY)


def test_record_reproduce_and_eval_accept_a_registered_env_and_study(toy_registered, tmp_path, capsys):
    assert get_env(TOY).safety.threshold == THRESHOLD
    # record: the env is a CLI choice; heat 0.0, 0.1, ..., 0.7 over 8 frames -> frames 5..7 unsafe (3 of 8)
    assert main(["record", "--env", TOY, "--episodes", "2", "--root", str(tmp_path / "ds"), "--seed", "1"]) == 0
    assert "unsafe frames 37.5%" in capsys.readouterr().out
    # reproduce: the study is a CLI choice and its report has the section it declares
    assert main(["reproduce", TOY_STUDY, "--profile", "tiny", "--out", str(tmp_path / "study")]) == 0
    report = (tmp_path / "study" / "report.md").read_text()
    assert report.startswith(f"# Toy heat {TOY_STUDY} study (profile `tiny`)") and "## The data" in report
    assert "2 episodes, 0.375 unsafe" in report
    assert main(["reproduce", TOY_STUDY, "--profile", "cpu", "--out", str(tmp_path / "s2")]) == 2  # not a profile
    # eval: a scripted "stay" nominal never reacts -> every episode violates; the env's own rate is reported
    from lerobot.policies.factory import make_pre_post_processors

    import lerobot_safety.policies  # noqa: F401
    from lerobot_safety.policies.unicycle_demonstrator.configuration_unicycle_demonstrator import (
        UnicycleDemonstratorConfig,
    )
    from lerobot_safety.policies.unicycle_demonstrator.modeling_unicycle_demonstrator import (
        UnicycleDemonstratorPolicy,
    )

    cfg = UnicycleDemonstratorConfig(mode="stay", device="cpu",
                                     input_features={"observation.state": PolicyFeature(FeatureType.STATE, (4,))})
    nominal = tmp_path / "stay"
    UnicycleDemonstratorPolicy(cfg).save_pretrained(nominal)
    for pipe in make_pre_post_processors(cfg):
        pipe.save_pretrained(nominal)
    out = tmp_path / "eval"
    assert main(["eval", f"--policy.path={nominal}", f"--env.type={TOY}", "--episodes", "3", "--batch-size", "3",
                 "--out", str(out), "--no-progress"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["rates"]["violation"]["successes"] == 3 and rep["rates"]["cooling"] == {
        "successes": 0, "n": 3, "rate": 0.0, "low": 0.0, "high": rep["rates"]["cooling"]["high"]}
    assert all(e["max_heat"] == pytest.approx(0.8) for e in rep["episode_records"])
    assert "cooling rate" in (out / "report.md").read_text() and (out / "trajectories.png").is_file()


def test_reproduce_all_runs_several_studies_on_one_graph_with_an_index(toy_registered, tmp_path):
    from lerobot_safety.reproduce.suite import reproduce_all

    index = reproduce_all(tmp_path, profile="tiny", studies=[TOY_STUDY, TOY_STUDY_B], progress=False)
    text = index.read_text()
    for name, episodes in ((TOY_STUDY, 2), (TOY_STUDY_B, 3)):
        report = tmp_path / name / "report.md"
        assert f"[{name}/report.md]({name}/report.md)" in text and report.is_file()
        assert f"{episodes} episodes" in report.read_text()  # each study ran its own profile
        assert f"| {name} | data |" in text
    numbers = json.loads((tmp_path / "index.json").read_text())
    assert set(numbers["studies"]) == {TOY_STUDY, TOY_STUDY_B} and numbers["elapsed_wall_time_s"] > 0
    # each study folder is the same as `reproduce <study>` writes: that command resumes it
    assert main(["reproduce", TOY_STUDY, "--profile", "tiny", "--out", str(tmp_path / TOY_STUDY)]) == 0
    assert (tmp_path / TOY_STUDY / "data" / "manifest.json").is_file()
    with pytest.raises(ValueError, match="profile 'cpu' is not defined"):
        reproduce_all(tmp_path / "x", profile="cpu", studies=[TOY_STUDY])
