"""The checks a MemoryVLA checkpoint passes before the network is built (its weights file and its saved
processors) and the starting points a fresh policy is initialised from (``pretrained_vlm``,
``pretrained_action_expert``). Finding the files is ``hub.py``'s.

Each check names the file and what is wrong with it, so that a wrong or damaged checkpoint stops before
anything runs on it instead of as a list of size errors or a silent 0% evaluation.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path

import torch
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep
from lerobot.utils.constants import ACTION
from safetensors import safe_open

from .configuration_memoryvla import MemoryVLAConfig
from .hub import HUB_KWARGS, checkpoint_file
from .processor_memoryvla import (
    MemoryVLAPromptTokenizerStep,
    MemoryVLAResizeImageStep,
    required_processor_steps,
)

# What each starting-point field of the config initialises (state-dict prefixes of the policy). The VLM
# includes the SE bottleneck: trained in a MemoryVLA checkpoint, the converter's own init in a CogACT or
# OpenVLA conversion (which has none), so a converted starting point changes nothing there.
STARTING_POINTS = {
    "pretrained_vlm": ("model.cognition.",),
    "pretrained_action_expert": ("model.action_expert.",),
}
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
