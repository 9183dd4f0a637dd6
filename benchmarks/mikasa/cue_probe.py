"""Where does a Mikasa-Robo checkpoint lose the cue? Linear probes before and after memory.

Two places, each probed with a ridge classifier fitted on the first 2/3 of the episodes and scored on the
rest, for the right target (ShellGameTouch: the ball's slot, left / middle / right; RememberColor: the
cue's colour):

* the cue frame, encoded by the checkpoint's VLM exactly as at inference: is the answer in the cognitive
  token and in the perceptual tokens, i.e. in what the bank stores?
* the first model call once actions act (the mugs down, the cubes shown), reached by rolling the policy out
  with ``select_action`` as lerobot-eval does. The current frame no longer shows the target, so what the
  *fused* tokens hold beyond the current ones comes from what retrieval read from the bank. One caveat: when
  the cue ends inside an earlier call's action chunk, that call (which saw the cue) has already moved the
  arm, and the current frame shows where it went; compare fused with current, not with chance.

High on the cue frame and no higher after fusion than before it means the cue is stored but not retrieved.

    python -m benchmarks.mikasa.cue_probe CHECKPOINT [--task ShellGameTouch-VLA-v0] [--episodes 120]
        [--first-seed 5000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from benchmarks.harness import load_checkpoint, policy_batch, results_path, write_results
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.envs.mikasa.experts import touch_scene


def ridge_accuracy(x: np.ndarray, y: np.ndarray, n_train: int, penalty: float = 10.0) -> float:
    """Test accuracy of a one-vs-rest ridge classifier on standardised features."""
    mean, std = x[:n_train].mean(0), x[:n_train].std(0) + 1e-6
    x = (x - mean) / std
    targets = np.eye(y.max() + 1)[y[:n_train]]
    weights = np.linalg.solve(
        x[:n_train].T @ x[:n_train] + penalty * np.eye(x.shape[1]), x[:n_train].T @ targets
    )
    return float(((x[n_train:] @ weights).argmax(1) == y[n_train:]).mean())


def cue_tokens(policy, batch) -> dict[str, np.ndarray]:
    """The working-memory tokens of one frame (the VLM only, no memory step)."""
    with torch.inference_mode():
        p, c = policy.model.cognition(
            batch[policy.config.camera_key], batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        )  # [1, N_p, d_p], [1, 1, d_c]
    return {"cognitive token": c[0, 0].numpy(), "perceptual tokens": p[0].flatten().numpy()}


def choice_tokens(policy, pre, post, env, observation, instruction: str) -> dict[str, np.ndarray]:
    """Roll the policy out up to its first model call once actions act; that call's tokens before and
    after the memory step."""
    calls = []

    def record(module, args, output):  # the memory's forward over one inference call (one frame)
        _, p, c, *_ = args
        fused_p, fused_c, _ = output
        calls.append({"p": p[:, 0], "c": c[:, 0], "fused p": fused_p[:, 0], "fused c": fused_c[:, 0]})

    hook = policy.model.memory.register_forward_hook(record)
    try:
        acts_from = touch_scene(env.env).acts_from
        while True:
            revealed = int(env.unwrapped.elapsed_steps[0]) >= acts_from
            n_calls = len(calls)
            batch = policy_batch([observation], [instruction], pre)
            with torch.inference_mode():
                action = post(policy.select_action(batch)).numpy()[0]
            if revealed and len(calls) > n_calls:
                call = calls[-1]
                break
            observation, *_ = env.step(action)
    finally:
        hook.remove()
    return {
        "current cognitive token": call["c"][0, 0].numpy(),
        "current perceptual tokens": call["p"][0].flatten().numpy(),
        "fused cognitive token": call["fused c"][0, 0].numpy(),
        "fused perceptual tokens": call["fused p"][0].flatten().numpy(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=120)
    parser.add_argument("--first-seed", type=int, default=5000)
    parser.add_argument("--task", default="ShellGameTouch-VLA-v0")
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the scores go")
    args = parser.parse_args()
    policy, pre, post = load_checkpoint(args.checkpoint)
    env = make_mikasa_env(args.task, wrist_camera=True)  # both cameras: the policy reads its image_key
    features: dict[str, dict[str, list]] = {"cue frame": {}, "first call once actions act": {}}
    target = []
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        torch.manual_seed(0)
        observation, _ = env.reset(seed=seed)
        policy.reset()
        target.append(touch_scene(env.env).right)
        instruction = env.task_description()
        frames = {
            "cue frame": cue_tokens(policy, policy_batch([observation], [instruction], pre)),
            "first call once actions act": choice_tokens(policy, pre, post, env, observation, instruction),
        }
        for frame, tokens in frames.items():
            for name, x in tokens.items():
                features[frame].setdefault(name, []).append(x)
    chance = 100 / len(touch_scene(env.env).candidates)
    env.close()
    n_train = 2 * args.episodes // 3
    print(
        f"{args.checkpoint} ({policy.config.memory_type} memory) on {args.task}: {args.episodes} episodes "
        f"from seed {args.first_seed}, probes fitted on {n_train}, scored on {args.episodes - n_train} "
        f"(chance {chance:.0f}%)"
    )
    results = {}
    for frame, tokens in features.items():
        print(f"  {frame}:")
        for name, x in tokens.items():
            x = np.stack(x).astype(np.float64)
            results[f"{frame}: {name}"] = score = 100 * ridge_accuracy(x, np.array(target), n_train)
            print(f"    {name} ({x.shape[1]} features): right target {score:.0f}%")
    write_results(
        args.json,
        {
            "checkpoint": str(args.checkpoint),
            "task": args.task,
            "episodes": args.episodes,
            "accuracy": results,
        },
    )


if __name__ == "__main__":
    main()
