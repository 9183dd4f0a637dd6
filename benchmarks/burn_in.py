"""Training banks that consolidate: history windows alone against a burn-in, with a bank shorter than the
model calls made before the decision.

ShellGame with the suite's defaults (cue 4 steps, delay 4: the choice starts at step 8), the model called
every 2 steps (``n_action_steps=2``, so 4 calls before the decision) and a bank of L=2 entries: at inference
the bank has overflowed and merged twice when the decision is made (the merge takes the most similar
adjacent pair: two identical cue frames or two identical delay frames, so the cue survives, averaged).
Both variants train the tiny preset with windows of 2 frames 2 steps apart, the same steps and batch:

* "window only": the bank is rebuilt from the window alone (one entry, 2 steps back): a decision frame is
  never supervised with the cue in memory, and no bank it reads has ever merged.
* "burn-in": 4 older frames at the same stride (``memory_burn_in=4``) first fill the bank without
  gradients: it reaches 10 steps back, to the cue from the decision frames, and overflows and merges as at
  inference.

The cue frames' own chunks (8 actions) reach into the choice, so both can learn to encode the ball.
Each checkpoint is evaluated through lerobot-eval on two evaluation seeds (200 episodes); the table gives
success with 95% Wilson intervals and the training time of each.

    python benchmarks/burn_in.py [--steps N] [--output outputs/burn_in]

Not part of CI (several CPU-minutes of training per variant on a 2-core machine).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from lerobot_policy_memoryvla.memory_suite import DEFAULTS, make_memory_env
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
SUITE = DEFAULTS
WINDOW, CALL_EVERY, BANK = 2, 2, 2  # memory_window, n_action_steps (= memory_stride), memory_length
VARIANTS = {"window only": 0, "burn-in (4 frames)": 4}  # name -> memory_burn_in
EVAL_SEEDS = (100_000, 200_000)


def main() -> None:
    defaults = TrainSettings(memory_window=WINDOW, n_action_steps=CALL_EVERY)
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
    for name, burn_in in VARIANTS.items():
        if name in results:  # resumable: finished variants are kept
            continue
        tag = name.split(" ")[0].replace("-", "_")
        settings = replace(
            defaults,
            steps=args.steps,
            memory_burn_in=burn_in,
            policy_overrides={**defaults.policy_overrides, "memory_length": str(BANK)},
        )
        clock.log(f"{name}: training ({args.steps} steps, memory_burn_in={burn_in})")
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
        results[name] = {"memory_burn_in": burn_in, **pooled(runs), "train_seconds": round(train_s)}
        results_path.write_text(json.dumps(results, indent=2))

    chance = 100 * make_memory_env(TASK).unwrapped.chance
    lines = [
        f"{TASK}, cue {SUITE.cue_steps} + delay {SUITE.delay_steps} steps, a model call every {CALL_EVERY} steps, "
        f"memory_length {BANK}, window {WINDOW} x stride {CALL_EVERY}, {args.steps} steps of batch "
        f"{defaults.batch_size}; chance {chance:.1f}%",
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
