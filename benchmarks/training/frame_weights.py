"""What a uniform frame sampler makes of history windows: each frame's weight in the objective and the
share of window slots that are padding, with the window mean of the frames' losses against our weights.

Enumerates every window a sampler can draw from episodes of several lengths (every frame is a window end
once, which is the sampler's expectation) at the recipes' window sizes and strides, and prints:

* the spread (max / min over the frames of an episode) of the total weight of a frame, summed over the
  windows that supervise it, for the window mean (each sample's loss = mean over its real frames) and for
  ``frame_loss_weights`` (the policy's ``loss_weighting=frames``);
* the share of window slots before the episode start, which a policy computing every slot would pass
  through the VLM (ours computes only real frames).

    python -m benchmarks.training.frame_weights
"""

from __future__ import annotations

import json

import numpy as np
import torch

from benchmarks.harness import results_path
from lerobot_policy_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.training_window import frame_loss_weights

# (name, memory_window, memory_stride, episode lengths)
SETTINGS = [
    ("LIBERO (W 16, stride 8)", 16, 8, [40, 130, 300, 520]),
    ("Bridge (W 16, stride 1)", 16, 1, [40, 130, 300, 520]),
    ("memory suite (W 3, stride 4)", 3, 4, [17, 24]),
]


def frame_totals(length: int, window: int, stride: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Total weight of every frame under the window mean and under our weights, and the padding share."""
    offsets = MemoryVLAConfig(
        preset="tiny", device="cpu", memory_window=window, memory_stride=stride
    ).window_offsets
    ends = torch.arange(length, dtype=torch.float64)  # [n] every window end once
    frames = (ends[:, None] + torch.tensor(offsets, dtype=torch.float64)).long()  # [n, W]
    real = frames >= 0
    mean = real.double() / real.double().sum(1, keepdim=True)  # the window mean
    ours = frame_loss_weights(ends, torch.full_like(ends, length), offsets).double()
    totals = []
    for weights in (mean, ours):
        total = np.zeros(length)
        np.add.at(total, frames[real].numpy(), weights[real].numpy())
        totals.append(total)
    return totals[0], totals[1], float(1 - real.double().mean())


def main() -> None:
    rows = []
    print("| setting | episode frames | weight spread, window mean | weight spread, ours | padding slots |")
    print("|---|---|---|---|---|")
    for name, window, stride, lengths in SETTINGS:
        for length in lengths:
            mean, ours, padding = frame_totals(length, window, stride)
            row = {
                "setting": name,
                "length": length,
                "spread_window_mean": mean.max() / mean.min(),
                "first_last_window_mean": [mean[0], mean[-1]],
                "spread_ours": ours.max() / ours.min(),
                "padding_share": padding,
            }
            rows.append(row)
            print(
                f"| {name} | {length} | {row['spread_window_mean']:.1f}x (first {mean[0]:.2f}, last "
                f"{mean[-1]:.2f}) | {row['spread_ours']:.3f}x | {100 * padding:.0f}% |"
            )
    out = results_path(__file__)
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(rows, indent=2))
    print(f"\nJSON: {out}")


if __name__ == "__main__":
    main()
