"""The converter's dry-run accounting for the five published checkpoint kinds, at the paper's sizes,
from their key lists (tests/artifacts/official_checkpoint_keys.json): no download, no tensors.

    .venv/bin/python examples/official_key_accounting.py [--keys PATH] [--details]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_policy_memoryvla import MemoryVLAConfig
from lerobot_policy_memoryvla.convert import (
    PUBLISHED_KINDS,
    Checkpoint,
    account,
    expected_shapes,
    infer_config,
)

DEFAULT_KEYS = Path(__file__).resolve().parents[1] / "tests" / "artifacts" / "official_checkpoint_keys.json"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--keys", type=Path, default=DEFAULT_KEYS)
    parser.add_argument("--details", action="store_true", help="print the full accounting of each kind")
    args = parser.parse_args()
    official = json.loads(args.keys.read_text())
    print(
        "| checkpoint | source tensors | mapped | dropped on purpose | fresh on purpose | missing | unexpected | wrong shape |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, source in PUBLISHED_KINDS.items():
        shapes = {f"{sub}.{k}": tuple(v) for sub, keys in official[name].items() for k, v in keys.items()}
        base = MemoryVLAConfig.for_camera(
            "observation.images.image",
            image_size=256,
            preset="paper",
            device="cpu",
            image_key="observation.images.image",
            gripper_index=6,
        )
        config, inferred, assumed = infer_config(source, Checkpoint(shapes, None, {}, None, name), base)
        result = account(source, shapes, expected_shapes(config))
        dropped = sum(len(v) for v in result.dropped.values())
        fresh = sum(len(v) for v in result.fresh.values())
        print(
            f"| {name} | {len(shapes)} | {len(result.mapped)} | {dropped} | {fresh} | {len(result.missing)} "
            f"| {len(result.unexpected)} | {len(result.wrong_shape)} |"
        )
        if args.details:
            print(f"\n{name}: inferred {inferred}\nassumed {assumed}\n{result.report()}\n")


if __name__ == "__main__":
    main()
