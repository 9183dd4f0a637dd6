"""The paper's memory ablations (its Table 5) on the CPU memory suite, through lerobot-train / lerobot-eval.

Each variant trains the tiny preset on the same recorded demonstrations and is evaluated on the same
unseen episodes; the table lists success rates side by side with the base configuration. Variants:
memory type (both / cognitive / perceptual / none), fusion (gate / add), consolidation (merge / fifo
with a bank shorter than the episode's model calls) and the timestep encoding (on / off).

    python benchmarks/ablations.py [--task ShellGame] [--steps 2000] [--output outputs/ablations]

Not part of CI (about 10 CPU-minutes per variant).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_policy_memoryvla.memory_suite import DEFAULTS, TASKS, make_memory_env
from lerobot_policy_memoryvla.memory_suite.experiment import (
    Clock,
    TrainSettings,
    check_no_chunk_leak,
    evaluate,
    slug,
    train,
    wilson_interval,
)
from lerobot_policy_memoryvla.memory_suite.record import record

# name -> policy overrides on top of the base (memory both, gate, merge, timestep encoding on).
VARIANTS: dict[str, dict[str, str]] = {
    "base (both, gate, merge, TE)": {},
    "memory: cognitive only": {"memory_type": "cognitive"},
    "memory: perceptual only": {"memory_type": "perceptual"},
    "memory: none": {"memory_type": "none", "memory_burn_in": "0"},  # a burn-in needs a bank
    "fusion: add": {"memory_fusion": "add"},
    "timestep encoding: off": {"memory_timestep_encoding": "false"},
    # An episode makes ~5 model calls, so at inference a bank of L=2 consolidates before the decision; in
    # training the burn-in (3 frames) and the window (3) overflow it and merge the same way.
    "L=2, consolidation: merge": {"memory_length": "2"},
    "L=2, consolidation: fifo": {"memory_length": "2", "memory_consolidation": "fifo"},
}


def main() -> None:
    defaults = TrainSettings()
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="ShellGame", choices=sorted(TASKS))
    parser.add_argument("--output", type=Path, default=Path("outputs/ablations"))
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--only", action="append", help="run only these variants (by name)")
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    check_no_chunk_leak(DEFAULTS, defaults.chunk_size)

    clock = Clock()
    dataset = args.output / f"data_{slug(args.task)}"
    if not dataset.exists():
        clock.log(f"recording {args.episodes} {args.task} episodes -> {dataset}")
        record(args.task, args.episodes, dataset, repo_id=f"local/{dataset.name}")
    results_path = args.output / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for name, overrides in VARIANTS.items():
        if (args.only and name not in args.only) or name in results:
            continue
        clock.log(f"{name}: training ({args.steps} steps)")
        settings = TrainSettings(
            steps=args.steps, policy_overrides={**defaults.policy_overrides, **overrides}
        )
        checkpoint = train(dataset, args.output / f"train_{slug(name)}", settings, clock)
        overall = evaluate(
            checkpoint,
            args.task,
            args.output / f"eval_{slug(name)}",
            clock,
            args.eval_episodes,
        )
        results[name] = {
            "overrides": overrides,
            "success": overall["pc_success"],
            "episodes": args.eval_episodes,
        }
        results_path.write_text(json.dumps(results, indent=2))  # resumable: finished variants are kept

    chance = 100 * make_memory_env(args.task).unwrapped.chance
    base = results.get("base (both, gate, merge, TE)", {}).get("success")
    lines = [
        f"{args.task}, {args.eval_episodes} evaluation episodes per variant, chance {chance:.1f}%",
        "",
        "| variant | success (95% interval) | vs base |",
        "|---|---|---|",
    ]
    for name, result in results.items():
        delta = "" if base is None else f"{result['success'] - base:+.1f}"
        low, high = wilson_interval(round(result["success"] * result["episodes"] / 100), result["episodes"])
        lines.append(f"| {name} | {result['success']:.1f}% [{low:.1f}, {high:.1f}] | {delta} |")
    table = "\n".join(lines)
    (args.output / "results.md").write_text(table + "\n")
    print("\n" + table)


if __name__ == "__main__":
    main()
