"""A CPU memory-task suite: Gymnasium envs (registered on import as ``MemorySuite/<task>-v0``), a LeRobot
``EnvConfig`` (``--env.type=memory_suite --env.task=ShellGame``), an expert-demonstration recorder
(``python -m lerobot_policy_memoryvla.envs.memory_suite record ...``) and a simulated arm over its tasks for
lerobot-rollout (``--robot.type=memory_suite_arm``)."""

import gymnasium as gym

from .env_config import MemorySuiteEnv, check_no_chunk_leak, make_memory_env
from .robot import MemorySuiteArm, MemorySuiteArmConfig
from .tasks import DEFAULTS, TASKS, MemoryTask, PushButtons, RememberColor, ShellGame, SuiteSettings

for _name, (_cls, _kwargs) in TASKS.items():
    if f"MemorySuite/{_name}-v0" not in gym.registry:
        gym.register(
            id=f"MemorySuite/{_name}-v0",
            entry_point=_cls,
            kwargs=_kwargs,
            max_episode_steps=_cls.time_limit(DEFAULTS),
        )

__all__ = [
    "DEFAULTS",
    "TASKS",
    "MemorySuiteArm",
    "MemorySuiteArmConfig",
    "MemorySuiteEnv",
    "MemoryTask",
    "PushButtons",
    "RememberColor",
    "ShellGame",
    "SuiteSettings",
    "check_no_chunk_leak",
    "make_memory_env",
]
