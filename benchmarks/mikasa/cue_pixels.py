"""How much of Mikasa-Robo's RememberColor cue reaches the policy's input, per preset image size.

For each seed: the cue frame (the target cube alone in the centre) against the empty-table frame that
follows it, both resized as MemoryVLA's preprocessor resizes (bicubic, antialiased) to each size; prints
how many pixels change by more than 60 (sum over RGB, 0-765) and the largest change, averaged over seeds,
and the share of one ViT patch the cube covers.

    python -m benchmarks.mikasa.cue_pixels [--seeds 20]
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


def cue_and_blank(env, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    observation, _ = env.reset(seed=seed)
    cue = observation["pixels"]["top"]
    for _ in range(int(env.unwrapped.cue_end[0])):
        observation, *_ = env.step(np.zeros(7, dtype=np.float32))
    blank = observation["pixels"]["top"]
    return tuple(torch.from_numpy(image).permute(2, 0, 1).float() for image in (cue, blank))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--json", type=Path, default=results_path(__file__), help="where the rows go")
    args = parser.parse_args()
    env = make_mikasa_env("RememberColor3-VLA-v0")
    frames = [cue_and_blank(env, seed) for seed in range(args.seeds)]
    env.close()
    print("| preset | image | patch | changed pixels | largest change | changed share of a patch |")
    print("|---|---|---|---|---|---|")
    rows = []
    for preset in ("tiny", "cpu"):
        size, patch = PRESETS[preset]["image_size"], PRESETS[preset]["dino_kwargs"]["patch_size"]
        changed, peak = [], []
        for cue, blank in frames:
            a, b = (
                TF.resize(x, [size, size], InterpolationMode.BICUBIC, antialias=True) for x in (cue, blank)
            )
            diff = (a.clamp(0, 255) - b.clamp(0, 255)).abs().sum(0)  # [size, size]
            changed.append(int((diff > 60).sum()))
            peak.append(float(diff.max()))
        print(
            f"| {preset} | {size} px | {patch} px | {np.mean(changed):.1f} | {np.mean(peak):.0f} / 765 | "
            f"{np.mean(changed) / patch**2:.0%} |"
        )
        rows.append(
            {
                "preset": preset,
                "image": size,
                "patch": patch,
                "changed pixels": float(np.mean(changed)),
                "largest change": float(np.mean(peak)),
            }
        )
    write_results(args.json, {"seeds": args.seeds, "rows": rows})


if __name__ == "__main__":
    main()
