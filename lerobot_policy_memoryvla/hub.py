"""Hub helpers, the package's lowest floor (it imports nothing of the package): locating checkpoint files
(local folder or hub id), loading transformers parts with an error that says where it looked, and our
model card.

LeRobot's card template only knows its in-tree policies; ``MemoryVLAPolicy.generate_model_card`` uses
:func:`model_card` instead, so ``--policy.push_to_hub=true`` publishes what the model is, its memory
configuration, where its weights started, what it was trained on and how to evaluate it.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from huggingface_hub import ModelCard, ModelCardData, constants, hf_hub_download
from huggingface_hub.errors import RemoteEntryNotFoundError

# The keyword arguments of `from_pretrained` that say where and how to read from the hub.
HUB_KWARGS = ("revision", "cache_dir", "force_download", "proxies", "token", "local_files_only")


def checkpoint_file(name_or_path, filename: str, **hub_kwargs) -> Path | None:
    """Local path of ``filename`` in a checkpoint folder or hub repository; None when it has no such file."""
    if Path(name_or_path).is_dir():
        path = Path(name_or_path) / filename
        return path if path.is_file() else None
    try:
        return Path(hf_hub_download(repo_id=str(name_or_path), filename=filename, **hub_kwargs))
    except RemoteEntryNotFoundError:
        return None


def load_pretrained(loader, name_or_path: str, what: str, **kwargs):
    """``loader(name_or_path, **kwargs)`` (a transformers ``from_pretrained``) with an error that says which
    path was tried and whether the hub could have been asked, instead of a bare "can't connect"."""
    try:
        return loader(name_or_path, **kwargs)
    except (OSError, ValueError) as error:  # transformers' errors for a bad id, a miss, an empty folder
        path = Path(name_or_path).expanduser()
        if path.is_dir():
            where = f"the local directory {str(path)!r} holds no loadable {what}"
        elif path.exists():
            where = f"{str(path)!r} is a file, not a directory"
        else:
            where = f"{name_or_path!r} is not a local directory, so it was taken as a hub id"
        hub = (
            "the Hugging Face hub is switched off (HF_HUB_OFFLINE=1)"
            if constants.HF_HUB_OFFLINE
            else "the Hugging Face hub was not reachable or has no such repository"
        )
        raise OSError(
            f"Could not load the {what} from {name_or_path!r}: {where}, and {hub}. Point it at a local "
            f"directory written by `save_pretrained` (or a hub snapshot in the cache). "
            f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        ) from error


CITATION = """@inproceedings{shi2026memoryvla,
  title     = {MemoryVLA: Perceptual-Cognitive Memory in Vision-Language-Action Models for Robotic Manipulation},
  author    = {Shi, Hao and Xie, Bin and Liu, Yingfei and Sun, Lin and Liu, Fengrong and Wang, Tiancai and
               Zhou, Erjin and Fan, Haoqiang and Zhang, Xiangyu and Huang, Gao},
  booktitle = {International Conference on Learning Representations (ICLR)},
  year      = {2026}
}"""


def _starting_weights(config) -> str:
    if config.converted_from:
        return f"converted from the authors' checkpoint `{config.converted_from}`"
    parts = []
    if config.pretrained_vlm:
        parts.append(f"VLM from `{config.pretrained_vlm}`")
    if config.pretrained_action_expert:
        parts.append(f"action expert from `{config.pretrained_action_expert}`")
    if config.pretrained_path:
        parts.append(f"fine-tuned from `{config.pretrained_path}`")
    if parts:
        return "; ".join(parts)
    if config.llm_name_or_path or config.dino_weights:
        return (
            f"backbones `{config.dino_backbone}` + `{config.siglip_backbone}` and LLM "
            f"`{config.llm_name_or_path}` (not the paper's starting point)"
        )
    return "random initialisation"


def model_card(
    config,
    repo_id: str | None = None,
    dataset_repo_id: str | None = None,
    steps: int | None = None,
    batch_size: int | None = None,
    license: str | None = None,
    tags: list[str] | None = None,
    eval_info: dict[str, Any] | None = None,
) -> ModelCard:
    """The model card of a MemoryVLA checkpoint. ``eval_info``: lerobot-eval's ``eval_info.json``."""
    data = ModelCardData(
        license=license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted({*(tags or []), "robotics", "lerobot", "memoryvla", "vision-language-action"}),
        datasets=[dataset_repo_id] if dataset_repo_id else None,
    )
    name = repo_id or "a MemoryVLA checkpoint"
    memory = {
        "memory type": config.memory_type,
        "memory_length (L, entries per stream)": config.memory_length,
        "history window (frames)": config.memory_window,
        "stride (dataset frames per entry)": config.memory_stride,
        "retrieval layers / heads": f"{config.n_retrieval_layers} / {config.memory_num_heads}",
        "timestep encoding": config.memory_timestep_encoding,
        "fusion": config.memory_fusion,
        "consolidation": config.memory_consolidation,
        "written to the bank": config.memory_write,
    }
    network = {
        "preset": config.preset,
        "vision": f"{config.dino_backbone} + {config.siglip_backbone} at {config.image_size} px",
        "LLM": config.llm_name_or_path or f"{config.llm_config.get('model_type')} (config in the checkpoint)",
        "action expert": f"DiT {config.dit_depth} x {config.dit_hidden_size}, {config.dit_num_heads} heads",
        "action chunk": f"{config.chunk_size} steps, {config.n_action_steps} executed per call"
        + (" (adaptive ensemble)" if config.action_ensemble else ""),
        "sampling": f"DDIM {config.num_inference_steps} steps, CFG {config.cfg_scale}",
    }
    training = {
        "starting weights": _starting_weights(config),
        "dataset": f"`{dataset_repo_id}`" if dataset_repo_id else "not recorded",
        "steps": steps if steps is not None else "not recorded",
        "batch size (history windows)": batch_size if batch_size is not None else "not recorded",
    }

    def table(rows: dict) -> str:
        return "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows.items())

    if eval_info and "overall" in eval_info:
        overall = eval_info["overall"]
        evaluation = (
            f"lerobot-eval: success {overall.get('pc_success')}% over {overall.get('n_episodes')} episodes"
            + "".join(
                f"\n- {task.get('task_group', task.get('task'))}: {task['metrics'].get('pc_success')}%"
                for task in eval_info.get("per_task", [])
                if isinstance(task, dict) and "metrics" in task
            )
        )
    else:
        evaluation = "No evaluation results were recorded with this upload."
    camera = config.camera_key
    content = f"""---
{data.to_yaml()}
---

# {name}

[MemoryVLA](https://arxiv.org/abs/2508.19236) (Shi et al., ICLR 2026): a vision-language-action model
with a Perceptual-Cognitive Memory Bank for long-horizon, non-Markovian manipulation, trained with
[LeRobot](https://github.com/huggingface/lerobot) and the `lerobot_policy_memoryvla` plugin. The VLM
encodes the current frame of `{camera}` and the instruction into perceptual tokens and a cognitive token;
the memory bank retrieves, fuses and consolidates past entries; a diffusion transformer predicts the
action chunk. The bank is recurrent policy state: `policy.reset()` clears it between episodes.

## Network
{table(network)}

## Memory
{table(memory)}

## Training
{table(training)}

## Evaluation
{evaluation}

## Use
The policy type `memoryvla` comes from the LeRobot plugin `lerobot_policy_memoryvla`, which is not on PyPI:
install it from its source folder first.
```bash
pip install -e path/to/lerobot_policy_memoryvla  # a clone of the plugin's repository
lerobot-eval --policy.path={repo_id or "<this repo>"} --env.type=<env> --env.task=<task> --eval.n_episodes=50
```
```python
from lerobot_policy_memoryvla import MemoryVLAPolicy

policy = MemoryVLAPolicy.from_pretrained("{repo_id or "<this repo>"}")
```
Load the processors with `make_pre_post_processors(policy.config, pretrained_path=...)`: they hold the
tokenizer and the action statistics.

## Citation
```bibtex
{CITATION}
```
"""
    return ModelCard(content)


def read_eval_info(folder: Path | None) -> dict[str, Any] | None:
    """lerobot-eval's ``eval_info.json`` in ``folder``, when there is one."""
    path = None if folder is None else Path(folder) / "eval_info.json"
    return json.loads(path.read_text()) if path is not None and path.is_file() else None
