"""Record a scripted expert's episodes as a LeRobotDataset that lerobot-train reads, for any env config of
the plugin (the memory suite, Mikasa-Robo)."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import av
import datasets
import gymnasium as gym
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION
from tqdm import tqdm

from .common import TaskEnvConfig


def frame_of(observation: dict, features_map: dict[str, str]) -> dict:
    """One env observation under its dataset keys, through the env config's ``features_map`` (env key, with
    ``/`` into nested dicts such as ``pixels/top``, -> dataset key), the map lerobot-eval applies too, so
    that the dataset trains what the env evaluates."""
    frame = {}
    for env_key, dataset_key in features_map.items():
        if dataset_key == ACTION:
            continue
        value = observation
        for part in env_key.split("/"):
            value = value[part]
        frame[dataset_key] = value
    return frame


@contextlib.contextmanager
def scheduling_kept():
    """Restore the calling thread's CPU scheduling policy on exit. LeRobot's AV1 encoder (SVT-AV1) switches
    the thread that encodes to real-time SCHED_FIFO wherever it is allowed to (as root); left so, every
    process started afterwards (lerobot-train after recording, in the benchmarks) inherits it and starves
    the processes beside it."""
    if not hasattr(os, "sched_getscheduler"):  # not Linux: nothing to keep
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        os.sched_setscheduler(0, policy, param)


def record(
    env_config: TaskEnvConfig,
    episodes: int,
    root: str | Path,
    repo_id: str | None = None,
    seed: int = 0,
    use_videos: bool = True,
    progress: bool = True,
    action_noise: float = 0.0,
) -> tuple[LeRobotDataset, int]:
    """Record ``episodes`` successful episodes of the scripted expert of ``env_config``'s task (one task)
    in the env that config makes, which is the env to evaluate the trained policy in. Episodes use seeds
    ``seed``, ``seed + 1``, ...; failed expert episodes are skipped, so the result is deterministic for a
    seed. Returns the dataset and the number of episodes tried, whose ratio is the expert's success rate.

    ``action_noise`` > 0 records with noise injection (DART, Laskey et al. 2017): the env executes the
    expert's action plus Gaussian noise of that standard deviation (in action units, clipped to the action
    space, seeded by the episode's seed) while the dataset keeps the expert's own action. The closed-loop
    expert corrects the drift, so the demonstrations show how to come back to its path from states a
    policy's own errors lead to."""
    if len(env_config.task_names) != 1:
        raise ValueError(f"Record one task at a time; env.task is {env_config.task!r}.")
    if action_noise < 0:
        raise ValueError(f"action_noise is a standard deviation, >= 0; got {action_noise}.")
    task = env_config.task_names[0]
    env = env_config.make_env(task)
    expert = env.get_wrapper_attr("expert_action")
    describe = env.get_wrapper_attr("task_description")  # the episode's instruction, once it is reset
    repo_id = repo_id or f"local/{env_config.type}_{task.lower().replace('-', '_')}"
    # Quiet encoders: SVT-AV1 and FFmpeg would print a banner for every episode. LeRobot restores
    # FFmpeg's native logger after each encode, so its threshold is raised too.
    os.environ.setdefault("SVT_LOG", "1")
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)
    datasets.disable_progress_bars()
    dataset = LeRobotDataset.create(
        repo_id,
        fps=env.metadata["render_fps"],
        features=env_config.dataset_features(use_videos),
        root=root,
        robot_type=env_config.robot_type,
        use_videos=use_videos,
    )
    bar = tqdm(total=episodes, desc=f"Recording {repo_id}", unit="episode", disable=not progress)
    tried = 0
    space = env.action_space
    while dataset.meta.total_episodes < episodes:
        observation, _ = env.reset(seed=seed + tried)
        noise = np.random.default_rng(seed + tried)
        tried += 1
        instruction = describe()
        frames, done, info = [], False, {}
        while not done:
            action = expert()
            frames.append(
                frame_of(observation, env_config.features_map) | {ACTION: action, "task": instruction}
            )
            executed = action
            if action_noise > 0:
                executed = action + noise.normal(0.0, action_noise, np.shape(action))
                if isinstance(space, gym.spaces.Box):
                    executed = np.clip(executed, space.low, space.high)
                executed = executed.astype(np.asarray(action).dtype)
            observation, _, terminated, truncated, info = env.step(executed)
            done = terminated or truncated
        if not info.get("is_success"):
            continue
        for frame in frames:
            dataset.add_frame(frame)
        with scheduling_kept():  # the episode's videos are encoded here
            dataset.save_episode()
        bar.update(1)
    bar.close()
    env.close()
    with scheduling_kept():
        dataset.finalize()
    return dataset, tried
