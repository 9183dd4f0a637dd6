"""Which ShellGameTouch training samples hold the cue in their bank, with and without
``memory_keep_first_frame``.

For every sample a uniform frame sampler can draw from the recorded demonstrations (each frame of each
episode), the frames its bank is built from: the real ones among its burn-in and window (the training
settings of ``memory_vs_none``: 3 + 3 frames, 4 steps apart), plus, with the option, the episode's first
frame (``training_window.keep_first_frame``, the code training runs). Counts the samples whose bank holds
step 0, and those whose bank holds a frame that shows the ball (a frame before the episode's cue length,
from ``cue_target``'s labels), over all samples and over the samples after the cue, whose chunks need it.
Inference holds step 0 in every bank.

    python -m benchmarks.mikasa.cue_in_bank [--labels outputs/mikasa_cue_target/cue_labels_....json]
        [--demonstrations outputs/mikasa_dart/data_shellgametouch_vla_v0_wrist_camera]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

from benchmarks.harness import config, results_path, write_results
from lerobot_policy_memoryvla.training_window import keep_first_frame, memory_timesteps

from .memory_vs_none import SETTINGS

DATASET = Path("outputs/mikasa_dart/data_shellgametouch_vla_v0_wrist_camera")
LABELS = Path("outputs/mikasa_cue_target/cue_labels_data_shellgametouch_vla_v0_wrist_camera.json")


def bank_frames(lengths: list[int], keep: bool) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """For every sample (every frame of every episode): [N] its episode, [N] its frame, and [N, F] the
    frame index of each of its slots in the bank (-1 where the slot is padding)."""
    settings = config(
        memory_window=SETTINGS.memory_window,
        memory_burn_in=SETTINGS.memory_burn_in,
        n_action_steps=SETTINGS.n_action_steps,
        chunk_size=SETTINGS.chunk_size,
        memory_keep_first_frame=keep,
    )
    episode = torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])  # [N]
    frame = torch.cat([torch.arange(n) for n in lengths]).double()  # [N]
    offsets = torch.tensor(settings.observation_delta_indices, dtype=frame.dtype)  # [F]
    valid = frame[:, None] + offsets >= 0  # [N, F] what LeRobot does not flag as padding
    timesteps = memory_timesteps(frame, settings)  # [N, F]
    if keep:
        keep_first_frame(valid, timesteps, frame, settings)
    slots = torch.where(valid, (timesteps * settings.memory_stride).round().long(), -1)  # [N, F]
    return episode, frame.long(), slots


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--labels", type=Path, default=LABELS, help="cue_target's cue labels (cue_steps)")
    parser.add_argument("--demonstrations", type=Path, default=DATASET, help="the recorded LeRobotDataset")
    parser.add_argument("--json", type=Path, default=results_path(__file__))
    args = parser.parse_args()
    cue_steps = torch.tensor(json.loads(args.labels.read_text())["cue_steps"])  # [E]
    meta = LeRobotDatasetMetadata(f"local/{args.demonstrations.name}", root=args.demonstrations)
    lengths = [int(n) for n in meta.episodes["length"]]
    if len(lengths) != len(cue_steps):
        raise ValueError(
            f"{args.labels} labels {len(cue_steps)} episodes, {args.demonstrations} has {len(lengths)}"
        )
    print(f"{len(lengths)} episodes, {sum(lengths)} samples; inference holds step 0 in every bank")
    print("| training banks | hold step 0 | hold a cue frame | after the cue: hold a cue frame |")
    print("|---|---|---|---|")
    rows = []
    for keep in (False, True):
        episode, frame, slots = bank_frames(lengths, keep)
        cue = cue_steps[episode]  # [N] frames that show the ball
        step0 = (slots == 0).any(1)  # [N]
        shows = ((slots >= 0) & (slots < cue[:, None])).any(1)  # [N]
        after = frame >= cue  # [N]
        row = {
            "memory_keep_first_frame": keep,
            "samples": len(frame),
            "hold step 0 (%)": 100 * float(step0.float().mean()),
            "hold a cue frame (%)": 100 * float(shows.float().mean()),
            "samples after the cue": int(after.sum()),
            "after the cue, hold a cue frame (%)": 100 * float(shows[after].float().mean()),
        }
        rows.append(row)
        name = "first frame kept" if keep else "padding dropped"
        print(
            f"| {name} | {row['hold step 0 (%)']:.1f}% | {row['hold a cue frame (%)']:.1f}% | "
            f"{row['after the cue, hold a cue frame (%)']:.1f}% of {row['samples after the cue']} |"
        )
    write_results(
        args.json, {"labels": str(args.labels), "demonstrations": str(args.demonstrations), "rows": rows}
    )


if __name__ == "__main__":
    main()
