"""Convert the authors' MemoryVLA, CogACT and OpenVLA checkpoints into MemoryVLA LeRobot checkpoints.

    python -m lerobot_policy_memoryvla.convert {memoryvla,cogact,openvla} SOURCE OUTPUT [options]

SOURCE is a run folder (``checkpoints/*.pt``, optionally ``config.yaml``/``config.json`` and
``dataset_statistics.json``), a ``.pt`` file, an HF-layout OpenVLA folder (``*.safetensors`` with
``language_model.*`` keys), or a hub id (downloaded through huggingface_hub). OUTPUT becomes a folder that
``lerobot-eval --policy.path=OUTPUT`` and ``lerobot-train --policy.path=OUTPUT`` use as it is.

The rename maps below are the only place that knows the authors' key names. Every source key is mapped,
dropped on purpose (with the reason) or reported as unexpected; every key of our network is filled from
the source, fresh on purpose (with the reason) or reported as missing; shapes are compared before any
tensor is read. The tokenizer is loaded and checked against the LLM before anything is written.
``--dry-run`` stops there: it reads key names and shapes only (the ``.pt`` is memory-mapped, never
loaded), so a 33 GB checkpoint is checked in seconds on a small machine. A real conversion streams the
memory-mapped tensors into ``model.safetensors``.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors import safe_open
from safetensors.torch import save_file

from .action_expert import ActionExpert
from .cognition import PerceptualCompression
from .configuration_memoryvla import TIMESTEP_SPACINGS, MemoryVLAConfig
from .memory import PerceptualCognitiveMemory
from .modeling_memoryvla import MemoryVLA
from .processor_memoryvla import MemoryVLAPromptTokenizerStep, make_memoryvla_pre_post_processors

SOURCES = ("memoryvla", "cogact", "openvla")
# The published checkpoint kinds, as named in the key lists of official_checkpoint_keys.json -> source type.
PUBLISHED_KINDS = {
    "MemoryVLA": "memoryvla",
    "CogACT (DiT-S)": "cogact",
    "CogACT (DiT-B)": "cogact",
    "CogACT (DiT-L)": "cogact",
    "OpenVLA/Prismatic (full)": "openvla",
}
_UNUSED_VIT = "unused: MemoryVLA reads the output of the second-to-last ViT block, before any norm or head"


@dataclass(frozen=True)
class Rule:
    """Source keys matching ``pattern`` (a full-match regex) go to ``target`` (an ``re`` template), or
    are dropped on purpose for ``reason`` when ``target`` is None."""

    pattern: str
    target: str | None
    reason: str = ""
    negate: bool = False  # the authors' gate s weighs x, ours weighs H: 1 - sigmoid(z) = sigmoid(-z)


def vlm_rules(dino_depth: int, siglip_depth: int) -> list[Rule]:
    """The Prismatic DINOv2 + SigLIP VLM shared by all three sources (OpenVLA, CogACT, MemoryVLA)."""
    dino_last, siglip_last = dino_depth - 1, siglip_depth - 1
    return [
        Rule(rf"vision_backbone\.dino_featurizer\.(blocks\.{dino_last}\..+|norm\..+)", None, _UNUSED_VIT),
        Rule(r"vision_backbone\.dino_featurizer\.(.+)", r"cognition.vision_backbone.dino_featurizer.\1"),
        Rule(
            rf"vision_backbone\.siglip_featurizer\.(blocks\.{siglip_last}\..+|norm\..+|attn_pool\..+)",
            None,
            _UNUSED_VIT,
        ),
        Rule(r"vision_backbone\.siglip_featurizer\.(.+)", r"cognition.vision_backbone.siglip_featurizer.\1"),
        Rule(r"projector\.projector\.(\d+)\.(weight|bias)", r"cognition.projector.\1.\2"),
        Rule(
            r"llm_backbone\.llm\.lm_head\.weight", None, "the LM head: MemoryVLA reads the LLM's hidden state"
        ),
        Rule(r"llm_backbone\.llm\.model\.(.+)", r"cognition.llm.\1"),
    ]


# The authors' abbreviations appear only in the converter: per_compr, {per,cog}_mem_bank, gate_fusion_blocks, and the
# DiT's z_embedder, per_token_embedder, norm3 and per_attn.
MEMORY_RULES = [
    Rule(r"per_compr\.excite\.1\.(weight|bias)", r"cognition.perceptual_compression.excite.fc1.\1"),
    Rule(r"per_compr\.excite\.3\.(weight|bias)", r"cognition.perceptual_compression.excite.fc2.\1"),
    Rule(r"per_compr\.(reduce|expand)\.weight", r"cognition.perceptual_compression.\1.weight"),
    *(
        rule
        for theirs, ours in (("per", "perceptual"), ("cog", "cognitive"))
        for rule in (
            Rule(
                rf"{theirs}_mem_bank\.gate_fusion_blocks\.proj\.(weight|bias)",
                rf"memory.{ours}_stream.gate.proj.\1",
                negate=True,
            ),
            Rule(rf"{theirs}_mem_bank\.(.+)", rf"memory.{ours}_stream.\1"),
        )
    ),
]

ACTION_RULES = [
    Rule(
        r"action_model\.net\.history_embedder\..+", None, "CogACT's history embedder, unused in its forward"
    ),
    Rule(r"action_model\.net\.x_embedder\.linear\.(weight|bias)", r"action_expert.net.x_embedder.\1"),
    Rule(
        r"action_model\.net\.per_token_embedder\.linear\.(weight|bias)",
        r"action_expert.net.perception_embedder.\1",
    ),
    Rule(r"action_model\.net\.z_embedder\.(.+)", r"action_expert.net.cognition_embedder.\1"),
    Rule(r"action_model\.net\.blocks\.(\d+)\.norm3\.(.+)", r"action_expert.net.blocks.\1.norm_perception.\2"),
    Rule(
        r"action_model\.net\.blocks\.(\d+)\.per_attn\.(.+)",
        r"action_expert.net.blocks.\1.perception_attention.\2",
    ),
    Rule(r"action_model\.net\.(.+)", r"action_expert.net.\1"),
    Rule(r"ema_diffusion\..+", None, "the EMA copy of the action model (the trained weights are converted)"),
]

# Parts of our network that a source does not have and that start from our initialisation.
FRESH = {
    "memoryvla": [],
    "cogact": [
        (
            r"cognition\.perceptual_compression\..+",
            "SE bottleneck of the perceptual tokens (new in MemoryVLA)",
        ),
        (r"memory\..+", "Perceptual-Cognitive Memory Bank (new in MemoryVLA)"),
        (
            r"action_expert\.net\.(perception_embedder\..+|blocks\.\d+\.(norm_perception|perception_attention)\..+)",
            "perception attention of the DiT (new in MemoryVLA; zero-initialised output)",
        ),
    ],
    "openvla": [
        (
            r"cognition\.perceptual_compression\..+",
            "SE bottleneck of the perceptual tokens (new in MemoryVLA)",
        ),
        (r"memory\..+", "Perceptual-Cognitive Memory Bank (new in MemoryVLA)"),
        (r"action_expert\..+", "the DiT action expert (new: OpenVLA predicts action tokens)"),
    ],
}

# OpenVLA's HF layout (openvla/openvla-7b) -> the Prismatic names the rules above use.
_HF_PROJECTOR = {"fc1": "0", "fc2": "2", "fc3": "4"}
HF_OPENVLA_RENAMES: list[tuple[str, str | Callable]] = [
    (r"^vision_backbone\.featurizer\.", "vision_backbone.dino_featurizer."),
    (r"^vision_backbone\.fused_featurizer\.", "vision_backbone.siglip_featurizer."),
    (r"\.ls(\d)\.scale_factor$", r".ls\1.gamma"),
    (r"^projector\.(fc\d)\.", lambda m: f"projector.projector.{_HF_PROJECTOR[m.group(1)]}."),
    (r"^language_model\.", "llm_backbone.llm."),
]


def rules_for(source: str, shapes: dict[str, tuple]) -> list[Rule]:
    depth = {
        name: 1
        + max(
            (
                int(m.group(1))
                for k in shapes
                if (m := re.match(rf"vision_backbone\.{name}\.blocks\.(\d+)\.", k))
            ),
            default=-1,
        )
        for name in ("dino_featurizer", "siglip_featurizer")
    }
    rules = vlm_rules(depth["dino_featurizer"], depth["siglip_featurizer"])
    if source in ("memoryvla", "cogact"):
        rules += ACTION_RULES
    if source == "memoryvla":
        rules += MEMORY_RULES
    return rules


# Accounting ----------------------------------------------------------------------------------------------


@dataclass
class Accounting:
    """Where every source key went and where every key of our network came from."""

    mapped: dict[str, tuple[str, Rule]] = field(default_factory=dict)  # source key -> (our key, rule)
    dropped: dict[str, list[str]] = field(default_factory=dict)  # reason -> source keys
    fresh: dict[str, list[str]] = field(default_factory=dict)  # reason -> our keys
    missing: list[str] = field(default_factory=list)  # our keys nobody fills
    unexpected: list[str] = field(default_factory=list)  # source keys no rule knows
    wrong_shape: list[tuple[str, str, tuple, tuple]] = field(default_factory=list)  # src, ours, theirs, ours

    @property
    def ok(self) -> bool:
        return not (self.missing or self.unexpected or self.wrong_shape)

    def report(self) -> str:
        lines = [f"mapped: {len(self.mapped)} tensors"]
        for reason, keys in self.dropped.items():
            lines.append(f"dropped on purpose: {len(keys)} ({reason}), e.g. {keys[0]}")
        for reason, keys in self.fresh.items():
            lines.append(f"fresh on purpose: {len(keys)} ({reason}), e.g. {keys[0]}")
        for name, items in (("missing", self.missing), ("unexpected", self.unexpected)):
            lines.append(f"{name}: {len(items)}" + (f": {items[:20]}" if items else ""))
        lines.append(f"wrong shape: {len(self.wrong_shape)}")
        lines += [f"  {src} -> {ours}: source {a}, expected {b}" for src, ours, a, b in self.wrong_shape[:20]]
        return "\n".join(lines)


def account(source: str, shapes: dict[str, tuple], expected: dict[str, tuple]) -> Accounting:
    """Maps ``shapes`` (source key -> shape) onto ``expected`` (our key -> shape)."""
    result = Accounting()
    rules = rules_for(source, shapes)
    for key in shapes:
        rule = next((r for r in rules if re.fullmatch(r.pattern, key)), None)
        if rule is None:
            result.unexpected.append(key)
        elif rule.target is None:
            result.dropped.setdefault(rule.reason, []).append(key)
        else:
            ours = re.sub(rf"^{rule.pattern}$", rule.target, key)
            if ours not in expected:
                result.unexpected.append(key)
                continue
            result.mapped[key] = (ours, rule)
            if tuple(shapes[key]) != tuple(expected[ours]):
                result.wrong_shape.append((key, ours, tuple(shapes[key]), tuple(expected[ours])))
    filled = {ours for ours, _ in result.mapped.values()}
    for key in expected:
        if key in filled:
            continue
        reason = next((why for pattern, why in FRESH[source] if re.fullmatch(pattern, key)), None)
        if reason is None:
            result.missing.append(key)
        else:
            result.fresh.setdefault(reason, []).append(key)
    return result


# Reading sources -----------------------------------------------------------------------------------------


@dataclass
class Checkpoint:
    """A source checkpoint: tensor shapes up front, tensors read one by one (memory-mapped)."""

    shapes: dict[str, tuple]
    read: Callable[[str], torch.Tensor]
    config: dict[str, Any]  # the run's config.yaml / config.json, flattened; {} when absent
    statistics: dict[str, Any] | None  # dataset_statistics.json
    origin: str
    tokenizer: Path | None = None  # a folder of the source that holds a tokenizer (HF files)


# Files that make a folder a tokenizer transformers can load.
_TOKENIZER_FILES = ("tokenizer.json", "tokenizer.model", "tokenizer_config.json")


def _tokenizer_folder(folder: Path) -> Path | None:
    return folder if any((folder / name).is_file() for name in _TOKENIZER_FILES) else None


def _flatten(tree: dict, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _read_run_config(folder: Path) -> dict[str, Any]:
    for name in ("config.yaml", "config.json"):
        path = folder / name
        if path.is_file():
            if name.endswith(".yaml"):
                import yaml

                return _flatten(yaml.safe_load(path.read_text()) or {})
            return _flatten(json.loads(path.read_text()))
    return {}


def _run_folder_of(pt_file: Path) -> Path:
    """The authors keep config.yaml and dataset_statistics.json two folders above the .pt."""
    return pt_file.parent.parent if pt_file.parent.name == "checkpoints" else pt_file.parent


def open_checkpoint(source: str | Path) -> Checkpoint:
    """Opens a run folder, a .pt file, an HF-layout folder or a hub id, reading shapes only."""
    path = Path(source).expanduser()
    if not path.exists():
        path = _download(str(source))
    if path.is_dir():
        pts = sorted(path.glob("checkpoints/*.pt")) or sorted(path.glob("*.pt"))
        if len(pts) > 1:
            raise ValueError(f"{path} holds several checkpoints; pass one of them: {[str(p) for p in pts]}")
        if not pts:
            return _open_safetensors_folder(path)
        path = pts[0]
    if path.suffix != ".pt":
        raise ValueError(f"{path}: expected a .pt file, a run folder or an HF-layout folder.")
    state = torch.load(path, map_location="cpu", mmap=True, weights_only=True)  # nothing is read yet
    model = state.get("model", state) if isinstance(state, dict) else None
    if not isinstance(model, dict):
        raise ValueError(
            f"{path} does not hold {{'model': {{submodule: state_dict}}}} (got {type(state).__name__})."
        )
    tensors = {
        f"{sub}.{k}": v
        for sub, sd in model.items()
        if isinstance(sd, dict)
        for k, v in sd.items()
        if isinstance(v, torch.Tensor)
    }
    run = _run_folder_of(path)
    statistics_file = run / "dataset_statistics.json"
    return Checkpoint(
        shapes={k: tuple(v.shape) for k, v in tensors.items()},
        read=tensors.__getitem__,
        config=_read_run_config(run),
        statistics=json.loads(statistics_file.read_text()) if statistics_file.is_file() else None,
        origin=str(path),
        tokenizer=_tokenizer_folder(run),
    )


def _open_safetensors_folder(folder: Path) -> Checkpoint:
    files = sorted(folder.glob("*.safetensors"))
    if not files:
        raise FileNotFoundError(f"{folder} has no checkpoints/*.pt, *.pt or *.safetensors files.")
    handles, shapes, where = [], {}, {}
    for file in files:
        handle = safe_open(file, "pt")
        handles.append(handle)
        for key in handle.keys():  # noqa: SIM118 (safe_open is not iterable)
            name = key
            for pattern, replacement in HF_OPENVLA_RENAMES:
                name = re.sub(pattern, replacement, name)
            shapes[name] = tuple(handle.get_slice(key).get_shape())
            where[name] = (handle, key)
    statistics_file = folder / "dataset_statistics.json"
    return Checkpoint(
        shapes=shapes,
        read=lambda name: where[name][0].get_tensor(where[name][1]),
        config=_read_run_config(folder),
        statistics=json.loads(statistics_file.read_text()) if statistics_file.is_file() else None,
        origin=str(folder),
        tokenizer=_tokenizer_folder(folder),
    )


def _download(repo_id: str) -> Path:
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(repo_id, allow_patterns=["*.pt", "*.safetensors", "*.json", "*.yaml"]))
    except Exception as error:
        raise FileNotFoundError(
            f"{repo_id!r} is neither a local path nor a hub repository that could be downloaded ({error})."
        ) from error


# The configuration a checkpoint implies --------------------------------------------------------------------

# DiT heads of the published sizes (hidden -> heads); CogACT-S/B/L and MemoryVLA's DiT-L.
_DIT_HEADS = {384: 4, 768: 12, 1024: 16}
# Run-config names of the authors' code that set one of our fields (the tensors cannot tell them), and how
# their values translate: consolidation "tome" (token merging) is our "merge".
_RUN_CONFIG_FIELDS: dict[str, tuple[str, Callable[[Any], Any]]] = {
    "mem_length": ("memory_length", int),
    "repeated_diffusion_steps": ("repeated_diffusion_steps", int),
    "update_fused": ("memory_write", lambda fused: "fused" if fused else "raw"),
    "consolidate_type": ("memory_consolidation", {"tome": "merge", "fifo": "fifo"}.__getitem__),
}
# Run-config names that the tensors also determine: a run config that contradicts them is an error.
_RUN_CONFIG_CHECKS = {
    "fusion_type": "memory_fusion",
    "use_timestep_pe": "memory_timestep_encoding",
    "retrieval_layers": "n_retrieval_layers",
}


def run_config_value(config: dict[str, Any], name: str) -> Any:
    """The value of ``name`` in a flattened run config, at the top level or nested (``vla.mem_length``);
    None when absent. Two different values under different parents are an error."""
    values = {repr(v): v for k, v in config.items() if k == name or k.endswith(f".{name}")}
    if len(values) > 1:
        raise ValueError(f"The run config sets {name!r} to several values: {sorted(values)}.")
    return next(iter(values.values()), None)


def _from_run_config(config: dict[str, Any], inferred: dict[str, Any]) -> dict[str, Any]:
    """Our fields that the run config sets; checks it against what the tensors determined."""
    fields = {}
    for name, (ours, translate) in _RUN_CONFIG_FIELDS.items():
        value = run_config_value(config, name)
        if value is None:
            continue
        try:
            fields[ours] = translate(value)
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(f"The run config's {name}={value!r} has no MemoryVLA equivalent.") from error
    for name, ours in _RUN_CONFIG_CHECKS.items():
        value = run_config_value(config, name)
        if value is not None and ours in inferred and value != inferred[ours]:
            raise ValueError(
                f"The run config says {name}={value!r}, but the checkpoint's tensors hold {ours}="
                f"{inferred[ours]!r}: the config.yaml/config.json beside the checkpoint is not its own."
            )
    return fields


def _count(shapes: dict, pattern: str) -> int:
    return len({m.group(1) for k in shapes if (m := re.match(pattern, k))})


def infer_config(
    source: str, checkpoint: Checkpoint, base: MemoryVLAConfig
) -> tuple[MemoryVLAConfig, dict[str, Any], dict[str, Any]]:
    """``base`` with every size the tensors determine; returns (config, inferred, assumed)."""
    shapes, inferred = checkpoint.shapes, {}
    llm = dict(base.llm_config)
    if (embed := shapes.get("llm_backbone.llm.model.embed_tokens.weight")) is not None:
        llm["vocab_size"], llm["hidden_size"] = embed
        llm["num_hidden_layers"] = _count(shapes, r"llm_backbone\.llm\.model\.layers\.(\d+)\.")
        llm["intermediate_size"] = shapes["llm_backbone.llm.model.layers.0.mlp.gate_proj.weight"][0]
        inferred["llm_config"] = {
            k: llm[k] for k in ("vocab_size", "hidden_size", "num_hidden_layers", "intermediate_size")
        }
    if (x_in := shapes.get("action_model.net.x_embedder.linear.weight")) is not None:
        hidden, inferred["action_dim"] = x_in
        inferred["dit_hidden_size"] = hidden
        inferred["dit_depth"] = _count(shapes, r"action_model\.net\.blocks\.(\d+)\.")
        inferred["chunk_size"] = shapes["action_model.net.positional_embedding"][0] - 1
        inferred["dit_mlp_ratio"] = shapes["action_model.net.blocks.0.mlp.fc1.weight"][0] / hidden
    if (expand := shapes.get("per_compr.expand.weight")) is not None:
        inferred["perceptual_dim"] = expand[0]
        inferred["perceptual_squeeze_dim"] = shapes["per_compr.excite.1.weight"][0]
    if source == "memoryvla":
        inferred["n_retrieval_layers"] = _count(shapes, r"cog_mem_bank\.retrieval_blocks\.(\d+)\.")
        inferred["memory_timestep_encoding"] = any(
            k.startswith("cog_mem_bank.timestep_encoder.") for k in shapes
        )
        inferred["memory_fusion"] = (
            "gate" if "cog_mem_bank.gate_fusion_blocks.proj.weight" in shapes else "add"
        )
    from_run = _from_run_config(checkpoint.config, inferred)
    overrides = {k: v for k, v in inferred.items() if k not in ("llm_config", "action_dim")} | from_run
    assumed = {}
    if "dit_hidden_size" in inferred:
        hidden = inferred["dit_hidden_size"]
        if hidden in _DIT_HEADS:  # a published size
            overrides["dit_num_heads"] = inferred["dit_num_heads"] = _DIT_HEADS[hidden]
        else:  # the shapes do not tell the heads: the base config's when they divide the width
            heads = base.dit_num_heads if hidden % base.dit_num_heads == 0 else max(1, hidden // 64)
            overrides["dit_num_heads"] = assumed["dit_num_heads"] = heads
    names = ("memory_length", "memory_num_heads", "memory_consolidation", "memory_write", "n_action_steps")
    assumed |= {name: getattr(base, name) for name in names if name not in overrides}
    assumed["llm num_attention_heads"] = llm.get("num_attention_heads")
    config = replace(base, **overrides, llm_config=llm)
    action_dim = inferred.get("action_dim", base.action_dim)
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (action_dim,))}
    inferred |= {f"{k} (run config)": v for k, v in from_run.items()}
    return config, inferred, assumed


def expected_shapes(config: MemoryVLAConfig) -> dict[str, tuple]:
    """Our network's state-dict shapes for ``config``, built on the meta device (no memory)."""
    with torch.device("meta"):
        model = MemoryVLA(config, load_pretrained_weights=False)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


# Writing the LeRobot checkpoint ----------------------------------------------------------------------------


def _fresh_tensors(config: MemoryVLAConfig, keys: list[str], seed: int) -> dict[str, torch.Tensor]:
    """Our initialisation of the fresh parts, building only the sub-modules that hold ``keys``."""
    with torch.device("meta"):
        meta = MemoryVLA(config, load_pretrained_weights=False)
    builders = {
        "cognition.perceptual_compression.": lambda: PerceptualCompression(
            meta.cognition.vision_backbone.embed_dim, config.perceptual_dim, config.perceptual_squeeze_dim
        ),
        "memory.": lambda: PerceptualCognitiveMemory.from_config(
            config, meta.cognition.num_perceptual_tokens
        ),
        "action_expert.": lambda: ActionExpert.from_config(config),
    }
    out = {}
    torch.manual_seed(seed)
    for prefix, build in builders.items():
        wanted = [k for k in keys if k.startswith(prefix)]
        if wanted:
            state = build().state_dict()
            out.update({k: state[k[len(prefix) :]] for k in wanted})
    return out


def pick_dataset_key(statistics: dict[str, Any] | None, dataset_key: str | None) -> str | None:
    """Which dataset of ``dataset_statistics.json`` the checkpoint is for: ``dataset_key``, or the only one."""
    if statistics is None:
        return dataset_key
    if dataset_key is None:
        if len(statistics) != 1:
            raise ValueError(
                f"dataset_statistics.json has several datasets {sorted(statistics)}: choose one with --dataset-key."
            )
        return next(iter(statistics))
    if dataset_key not in statistics:
        raise KeyError(
            f"--dataset-key {dataset_key!r} is not in dataset_statistics.json ({sorted(statistics)})."
        )
    return dataset_key


def lerobot_stats(statistics: dict[str, Any] | None, dataset_key: str | None) -> dict | None:
    """The action statistics of one dataset of ``dataset_statistics.json``, in LeRobot's layout."""
    if statistics is None:
        return None
    action = statistics[pick_dataset_key(statistics, dataset_key)]["action"]
    return {
        "action": {
            k: np.asarray(action[k], dtype=np.float32) for k in ("mean", "std", "min", "max", "q01", "q99")
        }
    }


def convert(
    source: str,
    checkpoint: Checkpoint,
    output: Path,
    base: MemoryVLAConfig,
    dataset_key: str | None = None,
    dry_run: bool = False,
    seed: int = 0,
    log: Callable[[str], None] = print,
) -> Accounting:
    """Accounts for every key and, unless ``dry_run``, writes the LeRobot checkpoint to ``output``."""
    config, inferred, assumed = infer_config(source, checkpoint, base)
    log(f"source: {checkpoint.origin} ({source}, {len(checkpoint.shapes)} tensors)")
    log("inferred from the tensors: " + ", ".join(f"{k}={v}" for k, v in inferred.items()))
    log("assumed (paper defaults or --preset): " + ", ".join(f"{k}={v}" for k, v in assumed.items()))
    accounting = account(source, checkpoint.shapes, expected_shapes(config))
    log(accounting.report())
    if not accounting.ok:
        raise ConversionError(accounting)
    # The processors, with the tokenizer (which may have to be fetched), before any tensor is written.
    stats = lerobot_stats(checkpoint.statistics, dataset_key)
    pipelines = make_memoryvla_pre_post_processors(config, dataset_stats=stats)
    check_tokenizer(pipelines[0], config)
    log(f"tokenizer: {config.tokenizer_name_or_path or 'the built-in byte-level one'}")
    if dry_run:
        return accounting
    tensors = {}
    for key, (ours, rule) in accounting.mapped.items():
        value = checkpoint.read(key)
        tensors[f"model.{ours}"] = (-value if rule.negate else value).contiguous()
    fresh = _fresh_tensors(config, [k for keys in accounting.fresh.values() for k in keys], seed)
    tensors.update({f"model.{k}": v.contiguous() for k, v in fresh.items()})
    output.mkdir(parents=True, exist_ok=True)
    save_file(tensors, output / "model.safetensors")  # streams the memory-mapped tensors
    config._save_pretrained(output)
    for pipeline in pipelines:
        pipeline.save_pretrained(output)
    log(f"wrote {output} ({sum(v.numel() for v in tensors.values()) / 1e6:.1f}M parameters)")
    if stats is None:
        log(
            "no dataset_statistics.json: the processors hold no action statistics; fine-tune on a dataset first."
        )
    return accounting


def check_tokenizer(preprocessor, config: MemoryVLAConfig) -> None:
    """The prompt tokenizer fits the LLM: every id it can produce has a row in the embedding."""
    step = next(s for s in preprocessor.steps if isinstance(s, MemoryVLAPromptTokenizerStep))
    rows = int(config.llm_config["vocab_size"])
    if step.vocab_size > rows:
        raise ValueError(
            f"The tokenizer {config.tokenizer_name_or_path!r} has {step.vocab_size} tokens but the checkpoint's "
            f"LLM embeds {rows}: it is not this model's tokenizer (pass the right one with --tokenizer)."
        )


class ConversionError(RuntimeError):
    def __init__(self, accounting: Accounting):
        self.accounting = accounting
        problems = [
            f"{len(accounting.missing)} missing ({accounting.missing[:5]})" if accounting.missing else "",
            f"{len(accounting.unexpected)} unexpected ({accounting.unexpected[:5]})"
            if accounting.unexpected
            else "",
            f"{len(accounting.wrong_shape)} of the wrong shape ({accounting.wrong_shape[:3]})"
            if accounting.wrong_shape
            else "",
        ]
        super().__init__("Conversion refused: " + "; ".join(p for p in problems if p))


# What a converted MemoryVLA checkpoint sends to the env for the dataset's gripper values (the RLDS convention
# of the authors' data: 0 closed, 1 open), by the dataset it was trained on (a substring of its key in
# dataset_statistics.json): LeRobot's LIBERO env closes at +1 and opens at -1 (the authors' LIBERO client
# maps 1 -> -1 and 0 -> +1); SimplerEnv's WidowX opens at +1 and closes at -1. Other datasets (Fractal: the
# Google robot's SimplerEnv controller is not a simple mapping) keep the dataset's values.
GRIPPER_ENV_VALUES = {"libero": (1.0, -1.0), "bridge": (-1.0, 1.0)}


def default_gripper_env_values(source: str, dataset_key: str | None) -> tuple[float, float] | None:
    if source != "memoryvla" or dataset_key is None:
        return None
    return next((v for name, v in GRIPPER_ENV_VALUES.items() if name in dataset_key.lower()), None)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_policy_memoryvla.convert",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("source_type", choices=SOURCES)
    parser.add_argument("source", help="run folder, .pt file, HF-layout folder or hub id")
    parser.add_argument("output", type=Path, help="folder for the LeRobot checkpoint")
    parser.add_argument("--dry-run", action="store_true", help="only account for keys and shapes")
    parser.add_argument(
        "--preset", default="paper", help="base configuration for what the tensors leave open"
    )
    parser.add_argument(
        "--camera-key", default="observation.images.image", help="the env/dataset camera (LIBERO's)"
    )
    parser.add_argument("--image-size", type=int, default=256, help="side of that camera's frames")
    parser.add_argument(
        "--gripper-index", type=int, default=6, help="gripper dimension of the action (-1: none)"
    )
    parser.add_argument("--n-action-steps", type=int, default=8, help="actions executed per model call")
    parser.add_argument(
        "--gripper-env-values",
        type=float,
        nargs=2,
        metavar=("LOW", "HIGH"),
        help="values sent to the env for a gripper at the low / high end of the dataset range (the authors' "
        "data: 0 closed, 1 open). Default for memoryvla, by --dataset-key: LIBERO 1 -1 (LeRobot's LIBERO env "
        "closes at +1), Bridge -1 1 (SimplerEnv's WidowX opens at +1), others the dataset's own values; "
        "cogact/openvla: the dataset's own values (their processors are replaced by fine-tuning)",
    )
    parser.add_argument("--dataset-key", help="which dataset of dataset_statistics.json normalises actions")
    parser.add_argument(
        "--tokenizer", help="tokenizer folder or hub id (default: the source folder's own, else the preset's)"
    )
    parser.add_argument("--memory-length", type=int, help="memory_length (L), when the run config lacks it")
    parser.add_argument(
        "--timestep-spacing",
        choices=TIMESTEP_SPACINGS,
        help="DDIM timesteps; default for memoryvla/cogact: the authors' 'leading' (90, 80, ..., 0), for "
        "openvla (a new DiT) this project's default",
    )
    parser.add_argument(
        "--clip-sample",
        action=argparse.BooleanOptionalAction,
        help="clip each predicted clean chunk to [-1, 1]; default for memoryvla/cogact: off, as the authors",
    )
    args = parser.parse_args(argv)

    checkpoint = open_checkpoint(args.source)
    dataset_key = pick_dataset_key(checkpoint.statistics, args.dataset_key)
    options = {
        "preset": args.preset,
        "image_key": args.camera_key,
        "gripper_index": None if args.gripper_index < 0 else args.gripper_index,
        "n_action_steps": args.n_action_steps,
        "gripper_env_values": (
            tuple(args.gripper_env_values)
            if args.gripper_env_values is not None
            else default_gripper_env_values(args.source_type, dataset_key)
        ),
        "converted_from": f"{args.source_type}:{args.source}",
    }
    trained_dit = args.source_type in ("memoryvla", "cogact")  # sampled with the authors' DDIM
    if args.timestep_spacing or trained_dit:
        options["timestep_spacing"] = args.timestep_spacing or "leading"
    if args.clip_sample is not None or trained_dit:
        options["clip_sample"] = bool(args.clip_sample)
    tokenizer = args.tokenizer or checkpoint.tokenizer
    if tokenizer:
        options["tokenizer_name_or_path"] = str(tokenizer)
    if args.memory_length:
        options["memory_length"] = args.memory_length
    print(
        f"gripper for {dataset_key or 'an unnamed dataset'}: the dataset's low / high values are sent as "
        f"{options['gripper_env_values'] or 'themselves'}"
    )
    base = MemoryVLAConfig.for_camera(args.camera_key, image_size=args.image_size, **options)
    try:
        convert(args.source_type, checkpoint, args.output, base, dataset_key, dry_run=args.dry_run)
    except ConversionError as error:
        print(error, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
