"""Record expert demonstrations of a memory-suite task as a LeRobotDataset that lerobot-train reads.

python -m lerobot_policy_memoryvla.envs.memory_suite record --task ShellGame --episodes 200 --root DIR
"""

import argparse

from ..recording import record
from .env_config import MemorySuiteEnv
from .tasks import DEFAULTS, TASKS


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lerobot_policy_memoryvla.envs.memory_suite")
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
    env = MemorySuiteEnv(task=args.task, **{name: getattr(args, name) for name in DEFAULTS.task_kwargs()})
    dataset, _ = record(env, args.episodes, args.root, args.repo_id, args.seed, use_videos=not args.no_videos)
    print(
        f"Recorded {dataset.meta.total_episodes} episodes ({dataset.meta.total_frames} frames) to {args.root}"
    )


if __name__ == "__main__":
    main()
