"""Mikasa-Robo RememberColor: MemoryVLA with memory against the same model without, through the LeRobot CLIs.

For each task: record the scripted expert's demonstrations (``python -m lerobot_policy_memoryvla.envs.mikasa
record``), lerobot-train the ``cpu`` preset with ``memory_type=both`` (history windows with a burn-in that
reaches back to the cue) and ``none`` (no burn-in, which it cannot use), then lerobot-eval each checkpoint
in ``--env.type=mikasa`` from the benchmark's evaluation seed. Prints a table with 95% Wilson intervals,
chance and the failure breakdown (success / reached the right cube without stopping there / reached a wrong
cube first / reached no cube) and how often the first cube reached was the target. Each checkpoint is
also evaluated on the first recorded seeds (``--training-seed-episodes``): a policy that picks the target
there far more often than on the evaluation seeds has memorised the demonstrations' layouts instead of
remembering the cue. Writes results/memory_vs_none.{json,md,png}. Resumable: a dataset, checkpoint or
evaluation already in ``--output`` is reused.

    python -m benchmarks.mikasa.memory_vs_none [--tasks RememberColor3-VLA-v0,...] [--steps N] [--output outputs/mikasa]

Needs ``make mikasa``. Not part of CI: about 45 minutes of training per variant on a 2-core CPU.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

from benchmarks.harness import study_parser
from lerobot_policy_memoryvla.envs import MikasaEnv
from lerobot_policy_memoryvla.envs.mikasa.env_config import OUTCOMES
from lerobot_policy_memoryvla.experiment import Clock, Study, TrainSettings, bar_plot, evaluate, pooled

EVAL_SEED = 4242424242  # the evaluation seed of the Mikasa-Robo benchmark's protocol
RECORD_SEED = 0  # the first seed of the recorded demonstrations
# name -> (memory_type, policy overrides); the last one is not the authors' training (memory_entry_gradient)
VARIANTS = {
    "memory": ("both", {}),
    "no memory": ("none", {}),
    "memory + entry gradient": ("both", {"memory_entry_gradient": "true"}),
}
# The cpu preset at the memory demo's settings: a call every 4 steps, chunks of 8, windows of 3 frames 4
# steps apart and a burn-in of 3 more (the whole 25-step episode), lr 1e-3, no augmentation.
SETTINGS = TrainSettings(preset="cpu", steps=3000)


def chance(task: str) -> float:
    return 100 / int("".join(c for c in task.split("-")[0] if c.isdigit()))


def main() -> None:
    parser = study_parser(__file__, __doc__, "outputs/mikasa", SETTINGS.steps)
    parser.add_argument("--tasks", default="RememberColor3-VLA-v0")
    parser.add_argument(
        "--training-seed-episodes",
        type=int,
        default=30,
        help="also evaluate on the first N recorded seeds (the demonstrations' own layouts); 0 = skip",
    )
    parser.add_argument(
        "--variants", default="memory,no memory", help=f"comma-separated, of {list(VARIANTS)}"
    )
    parser.add_argument("--name", default="memory_vs_none", help="results/<name>.{json,md,png}")
    args = parser.parse_args()
    study = Study(args.output, args.results, args.name)
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        dataset = study.dataset(MikasaEnv(task=task), args.episodes, seed=RECORD_SEED)
        for name in [v.strip() for v in args.variants.split(",")]:
            memory_type, overrides = VARIANTS[name]
            settings = replace(
                SETTINGS, steps=args.steps, policy_overrides={**SETTINGS.policy_overrides, **overrides}
            ).with_memory_type(memory_type)

            def run(task=task, name=name, settings=settings, dataset=dataset) -> dict:
                checkpoint = study.checkpoint(dataset, f"{task} {name}", settings)
                tag = checkpoint.parents[2].name.removeprefix("train_")
                row = evaluate_outcomes(
                    checkpoint, task, args.output / f"eval_{tag}", args.eval_episodes, EVAL_SEED, study.clock
                )
                if args.training_seed_episodes:  # the recorded seeds: how much of the choice is memorised
                    row["training seeds"] = evaluate_outcomes(
                        checkpoint,
                        task,
                        args.output / f"eval_{tag}_training_seeds",
                        args.training_seed_episodes,
                        RECORD_SEED,
                        study.clock,
                    )
                # a reused checkpoint may come from a run with other --steps: read what it was trained for
                row["train_steps"] = json.loads((checkpoint / "train_config.json").read_text())["steps"]
                return row

            study.variant(task, name, run=run)
    tasks = {task: row for task, row in study.results.items() if task != "experts"}
    groups = {task: {name: row[name] for name in VARIANTS if name in row} for task, row in tasks.items()}
    study.publish(table(tasks), lambda path: bar_plot(groups, {task: chance(task) for task in tasks}, path))


def evaluate_outcomes(
    checkpoint: Path, task: str, output: Path, episodes: int, seed: int, clock: Clock
) -> dict:
    """lerobot-eval of ``checkpoint`` on ``episodes`` episodes from ``seed`` (reused when already there):
    success with its interval, the outcome shares, and how often the first cube reached was the target."""
    outcome_log = output.parent / f"{output.name}_outcomes.jsonl"
    if not (output / "eval_info.json").exists():
        clock.log(f"{task}: evaluating {checkpoint.parents[2].name} on {episodes} episodes from seed {seed}")
        outcome_log.unlink(missing_ok=True)
        env = MikasaEnv(task=task, outcome_log=str(outcome_log))
        evaluate(checkpoint, env, output, clock, episodes, seed=seed)
    overall = json.loads((output / "eval_info.json").read_text())["overall"]
    outcomes = Counter(json.loads(line)["outcome"] for line in outcome_log.read_text().splitlines())
    reached = outcomes["success"] + outcomes["right cube"] + outcomes["wrong cube"]
    return {
        **pooled([overall]),
        "outcomes": {key: 100 * outcomes[key] / overall["n_episodes"] for key in OUTCOMES},
        "right of reached": 100 * (reached - outcomes["wrong cube"]) / max(reached, 1),
    }


def table(results: dict) -> str:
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
    return "\n".join(lines)


if __name__ == "__main__":
    main()
