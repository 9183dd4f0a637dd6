"""How a memory-suite checkpoint fails: success, wrong object touched, or out of time, with 95% intervals.

lerobot-eval reports success only; this rolls the checkpoint out in-process (the same processors and
``select_action`` that lerobot-eval uses, batches of envs, no video) and classifies every episode:

* success: the right object was touched;
* wrong object: another one was touched (the episode ends as a failure);
* out of time: nothing was touched within the task's step limit (e.g. hesitating between two cups).

    python -m benchmarks.memory_suite.outcomes CHECKPOINT [--task ShellGame] [--episodes 100] [--seed 100000]

Not part of CI (seconds per 100 episodes for the tiny preset).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import torch

from benchmarks.harness import load_checkpoint, policy_batch
from benchmarks.study import wilson_interval
from lerobot_policy_memoryvla.envs.memory_suite import TASKS, make_memory_env

OUTCOMES = ("success", "wrong object", "out of time")


def rollout(policy, pre, post, task: str, seeds: list[int]) -> list[str]:
    """One batch of episodes, one env per seed, run to their ends; the outcome of each."""
    envs = [make_memory_env(task) for _ in seeds]
    observations = [env.reset(seed=seed)[0] for env, seed in zip(envs, seeds, strict=True)]
    outcomes: list[str | None] = [None] * len(envs)
    policy.reset()
    while None in outcomes:
        batch = policy_batch(observations, [env.unwrapped.task for env in envs], pre)
        with torch.inference_mode():
            actions = post(policy.select_action(batch)).numpy()  # [B, 7]
        for i, env in enumerate(envs):
            if outcomes[i] is not None:  # finished: keeps its last observation, its actions are unused
                continue
            observations[i], _, terminated, truncated, info = env.step(actions[i])
            if terminated:
                outcomes[i] = "success" if info["is_success"] else "wrong object"
            elif truncated:
                outcomes[i] = "out of time"
    return outcomes


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path, help="a pretrained_model folder")
    parser.add_argument("--task", default="ShellGame", choices=sorted(TASKS))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=10)
    parser.add_argument("--seed", type=int, default=100_000, help="seed of the first episode")
    parser.add_argument("--json", type=Path, help="also write the counts here")
    args = parser.parse_args()

    policy, pre, post = load_checkpoint(args.checkpoint)
    seeds = list(range(args.seed, args.seed + args.episodes))
    counts = Counter()
    for start in range(0, len(seeds), args.batch_size):
        counts.update(rollout(policy, pre, post, args.task, seeds[start : start + args.batch_size]))

    n = len(seeds)
    print(f"{args.task}, {args.checkpoint}, {n} episodes from seed {args.seed}\n")
    print("| outcome | share (95% interval) | episodes |\n|---|---|---|")
    for outcome in OUTCOMES:
        low, high = wilson_interval(counts[outcome], n)
        print(f"| {outcome} | {100 * counts[outcome] / n:.1f}% [{low:.1f}, {high:.1f}] | {counts[outcome]} |")
    if args.json:
        args.json.write_text(json.dumps({"task": args.task, "episodes": n, **counts}, indent=2))


if __name__ == "__main__":
    main()
