"""Training banks that consolidate: history windows alone against a burn-in, with a bank shorter than the
episode's model calls.

ShellGame with a delay of 12 steps (cue 4 steps: the choice starts at step 16; the model is called every 4
steps, about 8 calls per episode) and a bank of L=2 entries, so at inference the bank has merged the cue
with the delay frames' entries before the decision (the merge keeps the cue: the delay frames are alike).
Both variants train the tiny preset with windows of 2 frames 4 steps apart, the same steps and batch:

* "window only": the bank is rebuilt from the window alone, which reaches 4 steps back: no choice frame
  ever reads the cue, and no delay frame that reads it has a chunk (8 actions) reaching the choice. The
  bank never overflows either: training can teach neither retrieving the cue nor reading a merged bank.
* "burn-in": 4 older frames at the same stride (``memory_burn_in=4``) first fill the bank without
  gradients: it reaches 20 steps back, to the cue from the first choice steps, and overflows and merges
  as at inference.

Each checkpoint is evaluated through lerobot-eval on two evaluation seeds (200 episodes); the table gives
success with 95% Wilson intervals and the training time of each.

    python benchmarks/burn_in.py [--steps 3000] [--output outputs/burn_in]

Not part of CI (several CPU-minutes of training per variant on a 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lerobot_policy_memoryvla.memory_suite import SuiteSettings, make_memory_env
from lerobot_policy_memoryvla.memory_suite.experiment import (
    Clock,
    TrainSettings,
    check_no_chunk_leak,
    evaluate,
    pooled,
    train,
)
from lerobot_policy_memoryvla.memory_suite.record import record

TASK = "ShellGame"
SUITE = SuiteSettings(delay_steps=12)
WINDOW = 2
BANK = {"memory_length": "2"}
VARIANTS: dict[str, dict[str, str]] = {
    "window only": {**BANK, "memory_burn_in": "0"},
    "burn-in (4 frames)": {**BANK, "memory_burn_in": "4"},
}
EVAL_SEEDS = (100_000, 200_000)


def main() -> None:
    defaults = TrainSettings(memory_window=WINDOW)
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--output", type=Path, default=Path("outputs/burn_in"))
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--steps", type=int, default=defaults.steps)
    parser.add_argument("--eval-episodes", type=int, default=100, help="per evaluation seed")
    args = parser.parse_args()
    args.output.mkdir(parents=True, exist_ok=True)
    check_no_chunk_leak(SUITE, defaults.chunk_size)

    clock = Clock()
    dataset = args.output / "data_shellgame"
    if not dataset.exists():
        clock.log(f"recording {args.episodes} {TASK} episodes (delay {SUITE.delay_steps}) -> {dataset}")
        record(TASK, args.episodes, dataset, repo_id=f"local/{dataset.name}", settings=SUITE)
    results_path = args.output / "results.json"
    results = json.loads(results_path.read_text()) if results_path.exists() else {}
    for name, overrides in VARIANTS.items():
        if name in results:  # resumable: finished variants are kept
            continue
        tag = name.split(" ")[0].replace("-", "_")
        settings = TrainSettings(
            memory_window=WINDOW,
            steps=args.steps,
            policy_overrides={**defaults.policy_overrides, **overrides},
        )
        clock.log(f"{name}: training ({args.steps} steps, {overrides})")
        started = time.time()
        checkpoint = train(dataset, args.output / f"train_{tag}", settings, clock)
        train_s = time.time() - started
        runs = [
            evaluate(
                checkpoint,
                TASK,
                args.output / f"eval_{tag}_{seed}",
                clock,
                args.eval_episodes,
                suite=SUITE,
                seed=seed,
            )
            for seed in EVAL_SEEDS
        ]
        results[name] = {"overrides": overrides, **pooled(runs), "train_seconds": round(train_s)}
        results_path.write_text(json.dumps(results, indent=2))

    chance = 100 * make_memory_env(TASK).unwrapped.chance
    lines = [
        f"{TASK}, cue {SUITE.cue_steps} + delay {SUITE.delay_steps} steps, memory_length 2, window {WINDOW} x stride 4, "
        f"{args.steps} steps of batch {defaults.batch_size}; chance {chance:.1f}%",
        "",
        "| training | success (95% interval) | episodes | training time |",
        "|---|---|---|---|",
    ]
    for name, r in results.items():
        low, high = r["interval"]
        lines.append(
            f"| {name} | {r['success']:.1f}% [{low:.1f}, {high:.1f}] | {r['episodes']} | {r['train_seconds']} s |"
        )
    table = "\n".join(lines)
    (args.output / "results.md").write_text(table + "\n")
    print("\n" + table)


if __name__ == "__main__":
    main()
