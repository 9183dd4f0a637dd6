"""Training at the paper's scale, estimated: GPU memory and step time of the paper preset under FSDP, and the
host RAM of each rank (measured at the tiny and small presets, derived for the paper preset).

* Parameters and FSDP units from the paper preset built on the meta device (``distributed.fsdp_units``).
* GPU memory per rank, FSDP full shard over N GPUs, bf16 autocast on fp32 master weights, AdamW: the
  sharded state (4 + 4 + 8 bytes per parameter for weights, gradients and the two moments, / N), the
  gathered units (the root unit for the whole step and the two largest units with backward prefetch,
  fp32 weights + gradients + their bf16 casts), and activations with activation checkpointing on the LLM
  and ViT blocks (each block's bf16 input kept, plus one block's activations while it is recomputed).
* Step time: training FLOPs per supervised frame from ``train_step.paper_flops_per_supervised_frame``
  (VLM by formula, memory and DiT counted by torch), plus the recomputation of the checkpointed blocks
  and the no-gradient burn-in forwards, at an assumed model FLOP utilisation of the GPU's bf16 peak.
* Host RAM per rank: peak RSS of a fresh process that builds the policy normally or with placeholders
  (what ranks other than 0 do under ``fsdp_cpu_ram_efficient_loading``), measured.

    python -m benchmarks.performance.training_at_scale [--gpus 8] [--frames-per-gpu 32] [--mfu 0.4] [--peak-tflops 312]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

import torch

from benchmarks.harness import results_path
from benchmarks.performance.train_step import PROMPT_TOKENS, paper_flops_per_supervised_frame
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy
from lerobot_policy_memoryvla.distributed import fsdp_units

GIB = 2**30
BUILD = """
import sys
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy

def peak_kib():  # the high-water mark of this process's resident memory (reset by exec, unlike ru_maxrss)
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))

before = peak_kib()
config = MemoryVLAConfig.for_camera(
    image_size=224, preset=sys.argv[1], dino_weights=None, siglip_weights=None, llm_name_or_path=None
)
policy = MemoryVLAPolicy(config, load_pretrained_weights=False)
print(before, peak_kib(), sum(p.numel() for p in policy.parameters()))
"""


def host_rss(preset: str, placeholders: bool) -> dict:
    """Peak RSS (GiB) of a fresh process before and after building the policy."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    if placeholders:
        env.update(ACCELERATE_USE_FSDP="true", FSDP_CPU_RAM_EFFICIENT_LOADING="true", LOCAL_RANK="1")
    out = subprocess.run(
        [sys.executable, "-c", BUILD, preset], capture_output=True, text=True, env=env, check=True
    )
    before, after, params = (int(x) for x in out.stdout.split())
    return {"before_gib": before * 1024 / GIB, "peak_gib": after * 1024 / GIB, "parameters": params}


def activation_bytes(config: MemoryVLAConfig, frames: int) -> dict[str, float]:
    """bf16 activations kept for the backward pass with the LLM and ViT blocks checkpointed."""
    llm = config.llm_config
    tokens = 1 + 256 + PROMPT_TOKENS
    blocks = {  # (blocks, tokens, width, mlp width)
        "llm": (llm["num_hidden_layers"], tokens, llm["hidden_size"], llm["intermediate_size"]),
        "dino": (23, 256 + 5, 1024, 4096),
        "siglip": (26, 256, 1152, 4304),
    }
    out = {}
    for name, (depth, n, width, mlp) in blocks.items():
        kept = depth * frames * n * width * 2  # each block's input
        recompute = frames * n * (10 * width + 3 * mlp) * 2  # one block's activations, rebuilt in backward
        out[name] = kept + recompute
    R, T = config.repeated_diffusion_steps, config.chunk_size + 1
    dit = config.dit_depth * frames * R * T * config.dit_hidden_size * 2 * 16  # not checkpointed
    out["dit"] = dit + frames * R * 256 * config.dit_hidden_size * 2 * 2 * config.dit_depth  # cross-attn K/V
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--gpus", type=int, default=8)
    parser.add_argument("--frames-per-gpu", type=int, default=32, help="2 windows of 16, the paper's")
    parser.add_argument("--burn-in-per-window", type=int, default=8, help="LIBERO recipe: 8 per window of 16")
    parser.add_argument("--mfu", type=float, default=0.4, help="assumed model FLOP utilisation")
    parser.add_argument("--peak-tflops", type=float, default=312.0, help="A100 bf16 dense peak")
    parser.add_argument("--skip-rss", action="store_true")
    args = parser.parse_args()

    config = MemoryVLAConfig.for_camera(
        image_size=224, preset="paper", dino_weights=None, siglip_weights=None, llm_name_or_path=None
    )
    with torch.device("meta"):
        policy = MemoryVLAPolicy(config, load_pretrained_weights=False)
    units = fsdp_units(policy)
    total = sum(u["parameters"] for u in units.values())
    largest = max(u["parameters"] / u["units"] for k, u in units.items() if k != "root")

    N, frames = args.gpus, args.frames_per_gpu
    sharded = 16 * total / N
    gathered = (units["root"]["parameters"] + 2 * largest) * (4 + 4 + 2)
    activations = activation_bytes(config, frames)
    gpu_total = sharded + gathered + sum(activations.values())

    with_memory, _, _ = paper_flops_per_supervised_frame()  # its own burn-in count follows
    counts_vlm_forward = with_memory / 3  # forward share of the VLM-dominated step (fwd + 2x bwd)
    recompute = counts_vlm_forward  # the checkpointed blocks run their forward twice
    burn_in = counts_vlm_forward * args.burn_in_per_window / 16
    flops_step = frames * (with_memory + recompute + burn_in)
    seconds = flops_step / (args.mfu * args.peak_tflops * 1e12)

    print(f"Paper preset: {total / 1e9:.2f} B parameters; FSDP units (meta device):")
    for name, u in sorted(units.items()):
        print(f"  {name:<18} {u['units']:>3} units  {u['parameters'] / 1e6:>9.1f} M parameters")
    print(f"\nGPU memory per rank, FSDP full shard over {N} GPUs, {frames} frames per GPU:")
    print(
        f"  sharded fp32 weights + gradients + AdamW moments   16 B x {total / 1e9:.2f} B / {N} = {sharded / GIB:6.1f} GiB"
    )
    print(f"  gathered: root unit + 2 largest units, fp32 + grad + bf16    = {gathered / GIB:6.1f} GiB")
    for name, value in activations.items():
        print(f"  activations {name:<8} (bf16, checkpointed blocks)            = {value / GIB:6.1f} GiB")
    print(f"  total (before the allocator's overhead)                        = {gpu_total / GIB:6.1f} GiB")
    print(
        f"\nStep time: {with_memory / 1e12:.2f} TFLOP per supervised frame (fwd + bwd) + recomputation + burn-in"
    )
    print(
        f"  = {flops_step / 1e12:.0f} TFLOP per GPU per step; at {args.mfu:.0%} of {args.peak_tflops:.0f} TFLOPS: "
        f"{seconds:.1f} s per step"
    )
    rss = {}
    if not args.skip_rss:
        print("\nHost RAM per rank (peak RSS of a fresh process building the policy, this machine):")
        for preset in ("tiny", "small"):
            for placeholders in (False, True):
                r = host_rss(preset, placeholders)
                rss[f"{preset}, {'placeholders' if placeholders else 'built'}"] = r
                print(
                    f"  {preset:<6} {'placeholders (ranks > 0)' if placeholders else 'built (rank 0)':<25} "
                    f"{r['peak_gib']:6.2f} GiB peak ({r['peak_gib'] - r['before_gib']:+.2f} GiB for "
                    f"{r['parameters'] / 1e6:.1f} M parameters)"
                )
        built = rss["small, built"]
        per_param = (built["peak_gib"] - built["before_gib"]) / built["parameters"]
        lazy = rss["small, placeholders"]["peak_gib"]
        paper = built["before_gib"] + per_param * total
        print(
            f"  paper preset, derived: rank 0 about {paper:.0f} GiB ({per_param * GIB:.1f} B per parameter); "
            f"ranks > 0 about {lazy:.1f} GiB each; {N} ranks on one node: {paper + (N - 1) * lazy:.0f} GiB "
            f"instead of {N * paper:.0f} GiB"
        )
    out = results_path(__file__)
    out.parent.mkdir(exist_ok=True)
    out.write_text(
        json.dumps(
            {
                "args": vars(args),
                "units": units,
                "gpu_bytes": {"sharded": sharded, "gathered": gathered, **activations, "total": gpu_total},
                "tflop_per_step": flops_step / 1e12,
                "seconds_per_step": seconds,
                "host_rss": rss,
            },
            indent=2,
        )
    )
    print(f"\nJSON: {out}")


if __name__ == "__main__":
    main()
