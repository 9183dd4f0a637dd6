"""Inference cost of the memory, measured side by side in one run.

* memory overhead: latency of one model call (cognition + PCMB step + DDIM sampling) with the PCMB
  (memory_type=both, bank full) against the same network without it (memory_type=none); the paper
  reports +3.6% latency at its scale;
* batched rows: one call for B env rows against B calls of one row each (the authors' inference
  handles one env at a time);
* bank size: bytes held per env row by a full bank, at the configured scale and at the paper's.

    python benchmarks/inference_overhead.py [--preset tiny] [--batch 8] [--calls 20]
"""

from __future__ import annotations

import argparse
import time

import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy


def make_policy(preset: str, memory_type: str, device: str) -> MemoryVLAPolicy:
    torch.manual_seed(0)
    config = MemoryVLAConfig(preset=preset, device=device, memory_type=memory_type)
    size = config.image_size
    config.input_features = {"observation.image": PolicyFeature(FeatureType.VISUAL, (3, size, size))}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    return MemoryVLAPolicy(config, load_pretrained_weights=False).to(device).eval()


def batch(policy: MemoryVLAPolicy, rows: int, device: str) -> dict[str, torch.Tensor]:
    size, length = policy.config.image_size, policy.config.tokenizer_max_length
    mask = torch.zeros(rows, length, dtype=torch.long, device=device)
    mask[:, :40] = 1
    return {
        "observation.image": torch.rand(rows, 3, size, size, device=device),
        "observation.language.tokens": torch.randint(0, 200, (rows, length), device=device),
        "observation.language.attention_mask": mask,
    }


def seconds_per_call(policy: MemoryVLAPolicy, inputs: dict, calls: int) -> float:
    with torch.inference_mode():
        policy.reset()
        for _ in range(policy.config.memory_length + 2):  # fill the bank: every call attends to L entries
            policy.predict_action_chunk(inputs)
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        start = time.perf_counter()
        for _ in range(calls):
            policy.predict_action_chunk(inputs)
        if torch.cuda.is_available():
            torch.cuda.synchronize()
    return (time.perf_counter() - start) / calls


def bank_bytes(config: MemoryVLAConfig, num_patches: int, bytes_per_value: int = 4) -> int:
    per_entry = num_patches * config.perceptual_dim + config.cognitive_dim
    return config.memory_length * per_entry * bytes_per_value


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="tiny", choices=["tiny", "small", "paper"])
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--calls", type=int, default=20)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()

    with_memory = make_policy(args.preset, "both", args.device)
    without = make_policy(args.preset, "none", args.device)
    one_row = batch(with_memory, 1, args.device)
    rows = batch(with_memory, args.batch, args.device)

    t_mem = seconds_per_call(with_memory, one_row, args.calls)
    t_none = seconds_per_call(without, one_row, args.calls)
    t_batched = seconds_per_call(with_memory, rows, args.calls)
    # B envs served one at a time (each with its own bank): B single-row calls per control step.
    t_loop = sum(
        seconds_per_call(with_memory, {k: v[i : i + 1] for k, v in rows.items()}, args.calls)
        for i in range(args.batch)
    )

    config = with_memory.config
    paper = MemoryVLAConfig(preset="paper", device="cpu")
    print(
        f"preset {args.preset} on {args.device}, one model call = cognition + memory step + "
        f"{config.num_inference_steps} DDIM steps (cfg {config.cfg_scale})"
    )
    print(
        f"  memory overhead   with PCMB {1e3 * t_mem:8.2f} ms | without {1e3 * t_none:8.2f} ms | "
        f"ratio {t_mem / t_none:5.3f}"
    )
    print(
        f"  {args.batch} env rows       one batched call {1e3 * t_batched:8.2f} ms | {args.batch} single-row calls "
        f"{1e3 * t_loop:8.2f} ms | speed-up {t_loop / t_batched:5.2f}x"
    )
    num_patches = with_memory.model.cognition.num_perceptual_tokens
    print(
        f"  full bank per env row: {bank_bytes(config, num_patches) / 2**20:.3f} MiB at this preset, "
        f"{bank_bytes(paper, 256) / 2**20:.1f} MiB at the paper's (fp32)"
    )


if __name__ == "__main__":
    main()
