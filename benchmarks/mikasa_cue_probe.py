"""Is the Mikasa-Robo RememberColor cue in a checkpoint's working-memory tokens? A linear probe.

Encodes the first frame of many episodes (the cue: the target cube alone in the centre) with the
checkpoint's VLM, exactly as at inference, and fits a ridge classifier from the cognitive token and from
the perceptual tokens to the cue's colour (the first 2/3 of the episodes), scored on the rest. High
accuracy means the colour reaches the bank's entries; then a policy that ignores the cue
(``mikasa_cue_swap.py``) loses it in retrieval, fusion or the action expert, not in the encoders.

    python benchmarks/mikasa_cue_probe.py CHECKPOINT [--episodes 120] [--first-seed 5000]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from common import policy_batch
from lerobot.policies.factory import make_pre_post_processors
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from lerobot_policy_memoryvla import MemoryVLAPolicy
from lerobot_policy_memoryvla.mikasa import make_mikasa_env


def ridge_accuracy(x: np.ndarray, y: np.ndarray, n_train: int, penalty: float = 10.0) -> float:
    """Test accuracy of a one-vs-rest ridge classifier on standardised features."""
    mean, std = x[:n_train].mean(0), x[:n_train].std(0) + 1e-6
    x = (x - mean) / std
    targets = np.eye(y.max() + 1)[y[:n_train]]
    weights = np.linalg.solve(
        x[:n_train].T @ x[:n_train] + penalty * np.eye(x.shape[1]), x[:n_train].T @ targets
    )
    return float(((x[n_train:] @ weights).argmax(1) == y[n_train:]).mean())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--episodes", type=int, default=120)
    parser.add_argument("--first-seed", type=int, default=5000)
    args = parser.parse_args()
    policy = MemoryVLAPolicy.from_pretrained(args.checkpoint).eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(args.checkpoint))
    env = make_mikasa_env("RememberColor3-VLA-v0")
    cognitive, perceptual, colour = [], [], []
    for seed in range(args.first_seed, args.first_seed + args.episodes):
        observation, _ = env.reset(seed=seed)
        batch = policy_batch([observation], [env.task_description()], pre)
        with torch.inference_mode():
            p, c = policy.model.cognition(
                batch[policy.config.camera_key],
                batch[OBS_LANGUAGE_TOKENS],
                batch[OBS_LANGUAGE_ATTENTION_MASK],
            )  # [1, N_p, d_p], [1, 1, d_c]
        perceptual.append(p[0].flatten().float().numpy())
        cognitive.append(c[0, 0].float().numpy())
        colour.append(env.unwrapped.expert_state()["target"])
    env.close()
    y, n_train = np.array(colour), 2 * args.episodes // 3
    print(f"{args.checkpoint}: cue frames of {args.episodes} episodes, probe trained on {n_train}")
    for name, x in (("cognitive token", cognitive), ("perceptual tokens", perceptual)):
        x = np.stack(x)
        accuracy = ridge_accuracy(x, y, n_train)
        print(f"  {name} ({x.shape[1]} features): {100 * accuracy:.0f}% of {len(y) - n_train} (chance 33%)")


if __name__ == "__main__":
    main()
