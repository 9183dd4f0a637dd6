"""Record a scripted expert's episodes as a LeRobotDataset that lerobot-train reads (shared by the memory
suite and Mikasa-Robo)."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import av
import datasets
import gymnasium as gym
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_IMAGES, OBS_STATE
from tqdm import tqdm


def frame_of(observation: dict) -> dict:
    """Dataset keys of one env observation, named as lerobot-eval names them (``pixels`` -> the image
    key(s), ``agent_pos`` -> ``observation.state``), so that the dataset trains what the env evaluates."""
    pixels = observation["pixels"]
    images = (
        {f"{OBS_IMAGES}.{name}": image for name, image in pixels.items()}
        if isinstance(pixels, dict)
        else {OBS_IMAGE: pixels}
    )
    return images | {OBS_STATE: observation["agent_pos"]}


def image_feature(side: int, use_videos: bool) -> dict:
    return {
        "dtype": "video" if use_videos else "image",
        "shape": (side, side, 3),
        "names": ["height", "width", "channels"],
    }


def record_episodes(
    env: gym.Env,
    expert: Callable[[], np.ndarray],
    instruction: str,
    root: str | Path,
    repo_id: str,
    features: dict,
    robot_type: str,
    episodes: int,
    seed: int = 0,
    use_videos: bool = True,
    progress: bool = True,
) -> tuple[LeRobotDataset, int]:
    """Record ``episodes`` successful expert episodes (seeds ``seed``, ``seed + 1``, ...; failed expert
    episodes are skipped, so the result is deterministic for a seed). Returns the dataset and the number of
    episodes tried, whose ratio is the expert's success rate."""
    # Quiet encoders: SVT-AV1 and FFmpeg would print a banner for every episode. LeRobot restores
    # FFmpeg's native logger after each encode, so its threshold is raised too.
    os.environ.setdefault("SVT_LOG", "1")
    av.logging.set_level(av.logging.ERROR)
    av.logging.set_libav_level(av.logging.ERROR)
    datasets.disable_progress_bars()
    dataset = LeRobotDataset.create(
        repo_id,
        fps=env.metadata["render_fps"],
        features=features,
        root=root,
        robot_type=robot_type,
        use_videos=use_videos,
    )
    bar = tqdm(total=episodes, desc=f"Recording {repo_id}", unit="episode", disable=not progress)
    tried = 0
    while dataset.meta.total_episodes < episodes:
        observation, _ = env.reset(seed=seed + tried)
        tried += 1
        frames, done, info = [], False, {}
        while not done:
            action = expert()
            frames.append(frame_of(observation) | {ACTION: action, "task": instruction})
            observation, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        if not info.get("is_success"):
            continue
        for frame in frames:
            dataset.add_frame(frame)
        dataset.save_episode()
        bar.update(1)
    bar.close()
    dataset.finalize()
    return dataset, tried
