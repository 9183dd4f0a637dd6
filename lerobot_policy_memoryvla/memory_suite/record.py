"""Record expert demonstrations of a memory-suite task as a LeRobotDataset that lerobot-train reads.

python -m lerobot_policy_memoryvla.memory_suite record --task ShellGame --episodes 200 --root DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGE, OBS_STATE

from ..recording import image_feature, record_episodes
from .env_config import make_memory_env
from .tasks import DEFAULTS, TASKS, SuiteSettings

ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
STATE_NAMES = ["x", "y", "z", "roll", "pitch", "yaw", "gripper_left", "gripper_right"]


def dataset_features(image_size: int, use_videos: bool = True) -> dict:
    """The dataset schema; the keys are those lerobot-eval produces from the env's observations."""
    return {
        OBS_IMAGE: image_feature(image_size, use_videos),
        OBS_STATE: {"dtype": "float32", "shape": (8,), "names": STATE_NAMES},
        ACTION: {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES},
    }


def record(
    task: str,
    episodes: int,
    root: str | Path,
    repo_id: str | None = None,
    seed: int = 0,
    settings: SuiteSettings = DEFAULTS,
    use_videos: bool = True,
    progress: bool = True,
) -> LeRobotDataset:
    """Record ``episodes`` successful expert episodes (seeds ``seed``, ``seed + 1``, ...; failed expert
    episodes are skipped, so the result is deterministic for a seed) with the suite ``settings``, which
    the env that evaluates the trained policy must use too."""
    env = make_memory_env(task, **settings.task_kwargs())
    expert = env.unwrapped
    dataset, _ = record_episodes(
        env,
        expert.expert_action,
        expert.task_description(),
        root,
        repo_id or f"local/memory_suite_{task.lower().replace('-', '_')}",
        dataset_features(settings.image_size, use_videos),
        "memory_suite",
        episodes,
        seed=seed,
        use_videos=use_videos,
        progress=progress,
    )
    env.close()
    return dataset


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lerobot_policy_memoryvla.memory_suite")
    commands = parser.add_subparsers(dest="command", required=True)
    rec = commands.add_parser("record", help="record expert demonstrations as a LeRobotDataset")
    rec.add_argument("--task", required=True, choices=sorted(TASKS))
    rec.add_argument("--episodes", type=int, default=200)
    rec.add_argument("--root", required=True, help="dataset directory (must not exist)")
    rec.add_argument("--repo-id", default=None, help="dataset name (default local/memory_suite_<task>)")
    rec.add_argument("--seed", type=int, default=0)
    for name, value in DEFAULTS.task_kwargs().items():
        rec.add_argument(f"--{name.replace('_', '-')}", type=int, default=value)
    rec.add_argument("--no-videos", action="store_true", help="store PNG frames instead of videos")
    args = parser.parse_args(argv)
    dataset = record(
        args.task,
        args.episodes,
        args.root,
        repo_id=args.repo_id,
        seed=args.seed,
        settings=SuiteSettings(**{name: getattr(args, name) for name in DEFAULTS.task_kwargs()}),
        use_videos=not args.no_videos,
    )
    print(
        f"Recorded {dataset.meta.total_episodes} episodes ({dataset.meta.total_frames} frames) to {args.root}"
    )
