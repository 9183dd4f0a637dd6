"""Mikasa-Robo RememberColor: MemoryVLA with memory against the same model without, through the LeRobot CLIs.

For each task: record the scripted expert's demonstrations (``python -m lerobot_policy_memoryvla.mikasa
record``), lerobot-train the ``cpu`` preset with ``memory_type=both`` (history windows with a burn-in that
reaches back to the cue) and ``none`` (no burn-in, which it cannot use), then lerobot-eval each checkpoint
in ``--env.type=mikasa`` from the benchmark's evaluation seed. Prints a table with 95% Wilson intervals,
chance and the failure breakdown (success / reached the right cube without stopping there / reached a wrong
cube first / reached no cube) and how often the first cube reached was the target. Each checkpoint is
also evaluated on the first recorded seeds (``--training-seed-episodes``): a policy that picks the target
there far more often than on the evaluation seeds has memorised the demonstrations' layouts instead of
remembering the cue. Writes results.json, results.md and a bar plot. Resumable: a dataset, checkpoint or
evaluation already in ``--output`` is reused.

    python benchmarks/mikasa.py [--tasks RememberColor3-VLA-v0,...] [--steps N] [--output outputs/mikasa]

Needs ``make mikasa``. Not part of CI: about 45 minutes of training per variant on a 2-core CPU.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

from lerobot_policy_memoryvla.memory_suite.experiment import (
    Clock,
    TrainSettings,
    evaluate_env,
    pooled,
    train,
)
from lerobot_policy_memoryvla.mikasa.env_config import OUTCOMES
from lerobot_policy_memoryvla.mikasa.record import record

EVAL_SEED = 4242424242  # the evaluation seed of the Mikasa-Robo benchmark's protocol
RECORD_SEED = 0  # the first seed of the recorded demonstrations
# name -> (run tag, policy overrides); the last one is not the authors' training (memory_entry_gradient)
VARIANTS = {
    "memory": ("both", {"memory_type": "both"}),
    "no memory": ("none", {"memory_type": "none"}),
    "memory + entry gradient": (
        "both_entry_gradient",
        {"memory_type": "both", "memory_entry_gradient": "true"},
    ),
}
# The cpu preset at the memory demo's settings: a call every 4 steps, chunks of 8, windows of 3 frames 4
# steps apart and a burn-in of 3 more (the whole 25-step episode), lr 1e-3, no augmentation.
SETTINGS = TrainSettings(preset="cpu", steps=3000)


def chance(task: str) -> float:
    return 100 / int("".join(c for c in task.split("-")[0] if c.isdigit()))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", default="RememberColor3-VLA-v0")
    parser.add_argument("--output", type=Path, default=Path("outputs/mikasa"))
    parser.add_argument("--episodes", type=int, default=200, help="expert demonstrations per task")
    parser.add_argument("--steps", type=int, default=SETTINGS.steps)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument(
        "--training-seed-episodes",
        type=int,
        default=30,
        help="also evaluate on the first N recorded seeds (the demonstrations' own layouts); 0 = skip",
    )
    parser.add_argument(
        "--variants", default="memory,no memory", help=f"comma-separated, of {list(VARIANTS)}"
    )
    args = parser.parse_args()
    clock = Clock()
    args.output.mkdir(parents=True, exist_ok=True)
    results_path = args.output / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        slug = task.lower().replace("-", "_")
        dataset = args.output / f"{slug}_data"
        if not (dataset / "meta" / "info.json").exists():
            clock.log(f"{task}: recording {args.episodes} expert episodes")
            _, tried = record(task, args.episodes, dataset, repo_id=f"local/{dataset.name}", seed=RECORD_SEED)
            results.setdefault(task, {})["expert"] = {"episodes": args.episodes, "tried": tried}
        for name in [v.strip() for v in args.variants.split(",")]:
            tag, overrides = VARIANTS[name]
            settings = replace(
                SETTINGS,
                steps=args.steps,
                memory_burn_in=SETTINGS.memory_burn_in if overrides["memory_type"] != "none" else 0,
                policy_overrides={**SETTINGS.policy_overrides, **overrides},
            )
            run = args.output / f"train_{slug}_{tag}"
            checkpoint = run / "checkpoints" / "last" / "pretrained_model"
            if not checkpoint.exists():
                clock.log(f"{task}: training '{name}' ({settings.steps} steps)")
                train(dataset, run, settings, clock)
            row = evaluate(
                checkpoint, task, args.output / f"eval_{slug}_{tag}", args.eval_episodes, EVAL_SEED, clock
            )
            if args.training_seed_episodes:  # the recorded seeds: how much of the choice is memorised
                row["training seeds"] = evaluate(
                    checkpoint,
                    task,
                    args.output / f"eval_{slug}_{tag}_training_seeds",
                    args.training_seed_episodes,
                    RECORD_SEED,
                    clock,
                )
            # a reused checkpoint may come from a run with other --steps: read what it was trained for
            row["train_steps"] = json.loads((checkpoint / "train_config.json").read_text())["steps"]
            results.setdefault(task, {})[name] = row
            results_path.write_text(json.dumps(results, indent=2))
    report(results, args.output)


def evaluate(checkpoint: Path, task: str, output: Path, episodes: int, seed: int, clock: Clock) -> dict:
    """lerobot-eval of ``checkpoint`` on ``episodes`` episodes from ``seed`` (reused when already there):
    success with its interval, the outcome shares, and how often the first cube reached was the target."""
    outcome_log = output.parent / f"{output.name}_outcomes.jsonl"
    if not (output / "eval_info.json").exists():
        clock.log(f"{task}: evaluating {checkpoint.parents[2].name} on {episodes} episodes from seed {seed}")
        outcome_log.unlink(missing_ok=True)
        env_args = ["--env.type=mikasa", f"--env.task={task}", f"--env.outcome_log={outcome_log}"]
        evaluate_env(checkpoint, env_args, output, clock, episodes, seed=seed)
    overall = json.loads((output / "eval_info.json").read_text())["overall"]
    outcomes = Counter(json.loads(line)["outcome"] for line in outcome_log.read_text().splitlines())
    reached = outcomes["success"] + outcomes["right cube"] + outcomes["wrong cube"]
    return {
        **pooled([overall]),
        "outcomes": {key: 100 * outcomes[key] / overall["n_episodes"] for key in OUTCOMES},
        "right of reached": 100 * (reached - outcomes["wrong cube"]) / max(reached, 1),
    }


def report(results: dict, output: Path) -> None:
    lines = [
        "| task | variant | success (95% interval) | episodes | right cube, not held | wrong cube | no cube "
        "| target of the cubes reached | chance | training seeds: success, target of reached |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for task, row in results.items():
        for name in VARIANTS:
            if name not in row:
                continue
            r, o = row[name], row[name]["outcomes"]
            low, high = r["interval"]
            seen = r.get("training seeds")
            memorised = (
                f"{seen['success']:.0f}%, {seen['right of reached']:.0f}% ({seen['episodes']} episodes)"
                if seen
                else "-"
            )
            lines.append(
                f"| {task} | {name} | {r['success']:.1f}% [{low:.1f}, {high:.1f}] | {r['episodes']} | "
                f"{o['right cube']:.1f}% | {o['wrong cube']:.1f}% | {o['no cube']:.1f}% | "
                f"{r.get('right of reached', float('nan')):.0f}% | {chance(task):.1f}% | {memorised} |"
            )
    table = "\n".join(lines)
    (output / "results.md").write_text(table + "\n")
    print("\n" + table)
    plot(results, output / "results.png")


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(results)
    names = [name for name in VARIANTS if any(name in results[task] for task in tasks)]
    width = 0.8 / len(names)
    fig, ax = plt.subplots(figsize=(1.8 + 2.2 * len(tasks), 3.2))
    for i, name in enumerate(names):
        xs, ys, errors = [], [], [[], []]
        for j, task in enumerate(tasks):
            if name in results[task]:
                r = results[task][name]
                xs.append(j + (i - (len(names) - 1) / 2) * width)
                ys.append(r["success"])
                errors[0].append(r["success"] - r["interval"][0])
                errors[1].append(r["interval"][1] - r["success"])
        ax.bar(xs, ys, width=width, yerr=errors, capsize=4, label=name)
    for j, task in enumerate(tasks):
        ax.hlines(
            chance(task),
            j - 0.4,
            j + 0.4,
            colors="k",
            linestyles="dashed",
            label="chance" if j == 0 else None,
        )
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


if __name__ == "__main__":
    main()
