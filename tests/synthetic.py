"""Synthetic checkpoints with exactly the authors' key names (tests/artifacts/official_checkpoint_keys.json,
fewer blocks) at the tiny preset's sizes, in the authors' run-folder layout."""

import json
import re
from pathlib import Path

import timm
import torch
from transformers import AutoConfig, LlamaForCausalLM

from lerobot_policy_memoryvla.convert import PUBLISHED_KINDS
from lerobot_policy_memoryvla.convert import main as convert_main
from lerobot_policy_memoryvla.presets import PRESETS

ROOT = Path(__file__).parents[1]
# The published key -> shape lists of the authors' checkpoints (facts about those files, kept with the tests).
OFFICIAL_KEYS = ROOT / "tests" / "artifacts" / "official_checkpoint_keys.json"
OFFICIAL = json.loads(OFFICIAL_KEYS.read_text())
KINDS = PUBLISHED_KINDS
TINY = PRESETS["tiny"]
DC, DP, SQ, H, CHUNK = 64, 32, 8, 64, 8  # tiny LLM width, perceptual dim, SE squeeze, DiT width, chunk


def pattern(key: str) -> str:
    return re.sub(r"\.\d+\.", ".N.", key)


def official_shapes(kind: str) -> dict[str, tuple]:
    return {f"{sub}.{k}": tuple(v) for sub, keys in OFFICIAL[kind].items() for k, v in keys.items()}


# Per sub-module, the paper's dimensions -> the tiny preset's (first matching key pattern wins).
_TINY_DIMS = [
    (r"per_compr\..+", {512: 2 * DP, 2176: 64, 32: SQ, 256: DP}),
    (r"cog_mem_bank\..+", {4096: DC, 16384: 4 * DC, 8192: 2 * DC, 1024: DC // 4}),
    (r"per_mem_bank\..+", {256: DP, 1024: 4 * DP, 512: 2 * DP, 64: DP // 4}),
    (r"projector\..+", {2176: 64, 8704: 256, 4096: DC}),
    (r"action_model\.net\.z_embedder\..+", {4096: DC, 1024: H, 384: H, 768: H}),
    (r"action_model\.net\.per_token_embedder\..+", {1024: H, 256: DP}),
    (r"action_model\.net\.t_embedder\..+", {1024: H, 384: H, 768: H}),  # 256 sinusoid frequencies stay
    (
        r"action_model\..+",
        {
            1024: H,
            384: H,
            768: H,
            3072: 3 * H,
            1152: 3 * H,
            2304: 3 * H,
            4096: 4 * H,
            1536: 4 * H,
            17: CHUNK + 1,
        },
    ),
]


def _tiny_shape(key: str, shape: tuple, kind: str) -> tuple:
    if kind == "CogACT (DiT-B)" and key.endswith(("mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight")):
        shape = tuple(4096 if d == 3072 else 1024 if d == 768 else d for d in shape)  # B: 3072 is 4H
    table = next(dims for regex, dims in _TINY_DIMS if re.fullmatch(regex, key))
    return tuple(table.get(d, d) for d in shape)


def synthetic_checkpoint(kind: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """The authors' key names at tiny size: timm / transformers make the backbones (their names are
    timm's and HF's), the rest follows the official key list with two blocks."""
    g = torch.Generator().manual_seed(seed)
    out = {}
    for name, prefix in (("dino", "dino_featurizer"), ("siglip", "siglip_featurizer")):
        model = timm.create_model(
            TINY[f"{name}_backbone"], pretrained=False, num_classes=0, **TINY[f"{name}_kwargs"]
        )
        out.update({f"vision_backbone.{prefix}.{k}": v for k, v in model.state_dict().items()})
    llm = LlamaForCausalLM(AutoConfig.for_model(**TINY["llm_config"]))
    out.update({f"llm_backbone.llm.{k}": v for k, v in llm.state_dict().items()})
    for key, shape in official_shapes(kind).items():
        if key.startswith(("vision_backbone.", "llm_backbone.")):
            continue
        block = re.search(r"blocks\.(\d+)\.", key)
        if block and int(block.group(1)) >= 2:
            continue
        out[key] = torch.randn(_tiny_shape(key, shape, kind), generator=g) * 0.2
    for name, value in out.items():  # random values everywhere (timm zero-inits some)
        out[name] = torch.randn(value.shape, generator=g) * 0.1 + (
            1.0 if name.endswith("norm.weight") else 0.0
        )
    return out


def save_run(folder: Path, tensors: dict[str, torch.Tensor], statistics: dict | None = None) -> Path:
    """The authors' run-folder layout: checkpoints/step-*.pt with {"model": {submodule: state_dict}}."""
    model: dict[str, dict] = {}
    for key, value in tensors.items():
        sub, rest = key.split(".", 1)
        model.setdefault(sub, {})[rest] = value
    (folder / "checkpoints").mkdir(parents=True)
    torch.save({"model": model}, folder / "checkpoints" / "step-000100-epoch-01-loss=0.1000.pt")
    if statistics is not None:
        (folder / "dataset_statistics.json").write_text(json.dumps(statistics))
    return folder


STATS = {
    "libero_spatial_no_noops": {
        "action": {
            "mean": [0.0] * 7,
            "std": [1.0] * 7,
            "min": [-1.0] * 6 + [0.0],
            "max": [1.0] * 6 + [1.0],
            "q01": [-0.5] * 6 + [0.0],
            "q99": [0.5] * 6 + [1.0],
            "mask": [True] * 6 + [False],
        }
    }
}


def convert_cli(kind: str, source: Path, output: Path, *extra: str) -> int:
    """``python -m lerobot_policy_memoryvla.convert`` for the tiny preset and the helpers' camera."""
    args = [kind, str(source), str(output), "--preset", "tiny", "--camera-key", "observation.image"]
    return convert_main([*args, "--image-size", "64", "--n-action-steps", "4", *extra])
