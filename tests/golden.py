"""Pinned outputs of the tiny preset: the only guard against silent drift of the network, since timm,
transformers and diffusers are not pinned exactly (their init, kernels or defaults may change).

``tests/test_golden.py`` recomputes :func:`compute` and compares it with ``tests/artifacts/golden_tiny.safetensors``.
When a change of the outputs is intended (or a dependency moved them for a reason you understand),
regenerate the file and say why:

    .venv/bin/python tests/golden.py --reason "DiT init changed to ..."

The script prints how far each output moved and stores the reason and the library versions in the
file's metadata.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import os
import sys
from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).parent))
from helpers import episode, make_policy, prepared, rollout, training_batch  # noqa: E402

ARTIFACT = Path(__file__).parent / "artifacts" / "golden_tiny.safetensors"
LIBRARIES = ("torch", "timm", "transformers", "diffusers", "lerobot", "torchvision")


def library_versions() -> dict[str, str]:
    return {name: importlib.metadata.version(name) for name in LIBRARIES}


def compute() -> dict[str, torch.Tensor]:
    """Actions of a short two-row episode (fixed sampler noise, bank filling up and consolidating), one
    predicted chunk, and one training loss (augmentation, diffusion noise and CFG dropout from seed 0)."""
    policy = make_policy(seed=0, memory_length=2).eval()
    actions = rollout(policy, episode(policy, 12, batch_size=2, seed=0))  # [2, 12, 7]: 3 model calls
    chunk = policy.predict_action_chunk(episode(policy, 1, batch_size=2, seed=50)[0])  # [2, 8, 7]
    policy.train()
    policy.config.augment_images = True
    torch.manual_seed(0)
    loss, _ = policy.forward(prepared(policy, training_batch(policy.config, batch_size=2, seed=1)))
    return {"actions": actions, "chunk": chunk, "loss": loss.detach().reshape(1)}


def load() -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(ARTIFACT, "pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata() or {}  # noqa: SIM118 (safe_open is not iterable)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--reason", required=True, help="why the pinned outputs change (stored in the file)")
    args = parser.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    new = compute()
    if ARTIFACT.exists():
        old, meta = load()
        print(f"previous: {meta.get('reason', '?')} ({meta.get('created', '?')})")
        for name, value in new.items():
            if name in old and old[name].shape == value.shape:
                print(f"  {name}: max |change| {(value - old[name]).abs().max().item():.3g}")
            else:
                print(f"  {name}: new or reshaped {tuple(value.shape)}")
    meta = {
        "reason": args.reason,
        "created": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        **library_versions(),
    }
    ARTIFACT.parent.mkdir(exist_ok=True)
    save_file({k: v.contiguous() for k, v in new.items()}, ARTIFACT, metadata=meta)
    print(f"wrote {ARTIFACT} ({', '.join(f'{k}={v}' for k, v in meta.items())})")


if __name__ == "__main__":
    main()
