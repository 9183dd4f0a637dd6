"""LeRobot environment config of the memory suite, for lerobot-eval and lerobot-train's eval."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import partial

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from ..envs import vector_envs
from .tasks import DEFAULTS, TASKS, SuiteSettings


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
class MemorySuiteEnv(EnvConfig):
    """``--env.type=memory_suite``.

    task: one of ShellGame, PushButtons, RememberColor-3/5/9, or several separated by commas.
    episode_length: step limit (None: the task's own: 32 after the cue and the delay, PushButtons 100).
    image_size: side of the rendered RGB frame.
    cue_steps / delay_steps: how long the cue is shown and how long the agent must wait after it.
    hold_steps: PushButtons' no-op steps at home after each press.
    The defaults are the suite's (``SuiteSettings``), which the recorder uses too.
    """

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
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(7,)),
            "pixels": PolicyFeature(type=FeatureType.VISUAL, shape=(self.image_size, self.image_size, 3)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(8,)),
        }

    @property
    def task_names(self) -> list[str]:
        return [name.strip() for name in (self.task or "").split(",") if name.strip()]

    @property
    def settings(self) -> SuiteSettings:
        return SuiteSettings(self.image_size, self.cue_steps, self.delay_steps, self.hold_steps)

    @property
    def gym_kwargs(self) -> dict:
        kwargs = self.settings.task_kwargs()
        if self.episode_length is not None:
            kwargs["max_episode_steps"] = self.episode_length
        return kwargs

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        return vector_envs(
            {name: partial(make_memory_env, name, **self.gym_kwargs) for name in self.task_names},
            n_envs,
            use_async_envs,
        )
