"""A CPU memory-task suite: Gymnasium envs (registered on import as ``MemorySuite/<task>-v0``), a LeRobot
``EnvConfig`` (``--env.type=memory_suite --env.task=ShellGame``) and an expert-demonstration recorder
(``python -m lerobot_policy_memoryvla.envs.memory_suite record ...``)."""

import gymnasium as gym

from .env_config import MemorySuiteEnv, check_no_chunk_leak, make_memory_env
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
    "MemorySuiteEnv",
    "MemoryTask",
    "PushButtons",
    "RememberColor",
    "ShellGame",
    "SuiteSettings",
    "check_no_chunk_leak",
    "make_memory_env",
]
