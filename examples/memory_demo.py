"""The main job (``make demo``): memory against no memory on a non-Markovian task, on the CPU.

1. record expert demonstrations of ShellGame as a LeRobotDataset (the memory-suite recorder);
2. ``lerobot-train --policy.type=memoryvla`` the tiny preset twice: with the PCMB (memory_type=both) and
   without it (memory_type=none, everything else identical);
3. ``lerobot-eval`` both checkpoints in the gymnasium env (``--env.type=memory_suite``);
4. print a table (task, episodes, success with / without memory, chance) and save a bar plot.

    python examples/memory_demo.py [--task ShellGame] [--steps 1500] [--output DIR]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lerobot_policy_memoryvla.memory_suite import TASKS, make_memory_env
from lerobot_policy_memoryvla.memory_suite.experiment import Clock, TrainSettings, evaluate, slug, train
from lerobot_policy_memoryvla.memory_suite.record import record

VARIANTS = {"memory": "both", "no memory": "none"}


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3.0 + 1.6 * len(rows), 3.8))
    width = 0.3
    for i, row in enumerate(rows):
        first = i == 0
        bars = (
            (-width / 2, "memory", "tab:blue", "with memory (PCMB)"),
            (width / 2, "no memory", "tab:gray", "without memory"),
        )
        for offset, key, color, label in bars:
            ax.bar(i + offset, row[key], width, color=color, label=label if first else None)
            ax.text(i + offset, row[key] + 1.5, f"{row[key]:.0f}%", ha="center", fontsize=9)
        ax.hlines(
            row["chance"],
            i - width,
            i + width,
            colors="black",
            linestyles="--",
            label="chance" if first else None,
        )
    ax.set_xticks(range(len(rows)), [r["task"] for r in rows])
    ax.set_xlim(-0.7, len(rows) - 0.3)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 110)
    ax.set_title(f"MemoryVLA (tiny), {rows[0]['episodes']} eval episodes", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def table(rows: list[dict]) -> str:
    lines = [
        "| task | episodes | success with memory | success without memory | chance |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {r['episodes']} | {r['memory']:.1f}% | {r['no memory']:.1f}% | {r['chance']:.1f}% |"
        )
    return "\n".join(lines)


def main() -> None:
    defaults = TrainSettings()
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", action="append", choices=sorted(TASKS), help="task(s); default ShellGame")
    parser.add_argument(
        "--output", type=Path, help="output folder (must not exist); default outputs/demo/<date>_<time>"
    )
    parser.add_argument("--episodes", type=int, default=200, help="recorded demonstrations per task")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument("--eval-episodes", type=int, default=100)
    args = parser.parse_args()
    if args.output is None:
        args.output = Path("outputs/demo") / time.strftime("%Y-%m-%d_%H-%M-%S")
    if args.output.exists():
        raise SystemExit(f"{args.output} exists: remove it or choose another --output")
    settings = TrainSettings(steps=args.steps, batch_size=args.batch_size, lr=args.lr)

    clock = Clock()
    rows = []
    for task in args.task or ["ShellGame"]:
        dataset = args.output / f"data_{slug(task)}"
        clock.log(f"{task}: recording {args.episodes} expert episodes -> {dataset}")
        record(task, args.episodes, dataset, repo_id=f"local/{dataset.name}", image_size=args.image_size)
        row = {
            "task": task,
            "episodes": args.eval_episodes,
            "chance": 100 * make_memory_env(task).unwrapped.chance,
        }
        for name, memory_type in VARIANTS.items():
            tag = f"{slug(task)}_{memory_type}"
            overrides = {**settings.policy_overrides, "memory_type": memory_type}
            variant = TrainSettings(**{**vars(settings), "policy_overrides": overrides})
            clock.log(
                f"{task}: lerobot-train memoryvla (tiny), memory_type={memory_type}, {settings.steps} steps"
            )
            checkpoint = train(dataset, args.output / f"train_{tag}", variant, clock)
            clock.log(f"{task}: lerobot-eval {checkpoint} on {args.eval_episodes} episodes")
            overall = evaluate(
                checkpoint,
                task,
                args.output / f"eval_{tag}",
                clock,
                args.eval_episodes,
                image_size=args.image_size,
            )
            row[name] = overall["pc_success"]
            row[f"{name} checkpoint"] = str(checkpoint)
        rows.append(row)

    (args.output / "results.md").write_text(table(rows) + "\n")
    (args.output / "results.json").write_text(json.dumps(rows, indent=2))
    plot(rows, args.output / "results.png")
    print("\n" + table(rows) + "\n")
    for r in rows:
        print(f"checkpoints:  {r['memory checkpoint']}\n              {r['no memory checkpoint']}")
    print(f"eval results: {args.output}/eval_*/eval_info.json")
    print(f"table: {args.output / 'results.md'}   plot: {args.output / 'results.png'}")
    print(f"total time: {clock.elapsed():.0f} s")


if __name__ == "__main__":
    main()
