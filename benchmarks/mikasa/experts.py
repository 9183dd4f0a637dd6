"""The privileged scripted experts' success rates on Mikasa-Robo 1.0.0 (``envs/mikasa/experts.py``).

Each expert plays ``--episodes`` seeded episodes of its task from the benchmark's evaluation seed, to the
task's step limit, success at any step (the benchmark's rule). The simulator runs without cameras
(``obs_mode="state"``): the experts read only privileged state, and rendering does not change the physics,
so the rates are those of the rendered envs the recorder uses, at a fraction of the time. Also prints why
the failures failed (the failure breakdown of ``--env.type=mikasa``) and the mean steps to success.

    python -m benchmarks.mikasa.experts [--tasks ShellGameTouch-VLA-v0,...] [--episodes 200] [--first-seed N]
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from benchmarks.harness import results_path, write_results
from benchmarks.study import wilson_interval
from lerobot_policy_memoryvla.envs.mikasa.experts import Reached, expert_action
from lerobot_policy_memoryvla.envs.mikasa.suite import simulator

FIRST_SEED = 4242424242  # the benchmark's evaluation seed
TASKS = "ShellGameTouch-VLA-v0,InterceptMedium-VLA-v0,RememberColor3-VLA-v0,RememberColor5-VLA-v0,RememberColor9-VLA-v0"


def play(env: gym.Env, seed: int) -> tuple[bool, int | None, str]:
    """One expert episode: success, steps to the first success, the outcome."""
    from mani_skill.utils import gym_utils  # after the plugin's env package has pointed it at the assets

    env.reset(seed=seed)
    first_success, reached = None, Reached()
    for step in range(gym_utils.find_max_episode_steps_value(env)):
        _, _, _, _, info = env.step(torch.as_tensor(expert_action(env)))
        reached.note(env)
        if first_success is None and bool(info["success"][0]):
            first_success = step + 1
    return first_success is not None, first_success, reached.outcome(env, first_success is not None)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", default=TASKS)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument(
        "--first-seed", type=int, default=FIRST_SEED, help="seeds first-seed, first-seed + 1, ..."
    )
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the rows go")
    args = parser.parse_args()
    rows = {}
    print("| task | success (95% interval) | episodes | failures | mean steps to success | s per episode |")
    print("|---|---|---|---|---|---|")
    for task in [t.strip() for t in args.tasks.split(",") if t.strip()]:
        env = simulator(task, obs_mode="state")
        start = time.perf_counter()
        episodes = [play(env, args.first_seed + i) for i in range(args.episodes)]
        seconds = (time.perf_counter() - start) / args.episodes
        env.close()
        wins = sum(ok for ok, _, _ in episodes)
        low, high = wilson_interval(wins, args.episodes)
        failures = Counter(outcome for ok, _, outcome in episodes if not ok)
        steps = float(np.mean([s for ok, s, _ in episodes if ok])) if wins else None
        rows[task] = {
            "success": 100 * wins / args.episodes,
            "interval": [low, high],
            "episodes": args.episodes,
            "first_seed": args.first_seed,
            "failures": dict(failures),
            "mean steps to success": steps,
        }
        failed = ", ".join(f"{k} {v}" for k, v in failures.items()) or "none"
        print(
            f"| {task} | {100 * wins / args.episodes:.1f}% [{low:.1f}, {high:.1f}] | {args.episodes} | {failed} "
            f"| {steps:.1f} | {seconds:.2f} |"
        )
    write_results(args.json, rows)


if __name__ == "__main__":
    main()
