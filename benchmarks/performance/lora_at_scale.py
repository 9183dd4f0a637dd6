"""LoRA at the paper's scale (``lerobot-train --peft.method_type=LORA``): what it trains and the training
state per GPU it implies, against full fine-tuning.

The paper preset is built on the meta device (nothing is allocated) and wrapped exactly as lerobot-train
wraps it (``policy.wrap_with_peft`` with the policy's default targets: LoRA on the LLM's and both ViTs'
attention, the SE bottleneck, projector, PCMB and DiT trained in full through PEFT's ``modules_to_save``,
which keeps a frozen original beside each trainable copy). The state per GPU, on one GPU, without
activations (docs/training_at_scale.md adds those): AdamW on fp32 master weights costs 16 bytes per trained
parameter (weights, gradients, two moments); a frozen parameter costs its storage, 4 bytes in fp32 or 2 when
the base is held in bf16.

    python -m benchmarks.performance.lora_at_scale [--preset paper] [--r 16]
"""

from __future__ import annotations

import torch

from benchmarks.harness import parser, report
from lerobot_policy_memoryvla import MemoryVLAConfig, MemoryVLAPolicy

GIB = 2**30
TRAINED_BYTES = 16  # fp32 weights, gradients and AdamW's two moments


def main() -> None:
    p = parser(__doc__)
    p.add_argument("--preset", default="paper")
    p.add_argument("--r", type=int, default=16, help="LoRA rank (--peft.r)")
    args = p.parse_args()
    config = MemoryVLAConfig.for_camera(
        preset=args.preset, device="cpu", dino_weights=None, siglip_weights=None, llm_name_or_path=None
    )
    with torch.device("meta"):
        policy = MemoryVLAPolicy(config, load_pretrained_weights=False)
    base = sum(p.numel() for p in policy.parameters())
    policy.config.pretrained_path = "base"  # wrap_with_peft asks for a starting checkpoint
    wrapped = policy.wrap_with_peft(peft_cli_overrides={"method_type": "LORA", "r": args.r})
    parameters = dict(wrapped.named_parameters())
    trained = sum(p.numel() for p in parameters.values() if p.requires_grad)
    lora = sum(p.numel() for name, p in parameters.items() if ".lora_" in name)
    frozen = sum(p.numel() for p in parameters.values() if not p.requires_grad)
    state = {
        "full fine-tuning": base * TRAINED_BYTES,
        "LoRA, frozen base in fp32": frozen * 4 + trained * TRAINED_BYTES,
        "LoRA, frozen base in bf16": frozen * 2 + trained * TRAINED_BYTES,
    }
    rows = [
        {"training": name, "GiB per GPU (weights, gradients, AdamW)": value / GIB, "vs full": value / state["full fine-tuning"]}
        for name, value in state.items()
    ]  # fmt: skip
    report(
        __file__,
        args,
        rows,
        preset=args.preset,
        lora_rank=args.r,
        base_parameters=base,
        trained_parameters=trained,
        lora_parameters=lora,
        fully_trained_parameters=trained - lora,
        trained_share_of_the_base=trained / base,
        lora_share_of_the_base=lora / base,
    )


if __name__ == "__main__":
    main()
