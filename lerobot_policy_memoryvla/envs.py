"""What the plugin's LeRobot env configs share: the vector envs lerobot-eval steps."""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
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
