"""Everything that reads a checkpoint: files from a folder or the hub, pretrained transformers parts, the
checks a MemoryVLA checkpoint passes before the network is built (its weights file and its saved
processors), the starting points a fresh policy is initialised from (``pretrained_vlm``,
``pretrained_action_expert``) and the tokenizer a converted VLM brings.

Each check names the file and what is wrong with it, so that a wrong or damaged checkpoint stops before
anything runs on it instead of as a list of size errors or a silent 0% evaluation.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import torch
from huggingface_hub import constants, hf_hub_download
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from huggingface_hub.errors import RemoteEntryNotFoundError
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep
from lerobot.utils.constants import ACTION, POLICY_PREPROCESSOR_DEFAULT_NAME
from safetensors import safe_open
from safetensors.torch import load_file

from .configuration_memoryvla import MemoryVLAConfig

if TYPE_CHECKING:
    from .processor_memoryvla import MemoryVLAPromptTokenizerStep

# What each starting-point field of the config initialises (state-dict prefixes of the policy). The VLM
# includes the SE bottleneck: trained in a MemoryVLA checkpoint, the converter's own init in a CogACT or
# OpenVLA conversion (which has none), so a converted starting point changes nothing there.
STARTING_POINTS = {
    "pretrained_vlm": ("model.cognition.",),
    "pretrained_action_expert": ("model.action_expert.",),
}
HUB_KWARGS = ("revision", "cache_dir", "force_download", "proxies", "token", "local_files_only")
# The first weight that depends on the action size: Linear(action_dim -> hidden) of the DiT.
ACTION_INPUT_WEIGHT = "model.action_expert.net.x_embedder.weight"


def check_weights_file(path: Path, config: MemoryVLAConfig) -> None:
    """Reads only the header of ``model.safetensors``: readable and complete, and its action layers have
    the config's action size (a mismatch otherwise surfaces as a list of size errors of the load)."""
    try:
        with safe_open(path, "pt") as f:
            names = set(f.keys())
            action_in = f.get_slice(ACTION_INPUT_WEIGHT).get_shape() if ACTION_INPUT_WEIGHT in names else None
    except Exception as error:  # safetensors raises its own error type for every kind of damage
        raise ValueError(
            f"{path} ({path.stat().st_size} bytes) is not a readable safetensors file, truncated or corrupt "
            f"({error}); copy or download it again."
        ) from error
    if action_in is None:
        raise KeyError(f"{path} has no {ACTION_INPUT_WEIGHT!r}: it is not a MemoryVLA policy's weights.")
    if action_in[1] != config.action_dim:
        raise ValueError(
            f"{path} predicts {action_in[1]}-D actions, but output_features['action'] asks for "
            f"{config.action_dim}-D (make_policy takes it from the env or dataset): the checkpoint was "
            "trained for another action space."
        )


def check_checkpoint(
    name_or_path, config: MemoryVLAConfig | None, load_kwargs: dict, require_action_stats: bool = True
) -> MemoryVLAConfig:
    """What ``MemoryVLAPolicy.from_pretrained`` checks before the network is built; returns the config.

    The checkpoint (local folder or hub id, read with the hub arguments among ``load_kwargs``) holds a
    MemoryVLA config (``config`` when given), a complete ``model.safetensors`` that predicts the config's
    action size (which ``make_policy`` sets from the env), and saved processors with every step the
    policy needs (``check_saved_processors``).
    """
    hub = {k: load_kwargs[k] for k in HUB_KWARGS if k in load_kwargs}
    if config is None:
        config = PreTrainedConfig.from_pretrained(name_or_path, **hub)
    if not isinstance(config, MemoryVLAConfig):
        raise TypeError(
            f"{name_or_path} holds a {getattr(config, 'type', type(config).__name__)!r} policy, "
            "not a MemoryVLA one; load it with its own policy class (lerobot's make_policy picks it)."
        )

    def resolve(filename: str) -> Path | None:
        return checkpoint_file(name_or_path, filename, **hub)

    weights = resolve(SAFETENSORS_SINGLE_FILE)
    if weights is None:
        raise FileNotFoundError(f"{name_or_path} has no {SAFETENSORS_SINGLE_FILE}.")
    check_weights_file(weights, config)
    check_saved_processors(config, resolve, require_action_stats=require_action_stats)
    return config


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


def load_starting_points(policy) -> None:
    """Initialises a fresh policy from converted checkpoints (``pretrained_vlm``,
    ``pretrained_action_expert``), one tensor at a time, every key and shape checked."""
    own = policy.state_dict()
    for field, prefixes in STARTING_POINTS.items():
        source = getattr(policy.config, field)
        if source is None:
            continue
        try:
            weights = checkpoint_file(source, SAFETENSORS_SINGLE_FILE)
        except Exception as error:  # not a folder here, and no hub repository could be read
            raise FileNotFoundError(
                f"`{field}` {source!r} is neither a local checkpoint folder nor a reachable hub repository; "
                "make one with `python -m lerobot_policy_memoryvla.convert` (docs/pretrained_weights.md)."
            ) from error
        if weights is None:
            raise FileNotFoundError(f"`{field}` {source!r} has no {SAFETENSORS_SINGLE_FILE}.")
        wanted = [k for k in own if k.startswith(prefixes)]
        with safe_open(weights, "pt") as f:
            available = set(f.keys())
            missing = [k for k in wanted if k not in available]
            if missing:
                raise KeyError(f"`{field}` {source!r} lacks {len(missing)} tensors, e.g. {missing[:3]}.")
            for key in wanted:
                shape = tuple(f.get_slice(key).get_shape())
                if shape != tuple(own[key].shape):
                    raise ValueError(
                        f"`{field}` {source!r}: {key} has shape {shape}, this policy expects "
                        f"{tuple(own[key].shape)}; the sizes of the two configs differ."
                    )
                with torch.no_grad():
                    own[key].copy_(f.get_tensor(key))
        logging.info("Initialised %d tensors (%s) from %s.", len(wanted), ", ".join(prefixes), source)
    if policy.config.preset == "paper" and policy.config.pretrained_vlm is None:
        logging.warning(
            "Building the paper preset from timm's ViTs and the base LLM: not the paper's starting point "
            "(OpenVLA-7B for LIBERO, CogACT-Large for Bridge/Fractal). Convert one with "
            "`python -m lerobot_policy_memoryvla.convert` and pass --policy.pretrained_vlm=<folder>."
        )


# The statistics each normalisation mode reads; a saved (un)normaliser without them passes actions through
# unchanged, which turns an evaluation into a silent 0%.
_STATS_OF_MODE = {
    NormalizationMode.MIN_MAX: ("min", "max"),
    NormalizationMode.MEAN_STD: ("mean", "std"),
    NormalizationMode.QUANTILES: ("q01", "q99"),
    NormalizationMode.QUANTILE10: ("q10", "q90"),
    NormalizationMode.IDENTITY: (),
}


def check_saved_processors(
    config: MemoryVLAConfig, resolve: Callable[[str], Path | None], require_action_stats: bool = True
) -> None:
    """Checks the saved pipelines of a checkpoint against ``config`` before anything runs on them.

    ``resolve(filename)`` gives the local path of a checkpoint file, or None when the checkpoint has no
    such file (a policy saved without processors is not checked). Raises naming the file and the missing
    step, the camera or image size that disagrees with the config, or (with ``require_action_stats``:
    not when training replaces the statistics with a dataset's) the action statistics missing from a
    (un)normaliser's state.
    """
    from .processor_memoryvla import (  # the processor module imports this one
        MemoryVLAPromptTokenizerStep,
        MemoryVLAResizeImageStep,
        required_processor_steps,
    )

    action_stats = _STATS_OF_MODE[config.normalization_mapping["ACTION"]]
    for name, required in required_processor_steps(config).items():
        path = resolve(f"{name}.json")
        if path is None:
            continue
        steps = json.loads(Path(path).read_text()).get("steps", [])
        names = [step.get("registry_name") for step in steps]
        missing = [step for step in required if step not in names]
        if missing:
            raise ValueError(
                f"{path} lacks the step(s) {missing} that a MemoryVLA {name} needs (it has {names}). "
                "Restore the file from the training checkpoint, or rebuild it with "
                "make_memoryvla_pre_post_processors(config, dataset_stats)."
            )
        for step in steps:
            registry, step_config = step.get("registry_name"), step.get("config", {})
            if registry == MemoryVLAResizeImageStep._registry_name:
                saved = (step_config.get("image_key"), step_config.get("size"))
                if saved != (config.camera_key, config.image_size):
                    raise ValueError(
                        f"{path}: the image step reads camera {saved[0]!r} at {saved[1]} px, but the policy "
                        f"config has camera {config.camera_key!r} at {config.image_size} px."
                    )
            state_names: set[str] = set()
            if "state_file" in step:
                state_path = resolve(step["state_file"])
                if state_path is not None:
                    with safe_open(state_path, "pt") as f:
                        state_names = set(f.keys())
            if require_action_stats and registry in (
                NormalizerProcessorStep._registry_name,
                UnnormalizerProcessorStep._registry_name,
            ):
                absent = [
                    f"{ACTION}.{stat}" for stat in action_stats if f"{ACTION}.{stat}" not in state_names
                ]
                if absent:
                    raise ValueError(
                        f"{path}: step {registry!r} has no {absent} in its state "
                        f"({step.get('state_file', 'no state file')}); without them the actions would not "
                        "be (un)normalised."
                    )
            if (
                registry == MemoryVLAPromptTokenizerStep._registry_name
                and "tokenizer_json" not in state_names
            ):
                raise ValueError(f"{path}: the prompt tokenizer step has no saved tokenizer in its state.")


def saved_prompt_tokenizer(checkpoint: str, max_length: int) -> MemoryVLAPromptTokenizerStep:
    """The prompt tokenizer stored in a MemoryVLA checkpoint's preprocessor (folder or hub id): a
    converted VLM brings the tokenizer it was trained with."""
    from .processor_memoryvla import MemoryVLAPromptTokenizerStep  # imports this module

    spec_file = checkpoint_file(checkpoint, f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json")
    steps = json.loads(Path(spec_file).read_text())["steps"] if spec_file else []
    name = MemoryVLAPromptTokenizerStep._registry_name
    step = next((s for s in steps if s.get("registry_name") == name and "state_file" in s), None)
    state_file = checkpoint_file(checkpoint, step["state_file"]) if step else None
    if state_file is None:
        raise FileNotFoundError(f"{checkpoint!r} has no saved {name!r} step to take the tokenizer from.")
    tokenizer = MemoryVLAPromptTokenizerStep(max_length=max_length)
    tokenizer.load_state_dict(load_file(state_file))
    return tokenizer
