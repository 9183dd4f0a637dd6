"""The main job (``make demo``): memory against no memory on a non-Markovian task, on the CPU.

1. record expert demonstrations of ShellGame as a LeRobotDataset (the memory-suite recorder);
2. ``lerobot-train --policy.type=memoryvla`` the tiny preset twice: with the PCMB (memory_type=both) and
   without it (memory_type=none and no burn-in, which only fills a bank; everything else identical);
3. ``lerobot-eval`` both checkpoints in the gymnasium env (``--env.type=memory_suite``) on three evaluation
   seeds, and the no-memory one also with the action ensemble and with whole chunks executed (chunks are
   memory too: with them it must still be at chance);
4. print a table (success with 95% Wilson intervals, chance) and save a bar plot;
5. inspect the memory checkpoint on one evaluation episode (``lerobot_policy_memoryvla.inspect_memory``):
   what each model call reads from the bank, saved beside the bar plot as ``attention_<task>.png``.

    python examples/memory_demo.py [--task ShellGame] [--steps N] [--burn-in N] [--output DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from dataclasses import replace
from pathlib import Path

from lerobot_policy_memoryvla.memory_suite import DEFAULTS, TASKS, make_memory_env
from lerobot_policy_memoryvla.memory_suite.experiment import (
    Clock,
    TrainSettings,
    check_no_chunk_leak,
    evaluate,
    inspect_memory,
    pooled,
    slug,
    suite_env_args,
    train,
)
from lerobot_policy_memoryvla.memory_suite.record import record

# memory_type of each variant; only the one with memory gets the burn-in.
VARIANTS = {"memory": "both", "no memory": "none"}
EVAL_SEEDS = (100_000, 200_000, 300_000)  # each: other episodes and other diffusion noise
ENSEMBLE_HORIZON = (
    5  # the longest action ensemble that the suite's delay keeps from averaging in cue-time chunks
)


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
            rate, (low, high) = row[key]["success"], row[key]["interval"]
            ax.bar(i + offset, rate, width, color=color, label=label if first else None)
            ax.errorbar(i + offset, rate, yerr=[[rate - low], [high - rate]], color="black", capsize=3)
            ax.text(i + offset, high + 2, f"{rate:.0f}%", ha="center", fontsize=9)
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
    ax.set_ylabel("success rate (%), 95% interval")
    ax.set_ylim(0, 115)
    ax.set_title(f"MemoryVLA (tiny), {rows[0]['memory']['episodes']} eval episodes each", fontsize=10)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def cell(result: dict) -> str:
    low, high = result["interval"]
    return f"{result['success']:.1f}% [{low:.1f}, {high:.1f}] (n={result['episodes']})"


def table(rows: list[dict]) -> str:
    lines = [
        "| task | with memory | without memory | without memory, action ensemble | without memory, "
        "n_action_steps = chunk | chance |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {cell(r['memory'])} | {cell(r['no memory'])} | {cell(r['no memory, ensemble'])} "
            f"| {cell(r['no memory, whole chunk'])} | {r['chance']:.1f}% |"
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
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--batch-size", type=int, default=defaults.batch_size)
    parser.add_argument("--lr", type=float, default=defaults.lr)
    parser.add_argument(
        "--burn-in", type=int, default=defaults.memory_burn_in, help="memory_burn_in of the memory run"
    )
    parser.add_argument("--eval-episodes", type=int, default=100, help="per evaluation seed")
    args = parser.parse_args()
    if args.output is None:
        args.output = Path("outputs/demo") / time.strftime("%Y-%m-%d_%H-%M-%S")
    if args.output.exists():
        raise SystemExit(f"{args.output} exists: remove it or choose another --output")
    settings = TrainSettings(
        steps=args.steps, batch_size=args.batch_size, lr=args.lr, memory_burn_in=args.burn_in
    )
    suite = DEFAULTS  # the recorder and every evaluation use the same suite settings
    check_no_chunk_leak(suite, settings.chunk_size, ENSEMBLE_HORIZON)

    clock = Clock()
    rows = []
    for task in args.task or ["ShellGame"]:
        dataset = args.output / f"data_{slug(task)}"
        clock.log(f"{task}: recording {args.episodes} expert episodes -> {dataset}")
        record(task, args.episodes, dataset, repo_id=f"local/{dataset.name}", settings=suite)
        row = {"task": task, "chance": 100 * make_memory_env(task).unwrapped.chance}
        for name, memory_type in VARIANTS.items():
            tag = f"{slug(task)}_{memory_type}"
            variant = replace(
                settings,
                memory_burn_in=settings.memory_burn_in if memory_type != "none" else 0,
                policy_overrides={**settings.policy_overrides, "memory_type": memory_type},
            )
            clock.log(
                f"{task}: lerobot-train memoryvla (tiny), memory_type={memory_type}, burn-in "
                f"{variant.memory_burn_in}, {settings.steps} steps"
            )
            checkpoint = train(dataset, args.output / f"train_{tag}", variant, clock)
            runs = []
            for seed in EVAL_SEEDS:
                clock.log(f"{task}: lerobot-eval {checkpoint} on {args.eval_episodes} episodes, seed {seed}")
                runs.append(
                    evaluate(
                        checkpoint,
                        task,
                        args.output / f"eval_{tag}_{seed}",
                        clock,
                        args.eval_episodes,
                        suite=suite,
                        seed=seed,
                    )
                )
            row[name] = {**pooled(runs), "checkpoint": str(checkpoint)}
        # Chunks and the ensemble are memory too: the no-memory policy must stay at chance with both.
        no_memory = row["no memory"]["checkpoint"]
        for name, overrides in (
            ("no memory, ensemble", {"action_ensemble": "true", "ensemble_horizon": str(ENSEMBLE_HORIZON)}),
            ("no memory, whole chunk", {"n_action_steps": str(settings.chunk_size)}),
        ):
            clock.log(f"{task}: lerobot-eval {no_memory} with {overrides}")
            out = args.output / f"eval_{slug(task)}_{slug(name)}"
            row[name] = pooled(
                [
                    evaluate(
                        no_memory,
                        task,
                        out,
                        clock,
                        args.eval_episodes,
                        suite=suite,
                        policy_overrides=overrides,
                    )
                ]
            )
        clock.log(f"{task}: inspecting the memory of {row['memory']['checkpoint']} on one episode")
        (episode,) = inspect_memory(
            Path(row["memory"]["checkpoint"]),
            suite_env_args(task, suite),
            args.output / f"inspect_{slug(task)}",
            clock,
            seed=EVAL_SEEDS[0],
        )
        row["inspected"] = str(episode)
        shutil.copy(episode / "attention.png", args.output / f"attention_{slug(task)}.png")
        rows.append(row)

    (args.output / "results.md").write_text(table(rows) + "\n")
    (args.output / "results.json").write_text(json.dumps(rows, indent=2))
    plot(rows, args.output / "results.png")
    print("\n" + table(rows) + "\n")
    for r in rows:
        memory_ok = r["memory"]["success"] >= 90
        chance_ok = all(abs(r[k]["success"] - r["chance"]) <= 15 for k in r if k.startswith("no memory"))
        print(
            f"{r['task']}: memory >= 90%: {'yes' if memory_ok else 'NO'}; every no-memory variant within 15 "
            f"points of chance: {'yes' if chance_ok else 'NO'}"
        )
        print(f"checkpoints:  {r['memory']['checkpoint']}\n              {r['no memory']['checkpoint']}")
    print(f"eval results: {args.output}/eval_*/eval_info.json")
    print(f"table: {args.output / 'results.md'}   plot: {args.output / 'results.png'}")
    for r in rows:
        print(
            f"memory inspected ({r['task']}): {r['inspected']} (attention map: attention_{slug(r['task'])}.png)"
        )
    print(f"total time: {clock.elapsed():.0f} s")


if __name__ == "__main__":
    main()
