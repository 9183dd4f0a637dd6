"""Does Mikasa-Robo's cue reach the policy's input? The ShellGameTouch ball (or a RememberColor cube), per
preset image size.

For each seed: the cue frame (step 0: the red ball at its slot, no mugs yet, nothing else red in view),
resized as MemoryVLA's preprocessor resizes (bicubic, antialiased) to each preset's size. Prints how many
of its pixels are the cue's red (R > 150, G and B < 70), averaged over seeds, the fewest over seeds, and
the share of one ViT patch the cue covers. (Once the mugs are down the count means nothing: the YCB mug is
red too.)

    python -m benchmarks.mikasa.cue_pixels [--task ShellGameTouch-VLA-v0] [--seeds 20]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torchvision.transforms.v2.functional as TF
from torchvision.transforms import InterpolationMode

from benchmarks.harness import results_path, write_results
from lerobot_policy_memoryvla.envs.mikasa import make_mikasa_env
from lerobot_policy_memoryvla.presets import PRESETS

FIRST_SEED = 4242424242  # the benchmark's evaluation seed


def cue_frame(env, seed: int) -> torch.Tensor:
    """The first frame of the episode, [3, 128, 128] float."""
    observation, _ = env.reset(seed=seed)
    return torch.from_numpy(observation["pixels"]["top"]).permute(2, 0, 1).float()


def red_pixels(image: torch.Tensor) -> int:
    r, g, b = image.clamp(0, 255)  # [size, size] each
    return int(((r > 150) & (g < 70) & (b < 70)).sum())


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="ShellGameTouch-VLA-v0")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the rows go")
    args = parser.parse_args()
    env = make_mikasa_env(args.task)
    frames = [cue_frame(env, seed) for seed in range(FIRST_SEED, FIRST_SEED + args.seeds)]
    env.close()
    print(f"{args.task}, {args.seeds} episodes from seed {FIRST_SEED}")
    print("| input | patch | cue pixels (mean) | cue pixels (fewest) | cue's share of a patch |")
    print("|---|---|---|---|---|")
    rows = []
    for name, size, patch in [("camera", 128, None)] + [
        (preset, PRESETS[preset]["image_size"], PRESETS[preset]["dino_kwargs"]["patch_size"])
        for preset in ("tiny", "cpu")
    ]:
        counts = [
            red_pixels(TF.resize(cue, [size, size], InterpolationMode.BICUBIC, antialias=True))
            for cue in frames
        ]
        mean, fewest = float(np.mean(counts)), int(min(counts))
        share = f"{mean / patch**2:.0%}" if patch else "-"
        print(f"| {name} ({size} px) | {patch or '-'} | {mean:.1f} | {fewest} | {share} |")
        rows.append({"input": name, "image": size, "patch": patch, "cue pixels": mean, "fewest": fewest})
    write_results(args.json, {"task": args.task, "seeds": args.seeds, "rows": rows})


if __name__ == "__main__":
    main()
