"""Expert demonstrations of Mikasa-Robo's RememberColor-VLA tasks, and an offline check of every task.

python -m lerobot_policy_memoryvla.mikasa record --task RememberColor3-VLA-v0 --episodes 200 --root DIR
python -m lerobot_policy_memoryvla.mikasa check

Published comparisons must train on the official demonstrations (Mikasa-Robo's datasets on the hub,
converted to LeRobotDatasets by the project's RLDS-to-LeRobot converter, which writes the same feature
names as this recorder); this expert is for work without the hub.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from ..recording import image_feature, record_episodes
from .env_config import ACTION_NAMES, IMAGE_SIZE, STATE_NAMES, make_mikasa_env


def dataset_features(wrist_camera: bool = False, use_videos: bool = True) -> dict:
    """The dataset schema, with the keys of Mikasa-Robo's own LeRobot conversion."""
    cameras = ["top", "wrist"] if wrist_camera else ["top"]
    return {f"{OBS_IMAGES}.{name}": image_feature(IMAGE_SIZE, use_videos) for name in cameras} | {
        OBS_STATE: {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": STATE_NAMES},
        ACTION: {"dtype": "float32", "shape": (len(ACTION_NAMES),), "names": ACTION_NAMES},
    }


def record(
    task: str,
    episodes: int,
    root: str | Path,
    repo_id: str | None = None,
    seed: int = 0,
    wrist_camera: bool = False,
    use_videos: bool = True,
    progress: bool = True,
) -> tuple[LeRobotDataset, int]:
    """Record ``episodes`` successful expert episodes; returns the dataset and the episodes tried."""
    env = make_mikasa_env(task, wrist_camera=wrist_camera)
    try:
        return record_episodes(
            env,
            env.expert_action,
            env.task_description(),
            root,
            repo_id or f"local/{task.lower().replace('-', '_')}",
            dataset_features(wrist_camera, use_videos),
            "mikasa_robo",
            episodes,
            seed=seed,
            use_videos=use_videos,
            progress=progress,
        )
    finally:
        env.close()


def check_tasks(tasks: list[str] | None = None) -> dict[str, str]:
    """Try every task of the installed package (or ``tasks``) on this machine: make it, reset it, step it
    three times. Returns {task or module: "ok (N steps/s)" or why it cannot run}."""
    import numpy as np

    from .env_config import available_tasks
    from .tasks import load_task_modules

    failures = {} if tasks else load_task_modules().failures
    report = {f"{name}.py": f"cannot load: {why}" for name, why in failures.items()}
    for task in tasks or available_tasks():
        try:
            env = make_mikasa_env(task)
            env.reset(seed=0)
            start = time.perf_counter()
            for _ in range(3):
                env.step(np.zeros(len(ACTION_NAMES), dtype=np.float32))
            report[task] = f"ok ({3 / (time.perf_counter() - start):.1f} steps/s)"
            env.close()
        except Exception as error:  # report every task, whatever stops it
            report[task] = f"fails: {type(error).__name__}: {str(error).splitlines()[0][:200]}"
    return report


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lerobot_policy_memoryvla.mikasa")
    commands = parser.add_subparsers(dest="command", required=True)
    rec = commands.add_parser("record", help="record expert demonstrations as a LeRobotDataset")
    rec.add_argument("--task", default="RememberColor3-VLA-v0")
    rec.add_argument("--episodes", type=int, default=200)
    rec.add_argument("--root", required=True, help="dataset directory (must not exist)")
    rec.add_argument("--repo-id", default=None, help="dataset name (default local/<task>)")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--wrist-camera", action="store_true", help="also record observation.images.wrist")
    rec.add_argument("--no-videos", action="store_true", help="store PNG frames instead of videos")
    check = commands.add_parser("check", help="try every Mikasa-Robo task on this machine")
    check.add_argument("--json", default=None, help="also write the report to this file")
    check.add_argument(
        "--smoke", action="store_true", help="only RememberColor3-VLA-v0; exit 1 unless it runs"
    )
    args = parser.parse_args(argv)
    if args.command == "check":
        report = check_tasks(["RememberColor3-VLA-v0"] if args.smoke else None)
        for name, status in report.items():
            print(f"{name:34s} {status}")
        if args.smoke and not report["RememberColor3-VLA-v0"].startswith("ok"):
            raise SystemExit("Mikasa-Robo smoke test failed: " + report["RememberColor3-VLA-v0"])
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        return
    dataset, tried = record(
        args.task,
        args.episodes,
        args.root,
        repo_id=args.repo_id,
        seed=args.seed,
        wrist_camera=args.wrist_camera,
        use_videos=not args.no_videos,
    )
    print(
        f"Recorded {dataset.meta.total_episodes} episodes ({dataset.meta.total_frames} frames) to {args.root}; "
        f"expert success {dataset.meta.total_episodes}/{tried} = {100 * dataset.meta.total_episodes / tried:.1f}%"
    )
