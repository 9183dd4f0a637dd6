"""Expert demonstrations of Mikasa-Robo 1.0.0's ShellGameTouch and RememberColor3/5/9 tasks, and a check
of every task on this machine.

python -m lerobot_policy_memoryvla.envs.mikasa record --task ShellGameTouch-VLA-v0 --episodes 200 --root DIR
python -m lerobot_policy_memoryvla.envs.mikasa check [--json FILE]

Published comparisons must train on the official demonstrations (Mikasa-Robo's datasets on the hub,
converted to LeRobotDatasets by the project's RLDS-to-LeRobot converter, which writes the same feature
names as this recorder); this expert is for work without the hub.
"""

import argparse
import json
from pathlib import Path

from ..recording import record
from .env_config import MikasaEnv, check_tasks

SMOKE_TASK = "ShellGameTouch-VLA-v0"  # the paper's headline task; it needs the YCB mug too


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lerobot_policy_memoryvla.envs.mikasa")
    commands = parser.add_subparsers(dest="command", required=True)
    rec = commands.add_parser("record", help="record expert demonstrations as a LeRobotDataset")
    rec.add_argument("--task", default="ShellGameTouch-VLA-v0")
    rec.add_argument("--episodes", type=int, default=200)
    rec.add_argument("--root", required=True, help="dataset directory (must not exist)")
    rec.add_argument("--repo-id", default=None, help="dataset name (default local/mikasa_<task>)")
    rec.add_argument("--seed", type=int, default=0)
    rec.add_argument("--wrist-camera", action="store_true", help="also record observation.images.wrist")
    rec.add_argument("--no-videos", action="store_true", help="store PNG frames instead of videos")
    rec.add_argument(
        "--whole-episodes",
        action="store_true",
        help="record to the step limit (the holding still after success included), not to the first success",
    )
    rec.add_argument(
        "--action-noise",
        type=float,
        default=0.0,
        help="std of the noise added to the executed action, not the recorded one (DART); 0 = none",
    )
    check = commands.add_parser("check", help="try every Mikasa-Robo task on this machine")
    check.add_argument("--json", default=None, help="also write the report to this file")
    check.add_argument("--smoke", action="store_true", help=f"only {SMOKE_TASK}; exit 1 unless it runs")
    args = parser.parse_args(argv)
    if args.command == "check":
        report = check_tasks([SMOKE_TASK] if args.smoke else None)
        width = max(map(len, report))
        for name, status in report.items():
            print(f"{name:{width}s}  {status}")
        runs = sum(status.startswith("runs") for status in report.values())
        print(f"{runs} of {len(report)} tasks run here")
        if args.smoke and not report[SMOKE_TASK].startswith("runs"):
            raise SystemExit("Mikasa-Robo smoke test failed: " + report[SMOKE_TASK])
        if args.json:
            Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
        return
    env = MikasaEnv(task=args.task, wrist_camera=args.wrist_camera, end_on_success=not args.whole_episodes)
    dataset, tried = record(
        env,
        args.episodes,
        args.root,
        args.repo_id,
        args.seed,
        use_videos=not args.no_videos,
        action_noise=args.action_noise,
    )
    print(
        f"Recorded {dataset.meta.total_episodes} episodes ({dataset.meta.total_frames} frames) to {args.root}; "
        f"expert success {dataset.meta.total_episodes}/{tried} = {100 * dataset.meta.total_episodes / tried:.1f}%"
    )


if __name__ == "__main__":
    main()
