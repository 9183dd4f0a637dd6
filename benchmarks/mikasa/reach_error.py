"""How far from a target does a Mikasa-Robo touch-task checkpoint stop? Reaching, apart from memory.

Rolls the checkpoint out (``select_action``, as lerobot-eval does) for ``--episodes`` episodes of a touch
task (ShellGameTouch, RememberColor3/5/9) and records, once actions act, how close the TCP came to each
candidate's success point (success: within the task's radius of it) and where it ended up: horizontally
from the nearest candidate and in height against the expert's hovering height. Beside it, the same
distances for a *fixed* point, the mean over the episodes of the middle candidate's hover point: a policy
whose errors match that one does not localise the candidates at all, whatever its memory holds.

    python -m benchmarks.mikasa.reach_error CHECKPOINT [--task ShellGameTouch-VLA-v0] [--episodes 20]
        [--first-seed 7000000] [--json FILE]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from benchmarks.harness import load_checkpoint, policy_batch, results_path, write_results
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene


def episode(policy, pre, post, env, seed: int) -> dict:
    """One episode's closest approach to the right and to any candidate, and its end point."""
    observation, _ = env.reset(seed=seed)
    policy.reset()
    instruction = env.task_description()
    closest = {"right": np.inf, "any": np.inf}
    done = False
    while not done:
        batch = policy_batch([observation], [instruction], pre)
        with torch.inference_mode():
            action = post(policy.select_action(batch)).numpy()[0]
        observation, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        scene = touch_scene(env.env)
        if int(env.unwrapped.elapsed_steps[0]) <= scene.acts_from:
            continue
        distance = {key: float(np.linalg.norm(xyz - scene.tcp)) for key, xyz in scene.candidates.items()}
        closest["right"] = min(closest["right"], distance[scene.right])
        closest["any"] = min(closest["any"], min(distance.values()))
    targets = scene.candidates
    nearest = min(targets, key=lambda key: np.linalg.norm(targets[key][:2] - scene.tcp[:2]))
    middle = sorted(targets)[len(targets) // 2]
    return {
        "seed": seed,
        "success": bool(info["is_success"]),
        "closest to the right target": closest["right"],
        "closest to any target": closest["any"],
        "end: horizontal distance to the nearest target": float(
            np.linalg.norm(targets[nearest][:2] - scene.tcp[:2])
        ),
        "end: height above the expert's": float(scene.tcp[2] - targets[nearest][2] - scene.hover),
        "targets": [xyz.tolist() for xyz in targets.values()],
        "middle target": targets[middle].tolist(),
        "hover": scene.hover,
        "radius": scene.radius,
    }


def summary(rows: list[dict]) -> dict:
    radius, hover = rows[0]["radius"], rows[0]["hover"]
    # one point for every episode: the expert's hover point over the middle target, averaged
    fixed = np.mean([row["middle target"] for row in rows], axis=0) + [0.0, 0.0, hover]
    fixed_error = [min(np.linalg.norm(np.array(xyz) - fixed) for xyz in row["targets"]) for row in rows]

    def stats(values) -> dict:
        values = np.asarray(values)
        return {
            "median": float(np.median(values)),
            "within the radius": float(100 * np.mean(values <= radius)),
            "within 1.5 radii": float(100 * np.mean(values <= 1.5 * radius)),
        }

    return {
        "episodes": len(rows),
        "success": float(100 * np.mean([row["success"] for row in rows])),
        "closest to any target": stats([row["closest to any target"] for row in rows]),
        "closest to the right target": stats([row["closest to the right target"] for row in rows]),
        "end: horizontal distance to the nearest target (median)": float(
            np.median([row["end: horizontal distance to the nearest target"] for row in rows])
        ),
        "end: height above the expert's (median)": float(
            np.median([row["end: height above the expert's"] for row in rows])
        ),
        "a fixed point: distance to the nearest target": stats(fixed_error),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--task", default="ShellGameTouch-VLA-v0")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=7_000_000)
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the rows go")
    args = parser.parse_args()
    policy, pre, post = load_checkpoint(args.checkpoint)
    env = make_mikasa_env(args.task, wrist_camera=True)  # both cameras: the policy reads its image_key
    torch.manual_seed(0)
    rows = [episode(policy, pre, post, env, args.first_seed + i) for i in range(args.episodes)]
    env.close()
    result = summary(rows)
    print(
        f"{args.checkpoint} ({policy.config.memory_type} memory) on {args.task}, seeds from {args.first_seed}:"
    )
    for key, value in result.items():
        print(f"  {key}: {value}")
    write_results(args.json, {"checkpoint": str(args.checkpoint), "task": args.task, **result, "rows": rows})


if __name__ == "__main__":
    main()
