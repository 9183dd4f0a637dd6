"""LeRobot environment config of the memory suite, for lerobot-eval and lerobot-train's eval."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import ClassVar

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from ..common import TaskEnvConfig
from .tasks import DEFAULTS, TASKS, SuiteSettings

ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
STATE_NAMES = ("x", "y", "z", "roll", "pitch", "yaw", "gripper_left", "gripper_right")


def make_memory_env(task: str, **kwargs) -> gym.Env:
    """One env of the suite with its time limit (the task's for these settings unless ``max_episode_steps``
    is given); ``kwargs`` go to the task (image_size, delay_steps...)."""
    if task not in TASKS:
        raise ValueError(f"Unknown memory-suite task {task!r}; choose from {sorted(TASKS)}.")
    settings = {k: v for k, v in kwargs.items() if k in DEFAULTS.task_kwargs()}
    kwargs.setdefault("max_episode_steps", TASKS[task][0].time_limit(replace(DEFAULTS, **settings)))
    return gym.make(f"MemorySuite/{task}-v0", disable_env_checker=True, **kwargs)


@EnvConfig.register_subclass("memory_suite")
@dataclass
class MemorySuiteEnv(TaskEnvConfig):
    """``--env.type=memory_suite``.

    task: one of ShellGame, PushButtons, RememberColor-3/5/9, or several separated by commas.
    episode_length: step limit (None: the task's own: 32 after the cue and the delay, PushButtons 100).
    image_size: side of the rendered RGB frame.
    cue_steps / delay_steps: how long the cue is shown and how long the agent must wait after it.
    hold_steps: PushButtons' no-op steps at home after each press.
    The defaults are the suite's (``SuiteSettings``); record with the config you evaluate with.
    """

    state_names: ClassVar = STATE_NAMES
    action_names: ClassVar = ACTION_NAMES
    robot_type: ClassVar = "memory_suite"

    task: str | None = "ShellGame"
    fps: int = 10
    episode_length: int | None = None
    image_size: int = DEFAULTS.image_size
    cue_steps: int = DEFAULTS.cue_steps
    delay_steps: int = DEFAULTS.delay_steps
    hold_steps: int = DEFAULTS.hold_steps
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(
        default_factory=lambda: {ACTION: ACTION, "pixels": OBS_IMAGE, "agent_pos": OBS_STATE}
    )

    def __post_init__(self):
        for name in self.task_names:
            if name not in TASKS:
                raise ValueError(f"Unknown memory-suite task {name!r}; choose from {sorted(TASKS)}.")
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(len(ACTION_NAMES),)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(len(STATE_NAMES),)),
        }

    @property
    def settings(self) -> SuiteSettings:
        return SuiteSettings(self.image_size, self.cue_steps, self.delay_steps, self.hold_steps)

    def make_env(self, task: str) -> gym.Env:
        kwargs = self.settings.task_kwargs()
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        return make_memory_env(task, **kwargs)


def check_no_chunk_leak(suite: SuiteSettings, chunk_size: int, ensemble_horizon: int | None = None) -> None:
    """No action planned while the cue was visible may be executed in the choice phase, for any
    ``n_action_steps`` up to ``chunk_size`` (model calls every n steps from the reset) and, when given, for
    the action ensemble (a call every step, averaging the chunks of the last ``ensemble_horizon`` steps)."""
    choice = suite.cue_steps + suite.delay_steps
    for n in range(1, chunk_size + 1):
        for call in range(0, suite.cue_steps, n):  # the calls that see the cue
            if call + n - 1 >= choice:
                raise ValueError(
                    f"With n_action_steps={n} the chunk planned at step {call} (cue visible) is executed up to "
                    f"step {call + n - 1}, in the choice phase (from step {choice}): lengthen delay_steps."
                )
    if ensemble_horizon is not None and ensemble_horizon >= suite.delay_steps + 2:
        raise ValueError(
            f"The action ensemble averages chunks of the last {ensemble_horizon} steps: at the first choice "
            f"step (step {choice}) that includes chunks planned while the cue was visible. Need delay_steps >= "
            f"{ensemble_horizon - 1}, got {suite.delay_steps}."
        )
