"""What the plugin's LeRobot env configs share: a comma-separated task list, one env factory per task, the
vector envs lerobot-eval steps, and the dataset schema the recorder writes for them."""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from functools import partial
from typing import ClassVar

import gymnasium as gym
from lerobot.configs import FeatureType
from lerobot.envs.configs import EnvConfig
from lerobot.envs.utils import freeze_after_episode_end


def vector_envs(
    factories: dict[str, Callable[[], gym.Env]], n_envs: int, use_async_envs: bool = False
) -> dict[str, dict[int, gym.vector.VectorEnv]]:
    """{task: {0: VectorEnv of n_envs}} from one env factory per task, the return value of
    ``EnvConfig.create_envs``; finished sub-envs are frozen (not reset) as lerobot-eval expects."""
    envs = {}
    for name, factory in factories.items():
        fns = [freeze_after_episode_end(factory)] * n_envs
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(
                fns, context="forkserver", autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP
            )
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)
        envs[name] = {0: vec}
    return envs


@dataclass
class TaskEnvConfig(EnvConfig):
    """Base of ``--env.type=memory_suite`` and ``--env.type=mikasa``.

    A subclass sets ``features`` (env keys) and ``features_map`` (env key -> dataset key) in
    ``__post_init__``, names the state and action dimensions, and makes one env per task in ``make_env``;
    lerobot-eval's vector envs, the recorder's dataset schema and the command-line form of the config follow
    from these.
    """

    state_names: ClassVar[tuple[str, ...]]
    action_names: ClassVar[tuple[str, ...]]
    robot_type: ClassVar[str]

    @abc.abstractmethod
    def make_env(self, task: str) -> gym.Env:
        """One env of ``task``, with the settings of this config."""

    @property
    def task_names(self) -> list[str]:
        return [name.strip() for name in (self.task or "").split(",") if name.strip()]

    @property
    def gym_kwargs(self) -> dict:
        # Everything the env needs is read from the config by make_env; LeRobot only prints this.
        return {}

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        return vector_envs(
            {name: partial(self.make_env, name) for name in self.task_names}, n_envs, use_async_envs
        )

    def dataset_features(self, use_videos: bool = True) -> dict:
        """The LeRobotDataset schema of this env's episodes, under the keys lerobot-eval gives the policy."""
        features = {}
        for key, feature in self.features.items():
            if feature.type is FeatureType.VISUAL:
                spec = {
                    "dtype": "video" if use_videos else "image",
                    "shape": tuple(feature.shape),
                    "names": ["height", "width", "channels"],
                }
            else:
                names = self.action_names if feature.type is FeatureType.ACTION else self.state_names
                spec = {"dtype": "float32", "shape": tuple(feature.shape), "names": list(names)}
            features[self.features_map[key]] = spec
        return features

    def cli_args(self) -> list[str]:
        """This config as lerobot-eval arguments (``--env.type``, ``--env.task`` and every setting that
        differs from the default), so that a script evaluates in exactly the env it recorded in."""
        default = type(self)()
        args = [f"--env.type={self.type}", f"--env.task={self.task}"]
        for item in dataclasses.fields(self):
            value = getattr(self, item.name)
            if item.name not in ("task", "features", "features_map") and value != getattr(default, item.name):
                args.append(f"--env.{item.name}={value}")
        return args
