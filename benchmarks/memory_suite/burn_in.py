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

    python -m benchmarks.memory_suite.burn_in [--steps N] [--output outputs/burn_in]

Not part of CI (several CPU-minutes of training per variant on a 2-core machine).
"""

from __future__ import annotations

import time
from dataclasses import replace

from benchmarks.harness import study_parser
from benchmarks.study import Study, TrainSettings, evaluate, interval_cell, pooled
from lerobot_policy_memoryvla.envs import MemorySuiteEnv
from lerobot_policy_memoryvla.envs.memory_suite import check_no_chunk_leak

WINDOW, CALL_EVERY, BANK = 2, 2, 2  # memory_window, n_action_steps (= memory_stride), memory_length
VARIANTS = {"window only": 0, "burn-in (4 frames)": 4}  # name -> memory_burn_in
EVAL_SEEDS = (100_000, 200_000)


def main() -> None:
    defaults = TrainSettings(memory_window=WINDOW, n_action_steps=CALL_EVERY)
    parser = study_parser(__file__, __doc__, "outputs/burn_in", defaults.steps)
    args = parser.parse_args()
    env = MemorySuiteEnv(task="ShellGame")
    suite = env.settings
    check_no_chunk_leak(suite, defaults.chunk_size)
    study = Study(args.output, args.results, "burn_in")
    dataset = study.dataset(env, args.episodes)
    for name, burn_in in VARIANTS.items():
        settings = replace(
            defaults,
            steps=args.steps,
            memory_burn_in=burn_in,
            policy_overrides={**defaults.policy_overrides, "memory_length": str(BANK)},
        )

        def run(name=name, settings=settings, burn_in=burn_in) -> dict:
            started = time.time()
            checkpoint = study.checkpoint(dataset, name, settings)
            train_s = time.time() - started
            tag = checkpoint.parents[2].name
            runs = [
                evaluate(
                    checkpoint,
                    env,
                    args.output / f"eval_{tag}_{seed}",
                    study.clock,
                    args.eval_episodes,
                    seed=seed,
                )
                for seed in EVAL_SEEDS
            ]
            return {"memory_burn_in": burn_in, **pooled(runs), "train_seconds": round(train_s)}

        study.variant("variants", name, run=run)

    chance = 100 * env.make_env(env.task).unwrapped.chance
    lines = [
        f"{env.task}, cue {suite.cue_steps} + delay {suite.delay_steps} steps, a model call every {CALL_EVERY} "
        f"steps, memory_length {BANK}, window {WINDOW} x stride {CALL_EVERY}, {args.steps} steps of batch "
        f"{defaults.batch_size}; chance {chance:.1f}%",
        "",
        "| training | success (95% interval) | training time |",
        "|---|---|---|",
    ]
    for name, r in study.results.get("variants", {}).items():
        lines.append(f"| {name} | {interval_cell(r)} | {r['train_seconds']} s |")
    study.publish("\n".join(lines))


if __name__ == "__main__":
    main()
