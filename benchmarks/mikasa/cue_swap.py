"""Does a Mikasa-Robo RememberColor checkpoint's choice depend on the cue? Swap the cue and see.

For each seed the same layout and phase lengths are played three times, once with each cube colour as the
target (so only the cue frames differ), with the same sampling noise (``torch.manual_seed`` before each
episode). A policy that uses its memory ends at a different cube for different cues; one that ignores the
cue ends at the same place every time. Prints, over the seeds, how often the three endings differ and
the outcome shares; rolls out in-process with the processors and ``select_action`` lerobot-eval uses.

    python -m benchmarks.mikasa.cue_swap CHECKPOINT [--seeds 20] [--first-seed 4242424242]
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path

import numpy as np
import torch

from benchmarks.harness import load_checkpoint, play_episode, results_path, write_results
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env

TASK = "RememberColor3-VLA-v0"


def episode(policy, pre, post, env, seed: int, target: int) -> tuple[np.ndarray, str]:
    """Play ``seed`` with cube ``target`` as the cue; the final TCP position and the outcome."""
    torch.manual_seed(0)
    observation, _ = env.reset(seed=seed, options={"target": target})  # same layout, another cue
    sim = env.unwrapped
    policy.reset()
    success = play_episode(policy, pre, post, env, observation, env.task_description())
    return sim.expert_state()["tcp"].numpy(), env.outcome(success)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=4242424242)
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the counts go")
    args = parser.parse_args()
    policy, pre, post = load_checkpoint(args.checkpoint)
    env = make_mikasa_env(TASK)
    moved, outcomes = 0, Counter()
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        ends = []
        for target in range(3):
            end, outcome = episode(policy, pre, post, env, seed, target)
            ends.append(end)
            outcomes[outcome] += 1
        spread = max(float(np.linalg.norm(a - b)) for a in ends for b in ends)
        moved += spread > 0.05  # the endings differ by more than the success radius
    env.close()
    n = 3 * args.seeds
    print(f"{args.checkpoint} ({policy.config.memory_type} memory), {args.seeds} layouts x 3 cues")
    print(f"endings that move with the cue (> 5 cm apart): {moved} of {args.seeds} layouts")
    print("outcomes: " + ", ".join(f"{k} {100 * v / n:.0f}%" for k, v in outcomes.most_common()))
    shares = {k: 100 * v / n for k, v in outcomes.items()}
    write_results(
        args.json,
        {"checkpoint": str(args.checkpoint), "layouts": args.seeds, "moved": moved, "outcomes": shares},
    )


if __name__ == "__main__":
    main()
