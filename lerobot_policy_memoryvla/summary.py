"""Parameter count of every MemoryVLA component, built on the meta device (no memory, no download).

python -m lerobot_policy_memoryvla.summary --preset paper [--action-dim 7] [--memory-type none] [--no-perception-attention] [--json]
"""

from __future__ import annotations

import argparse
import json

import torch

from .configuration_memoryvla import MemoryVLAConfig
from .modeling_memoryvla import MemoryVLA
from .presets import PRESETS


def build_meta_model(config: MemoryVLAConfig) -> MemoryVLA:
    with torch.device("meta"):
        return MemoryVLA(config, load_pretrained_weights=False)


def _count(module: torch.nn.Module | None) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def component_counts(model: MemoryVLA) -> dict[str, int]:
    cognition = model.cognition
    counts = {
        **{name: _count(featurizer) for name, featurizer in cognition.vision_backbone.featurizers.items()},
        "projector": _count(cognition.projector),
        "llm": _count(cognition.llm),
        "se_compression": _count(cognition.perceptual_compression),
        "cognitive_memory": _count(model.memory.cognitive_stream),
        "perceptual_memory": _count(model.memory.perceptual_stream),
        "action_expert": _count(model.action_expert),
    }
    counts["total"] = _count(model)
    if counts["total"] != sum(v for k, v in counts.items() if k != "total"):
        raise AssertionError("component counts do not add up to the total")
    return counts


def summarize(preset: str, action_dim: int = 7, **overrides) -> dict[str, int]:
    config = MemoryVLAConfig.for_camera(action_dim=action_dim, preset=preset, device="cpu", **overrides)
    return component_counts(build_meta_model(config))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    parser.add_argument("--action-dim", type=int, default=7)
    parser.add_argument("--memory-type", default="both", help="both | cognitive | perceptual | none")
    parser.add_argument("--no-perception-attention", action="store_true")
    parser.add_argument("--json", action="store_true", help="print a JSON object instead of a table")
    args = parser.parse_args(argv)
    counts = summarize(
        args.preset,
        action_dim=args.action_dim,
        memory_type=args.memory_type,
        perception_attention=not args.no_perception_attention,
    )
    if args.json:
        print(json.dumps({"preset": args.preset, "parameters": counts}, indent=2))
        return
    print(f"MemoryVLA preset '{args.preset}' (built on the meta device)")
    for name, count in counts.items():
        print(f"  {name:<18} {count:>15,}  {count / 1e6:>10.2f} M")
    print("  (ViTs without their unused last block, final norm and heads; LLM without its LM head)")


if __name__ == "__main__":
    main()
