"""The main job (``make demo``): memory against no memory on a non-Markovian task, on the CPU.

1. record expert demonstrations of ShellGame as a LeRobotDataset (the memory-suite recorder);
2. ``lerobot-train --policy.type=memoryvla`` the tiny preset twice, at the same time (one torch thread
   each): with the PCMB (memory_type=both) and without it (memory_type=none and no burn-in, which only
   fills a bank; everything else identical);
3. ``lerobot-eval`` both checkpoints in the gymnasium env (``--env.type=memory_suite``) on three evaluation
   seeds, and the no-memory one also with the action ensemble and with whole chunks executed (chunks are
   memory too: with them it must still be at chance);
4. print a table (success with 95% Wilson intervals, chance) and save a bar plot;
5. inspect the memory checkpoint on one evaluation episode (``lerobot_policy_memoryvla.inspect_memory``):
   what each model call reads from the bank, saved beside the bar plot as ``attention_<task>.png``.

    python -m examples.memory_demo [--task ShellGame] [--steps N] [--burn-in N] [--output DIR]   # from the repository root
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from benchmarks.study import (
    Clock,
    TrainSettings,
    bar_plot,
    evaluate,
    inspect_memory,
    interval_cell,
    pooled,
    slug,
    train,
)
from lerobot_policy_memoryvla.envs import MemorySuiteEnv, make_memory_env, record
from lerobot_policy_memoryvla.envs.memory_suite import TASKS, check_no_chunk_leak

# memory_type of each variant (TrainSettings.with_memory_type: the burn-in only where there is a bank).
VARIANTS = {"memory": "both", "no memory": "none"}
EVAL_SEEDS = (100_000, 200_000, 300_000)  # each: other episodes and other diffusion noise
ENSEMBLE_HORIZON = (
    5  # the longest action ensemble that the suite's delay keeps from averaging in cue-time chunks
)


def plot(rows: list[dict], path: Path) -> None:
    groups = {r["task"]: {"with memory (PCMB)": r["memory"], "without memory": r["no memory"]} for r in rows}
    title = f"MemoryVLA (tiny), {rows[0]['memory']['episodes']} eval episodes each"
    bar_plot(groups, {r["task"]: r["chance"] for r in rows}, path, title)


def table(rows: list[dict]) -> str:
    lines = [
        "| task | with memory | without memory | without memory, action ensemble | without memory, "
        "n_action_steps = chunk | chance |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['task']} | {interval_cell(r['memory'])} | {interval_cell(r['no memory'])} | {interval_cell(r['no memory, ensemble'])} "
            f"| {interval_cell(r['no memory, whole chunk'])} | {r['chance']:.1f}% |"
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
    parser.add_argument(
        "--eval-seeds",
        type=int,
        default=len(EVAL_SEEDS),
        choices=range(1, len(EVAL_SEEDS) + 1),
        help=f"how many of the evaluation seeds {EVAL_SEEDS} (the first ones)",
    )
    args = parser.parse_args()
    if args.output is None:
        args.output = Path("outputs/demo") / time.strftime("%Y-%m-%d_%H-%M-%S")
    if args.output.exists():
        raise SystemExit(f"{args.output} exists: remove it or choose another --output")
    settings = TrainSettings(
        steps=args.steps, batch_size=args.batch_size, lr=args.lr, memory_burn_in=args.burn_in, threads=1
    )
    check_no_chunk_leak(MemorySuiteEnv().settings, settings.chunk_size, ENSEMBLE_HORIZON)

    clock = Clock()
    phases: dict[str, float] = {}
    rows = []
    for task in args.task or ["ShellGame"]:
        env = MemorySuiteEnv(task=task)  # the recorder and every evaluation use the same env settings
        dataset = args.output / f"data_{slug(task)}"
        clock.log(f"{task}: recording {args.episodes} expert episodes -> {dataset}")
        started = clock.elapsed()
        record(env, args.episodes, dataset, repo_id=f"local/{dataset.name}")
        phases[f"{task}: recording"] = clock.elapsed() - started
        row = {"task": task, "chance": 100 * make_memory_env(task).unwrapped.chance}

        def variant(name: str, memory_type: str, env=env, task=task, dataset=dataset) -> dict:
            """Train one variant and evaluate it on every seed (the no-memory one also with the action
            ensemble and with whole chunks: chunks and the ensemble are memory too, it must stay at chance
            with both)."""
            tag = f"{slug(task)}_{memory_type}"
            trained = settings.with_memory_type(memory_type)
            clock.log(
                f"{task}: lerobot-train memoryvla (tiny), memory_type={memory_type}, burn-in "
                f"{trained.memory_burn_in or 0}, {settings.steps} steps"
            )
            started = clock.elapsed()
            checkpoint = train(dataset, args.output / f"train_{tag}", trained, clock)
            phases[f"{task}: training, {name}"] = clock.elapsed() - started
            started = clock.elapsed()
            results = {
                name: {
                    **pooled(
                        [
                            evaluate(
                                checkpoint,
                                env,
                                args.output / f"eval_{tag}_{seed}",
                                clock,
                                args.eval_episodes,
                                seed=seed,
                                threads=1,
                            )
                            for seed in EVAL_SEEDS[: args.eval_seeds]
                        ]
                    ),
                    "checkpoint": str(checkpoint),
                }
            }
            if memory_type == "none":
                for extra, overrides in (
                    (
                        "no memory, ensemble",
                        {"action_ensemble": "true", "ensemble_horizon": str(ENSEMBLE_HORIZON)},
                    ),
                    ("no memory, whole chunk", {"n_action_steps": str(settings.chunk_size)}),
                ):
                    out = args.output / f"eval_{slug(task)}_{slug(extra)}"
                    results[extra] = pooled(
                        [
                            evaluate(
                                checkpoint,
                                env,
                                out,
                                clock,
                                args.eval_episodes,
                                policy_overrides=overrides,
                                threads=1,
                            )
                        ]
                    )
            phases[f"{task}: evaluations, {name}"] = clock.elapsed() - started
            return results

        # The two variants train and evaluate at the same time, one torch thread each (threads=1): on two
        # cores that is 1.7x faster than one after the other with both threads each. (Two runs of two
        # threads each on two cores are far slower than either: their threads spin against each other.)
        with ThreadPoolExecutor(len(VARIANTS)) as pool:
            jobs = [pool.submit(variant, name, memory_type) for name, memory_type in VARIANTS.items()]
            for job in jobs:
                row.update(job.result())
        clock.log(f"{task}: inspecting the memory of {row['memory']['checkpoint']} on one episode")
        started = clock.elapsed()
        (episode,) = inspect_memory(
            Path(row["memory"]["checkpoint"]),
            env,
            args.output / f"inspect_{slug(task)}",
            clock,
            seed=EVAL_SEEDS[0],
        )
        phases[f"{task}: memory inspection"] = clock.elapsed() - started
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
    print(
        "phases (s; the two variants' training and evaluations overlap): "
        + ", ".join(f"{name} {seconds:.0f}" for name, seconds in phases.items())
    )
    print(f"total time: {clock.elapsed():.0f} s")


if __name__ == "__main__":
    main()
