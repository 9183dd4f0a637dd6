"""Pre- and post-processors of the MemoryVLA policy.

Preprocessor: rename -> batch -> Prismatic prompt + tokenizer -> device -> resize the camera image ->
(at inference, for a model trained with random crops: centre crop) -> normalise (actions: 1st/99th
percentiles to [-1, 1]) -> (neutral padding) -> clip actions to [-1, 1].
Postprocessor: clip -> unnormalise -> snap the gripper to its open/closed value -> cpu.

Every step is registered, so ``lerobot-eval --policy.path=<checkpoint>`` rebuilds the pipelines from
the saved JSON. The tokenizer travels inside the preprocessor's state file, so a checkpoint never needs
the tokenizer's source (hub or local directory) again.
"""

from __future__ import annotations

import copy
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import torch
import torchvision.transforms.v2.functional as TF
from lerobot.configs import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.lerobot_types import EnvTransition, TransitionKey
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    ProcessorStepRegistry,
    TokenizerProcessorStep,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from lerobot.processor.normalize_processor import NormalizerProcessorStep, UnnormalizerProcessorStep
from lerobot.utils.constants import (
    ACTION,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)
from safetensors.torch import load_file
from tokenizers import Tokenizer, decoders, models, pre_tokenizers
from torch import Tensor
from torchvision.transforms import InterpolationMode
from transformers import AutoTokenizer, PreTrainedTokenizerFast

from .configuration_memoryvla import AUGMENT_CROP_AREA, MemoryVLAConfig
from .hub import checkpoint_file, load_pretrained
from .validation import check_camera_image

PROMPT_TEMPLATE = "In: What action should the robot take to {}?\nOut: "


def build_byte_level_tokenizer() -> PreTrainedTokenizerFast:
    """The tiny preset's tokenizer: one token per UTF-8 byte plus <s>, </s>, <pad> (259 ids), made offline."""
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    backend = Tokenizer(models.BPE(vocab={ch: i for i, ch in enumerate(alphabet)}, merges=[]))
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    backend.decoder = decoders.ByteLevel()
    return PreTrainedTokenizerFast(
        tokenizer_object=backend, bos_token="<s>", eos_token="</s>", pad_token="<pad>"
    )


@dataclass
@ProcessorStepRegistry.register(name="memoryvla_prompt_tokenizer")
class MemoryVLAPromptTokenizerStep(TokenizerProcessorStep):
    """Tokenises ``In: What action should the robot take to {task.lower()}?\\nOut: `` as
    ``[BOS, prompt..., EOS, pad...]`` (right padding to ``max_length``; a long prompt is cut, EOS kept).

    The cognitive token is read at EOS, so EOS is always present. Tokenizers without BOS use EOS in
    its place and those without a pad token pad with EOS (pads are masked). Any HF fast tokenizer works
    (``tokenizer_name``: hub id or local directory, or a ``tokenizer`` object); its serialised form and
    special ids are the step's state.
    """

    max_length: int = 64
    _backend: Tokenizer | None = field(default=None, init=False, repr=False)
    _special_ids: tuple[int, int, int] | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if self.padding_side != "right" or self.padding != "max_length":
            raise ValueError(
                "MemoryVLA prompts are right-padded to max_length; other padding is not supported."
            )
        if self.max_length < 3:
            raise ValueError(f"max_length must hold BOS, a prompt and EOS, got {self.max_length}.")
        source = self.tokenizer
        if source is None and self.tokenizer_name is not None:
            source = load_pretrained(AutoTokenizer.from_pretrained, self.tokenizer_name, "tokenizer")
        if source is not None:
            self._adopt(source)
        self._warned_empty_task = False
        self._warned_cut = False

    def get_task(self, transition: EnvTransition) -> list[str]:
        data = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        if data.get(self.task_key) is None:
            raise KeyError(
                f"The observation has no {self.task_key!r} (the language instruction MemoryVLA reads; "
                f"lerobot-eval takes it from the env). Got complementary keys {sorted(data)}; pass "
                f"{self.task_key}='' for an env without instructions."
            )
        task = data[self.task_key]
        tasks = [task] if isinstance(task, str) else list(task) if isinstance(task, (list, tuple)) else None
        if tasks is None or not all(isinstance(t, str) for t in tasks):
            raise TypeError(f"{self.task_key!r} must be a string or a list of strings, got {task!r}.")
        if not self._warned_empty_task and any(not t.strip() for t in tasks):
            # Allowed (PushT has no instruction): the prompt then carries no task, only the image.
            logging.warning("Empty %r: MemoryVLA's prompt will hold no instruction.", self.task_key)
            self._warned_empty_task = True
        return tasks

    def _adopt(self, tokenizer) -> None:
        backend = getattr(tokenizer, "backend_tokenizer", None)
        if backend is None:
            raise TypeError(
                f"MemoryVLA needs a fast (tokenizers-backed) tokenizer, got {type(tokenizer).__name__}."
            )
        if tokenizer.eos_token_id is None:
            raise ValueError(
                f"Tokenizer {type(tokenizer).__name__} has no EOS token; MemoryVLA reads the cognitive token at EOS."
            )
        eos = tokenizer.eos_token_id
        bos = eos if tokenizer.bos_token_id is None else tokenizer.bos_token_id
        pad = eos if tokenizer.pad_token_id is None else tokenizer.pad_token_id
        self._backend = Tokenizer.from_str(backend.to_str())
        self._special_ids = (bos, eos, pad)

    def _tokenize_text(self, text: str | list[str]) -> dict[str, Tensor]:
        if self._backend is None:
            raise RuntimeError(
                "MemoryVLAPromptTokenizerStep has no tokenizer: give one or load the step's state."
            )
        texts = [text] if isinstance(text, str) else list(text)
        bos, eos, pad = self._special_ids
        prompts = [PROMPT_TEMPLATE.format(t.lower()) for t in texts]
        encodings = self._backend.encode_batch(prompts, add_special_tokens=False)
        input_ids = torch.full((len(texts), self.max_length), pad, dtype=torch.long)
        attention_mask = torch.zeros((len(texts), self.max_length), dtype=torch.long)
        for row, encoding in enumerate(encodings):
            if not self._warned_cut and len(encoding.ids) > self.max_length - 2:
                # Allowed (the cognitive token still comes at EOS), but whatever the cut part says is lost.
                logging.warning(
                    "The prompt of %r is %d tokens with BOS and EOS, more than max_length=%d: its end is cut "
                    "(raise --policy.tokenizer_max_length to keep it).",
                    texts[row],
                    len(encoding.ids) + 2,
                    self.max_length,
                )
                self._warned_cut = True
            ids = [bos, *encoding.ids[: self.max_length - 2], eos]
            input_ids[row, : len(ids)] = torch.tensor(ids)
            attention_mask[row, : len(ids)] = 1
        return {"input_ids": input_ids, "attention_mask": attention_mask}

    @property
    def vocab_size(self) -> int:
        """Number of ids the tokenizer can produce (its vocabulary with the added tokens)."""
        if self._backend is None:
            raise RuntimeError("MemoryVLAPromptTokenizerStep has no tokenizer.")
        return self._backend.get_vocab_size(with_added_tokens=True)

    def get_config(self) -> dict[str, Any]:
        return {"max_length": self.max_length, "task_key": self.task_key}

    def state_dict(self) -> dict[str, Tensor]:
        if self._backend is None:
            return {}
        serialised = bytearray(self._backend.to_str().encode("utf-8"))
        return {
            "tokenizer_json": torch.frombuffer(serialised, dtype=torch.uint8).clone(),
            "special_token_ids": torch.tensor(self._special_ids, dtype=torch.long),
        }

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        missing = {"tokenizer_json", "special_token_ids"} - set(state)
        if missing:
            raise KeyError(f"Prompt tokenizer state is missing {sorted(missing)}.")
        self._backend = Tokenizer.from_str(bytes(state["tokenizer_json"].tolist()).decode("utf-8"))
        bos, eos, pad = state["special_token_ids"].tolist()
        self._special_ids = (bos, eos, pad)


def _camera_of(observation: dict[str, Any], key: str):
    if key not in observation:
        raise KeyError(f"Camera {key!r} not in the observation (keys: {sorted(observation)}).")
    return observation[key]


@dataclass
@ProcessorStepRegistry.register(name="memoryvla_resize_image")
class MemoryVLAResizeImageStep(ObservationProcessorStep):
    """Resizes the model's camera image ([..., 3, H, W], any leading dims) to size x size.

    Float images must be in [0, 1]; uint8 images (0-255) are converted to that. Anything else (channel-last,
    NaN/inf, another value range) is an error that names the camera.
    """

    image_key: str = "observation.image"
    size: int = 224

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        image = _camera_of(observation, self.image_key)
        if isinstance(image, Tensor) and image.dtype == torch.uint8:
            image = image.float() / 255  # 0-255 camera frames -> [0, 1]
        check_camera_image(image, self.image_key)
        if tuple(image.shape[-2:]) != (self.size, self.size):
            image = TF.resize(
                image, [self.size, self.size], interpolation=InterpolationMode.BICUBIC, antialias=True
            )
            image = image.clamp(0.0, 1.0)
        return {**observation, self.image_key: image}

    def get_config(self) -> dict[str, Any]:
        return {"image_key": self.image_key, "size": self.size}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = features.get(PipelineFeatureType.OBSERVATION, {})
        if self.image_key in observation:
            observation[self.image_key] = PolicyFeature(
                type=FeatureType.VISUAL, shape=(3, self.size, self.size)
            )
        return features


@dataclass
@ProcessorStepRegistry.register(name="memoryvla_center_crop")
class MemoryVLACenterCropStep(ObservationProcessorStep):
    """At inference, crops the centre ``area`` (a fraction of the image's area, square) of the model's camera
    image and resizes it back to its size: what the authors' evaluation does for a model trained with random
    crops of that area (``augment_images``), so that objects appear at the scale training showed them.

    Inference only: a transition that carries an action (a training batch) passes unchanged, because the
    policy draws its random crops itself.
    """

    image_key: str = "observation.image"
    area: float = AUGMENT_CROP_AREA

    def __post_init__(self):
        if not 0.0 < self.area <= 1.0:
            raise ValueError(f"`area` must be in (0, 1], got {self.area}.")

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        if transition.get(TransitionKey.ACTION) is not None:
            return transition
        return super().__call__(transition)

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        image = _camera_of(observation, self.image_key)  # [..., 3, H, W] in [0, 1]
        height, width = image.shape[-2:]
        scale = math.sqrt(self.area)
        crop_h, crop_w = int(height * scale), int(width * scale)  # the authors' rounding (down)
        image = TF.resized_crop(
            image,
            (height - crop_h) // 2,
            (width - crop_w) // 2,
            crop_h,
            crop_w,
            [height, width],
            interpolation=InterpolationMode.BICUBIC,
            antialias=True,
        )
        return {**observation, self.image_key: image.clamp(0.0, 1.0)}

    def get_config(self) -> dict[str, Any]:
        return {"image_key": self.image_key, "area": self.area}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


class _PolicyActionStep(ProcessorStep):
    """Transforms the transition's action when it has one (the preprocessor sees none at inference)."""

    def transform(self, action: Tensor) -> Tensor:
        raise NotImplementedError

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        if action is None:
            return transition
        new_transition = transition.copy()
        new_transition[TransitionKey.ACTION] = self.transform(action)
        return new_transition

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


@dataclass
@ProcessorStepRegistry.register(name="memoryvla_clip_action")
class MemoryVLAClipActionStep(_PolicyActionStep):
    """Clips normalised actions to [low, high] (the 1%/99% outliers of the quantile normalisation)."""

    low: float = -1.0
    high: float = 1.0

    def transform(self, action: Tensor) -> Tensor:
        return action.clamp(self.low, self.high)

    def get_config(self) -> dict[str, Any]:
        return {"low": self.low, "high": self.high}


@dataclass
@ProcessorStepRegistry.register(name="memoryvla_binarize_gripper")
class MemoryVLABinarizeGripperStep(_PolicyActionStep):
    """Snaps action[..., index] to ``low`` or ``high`` (the dataset's open/closed values), at their midpoint,
    and emits ``outputs`` = (value for low, value for high) when the env uses another convention."""

    index: int = 6
    low: float = 0.0
    high: float = 1.0
    outputs: list[float] | None = None

    def __post_init__(self):
        if self.outputs is not None and len(self.outputs) != 2:
            raise ValueError(f"`outputs` must be [value for low, value for high], got {self.outputs}.")

    def transform(self, action: Tensor) -> Tensor:
        if action.shape[-1] <= self.index:
            raise ValueError(f"Gripper index {self.index} is outside actions of size {action.shape[-1]}.")
        low_out, high_out = self.outputs if self.outputs is not None else (self.low, self.high)
        action = action.clone()
        gripper = action[..., self.index]
        action[..., self.index] = torch.where(gripper >= (self.low + self.high) / 2, high_out, low_out)
        return action

    def get_config(self) -> dict[str, Any]:
        return {"index": self.index, "low": self.low, "high": self.high, "outputs": self.outputs}


@dataclass
@ProcessorStepRegistry.register(name="memoryvla_neutral_action_padding")
class MemoryVLANeutralPaddingStep(ProcessorStep):
    """Fills the chunk steps past the episode end (``action_is_pad``) with the neutral action: zero motion,
    the gripper (``gripper_index``) at the value LeRobot's padding repeats, i.e. its last real one. Runs
    after the normaliser, so that zero motion is the middle of the normalised range, the authors' zero
    (a raw 0 would normalise to anything the dataset's percentiles make of it); training only (the
    preprocessor sees no action at inference)."""

    gripper_index: int | None = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        action = transition.get(TransitionKey.ACTION)
        pad = (transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}).get(f"{ACTION}_is_pad")
        if action is None or pad is None:
            return transition
        pad = torch.as_tensor(pad, device=action.device).bool()
        if pad.shape != action.shape[:-1]:
            raise ValueError(
                f"'{ACTION}_is_pad' has shape {tuple(pad.shape)}; actions {tuple(action.shape)}."
            )
        motion = torch.ones(action.shape[-1], dtype=torch.bool, device=action.device)  # [A]
        if self.gripper_index is not None:
            motion[self.gripper_index] = False
        new_transition = transition.copy()
        new_transition[TransitionKey.ACTION] = action.masked_fill(pad[..., None] & motion, 0.0)
        return new_transition

    def get_config(self) -> dict[str, Any]:
        return {"gripper_index": self.gripper_index}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features


def _gripper_range(stats: dict | None, index: int) -> tuple[float, float]:
    if not stats or ACTION not in stats or "min" not in stats[ACTION]:
        return 0.0, 1.0  # the RLDS convention of the authors' data: 0 closed, 1 open
    return float(np.asarray(stats[ACTION]["min"])[index]), float(np.asarray(stats[ACTION]["max"])[index])


def global_action_quantiles(dataset_root: str | Path) -> dict[str, np.ndarray] | None:
    """q01 and q99 of every action dimension over all frames of a local LeRobotDataset (v3 parquet files).

    LeRobot's ``meta/stats.json`` aggregates per-episode quantiles by a weighted mean, which narrows
    q01/q99 whenever episodes cover different parts of the action range (going left in some, right in
    others); MemoryVLA normalises with the percentiles of the whole dataset. None when the dataset has
    no local data files.
    """
    files = sorted(Path(dataset_root).glob("data/*/*.parquet"))
    if not files:
        return None
    actions = np.concatenate(
        [
            np.stack(pq.read_table(f, columns=[ACTION]).column(ACTION).to_numpy(zero_copy_only=False))
            for f in files
        ]
    )  # [frames, A]
    return {"q01": np.quantile(actions, 0.01, axis=0), "q99": np.quantile(actions, 0.99, axis=0)}


def _with_action_stats(stats: dict, **updates: np.ndarray) -> dict:
    stats = copy.deepcopy(stats)
    for name, value in updates.items():
        stats[ACTION][name] = value
    return stats


def _without_gripper_normalisation(stats: dict, index: int) -> dict:
    """Stats under which the quantile normalisation is the identity on the gripper dimension."""
    q01, q99 = (np.array(np.asarray(stats[ACTION][k], dtype=np.float64)) for k in ("q01", "q99"))
    q01[index], q99[index] = -1.0, 1.0
    return _with_action_stats(stats, q01=q01, q99=q99)


def required_processor_steps(config: MemoryVLAConfig) -> dict[str, list[str]]:
    """Registry names of the steps each saved pipeline of this config must hold (what the factory builds
    and the policy cannot run correctly without), keyed by pipeline name."""
    pre = [MemoryVLAPromptTokenizerStep, MemoryVLAResizeImageStep, NormalizerProcessorStep]
    if config.augment_images:
        pre.append(MemoryVLACenterCropStep)
    if config.action_padding == "neutral":
        pre.append(MemoryVLANeutralPaddingStep)
    post = [MemoryVLAClipActionStep, UnnormalizerProcessorStep]
    if config.gripper_index is not None and config.binarize_gripper:
        post.append(MemoryVLABinarizeGripperStep)
    return {
        POLICY_PREPROCESSOR_DEFAULT_NAME: [step._registry_name for step in pre],
        POLICY_POSTPROCESSOR_DEFAULT_NAME: [step._registry_name for step in post],
    }


def make_memoryvla_pre_post_processors(
    config: MemoryVLAConfig,
    dataset_stats: dict[str, dict[str, Any]] | None = None,
    dataset_meta=None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The pipelines of a fresh policy. ``dataset_meta`` (or the metadata that ``make_policy`` attached
    to the config) lets the action normalisation use the dataset's global percentiles."""
    norm_stats = dataset_stats
    dataset_meta = dataset_meta or getattr(config, "_runtime_dataset_meta", None)
    if (
        config.global_action_quantiles
        and dataset_stats
        and ACTION in dataset_stats
        and dataset_meta is not None
    ):
        quantiles = global_action_quantiles(dataset_meta.root)
        if quantiles is None:
            logging.warning(
                "No data files under %s: using the action quantiles of stats.json.", dataset_meta.root
            )
        else:
            norm_stats = _with_action_stats(dataset_stats, **quantiles)
    gripper = config.gripper_index
    if gripper is not None and not config.normalize_gripper and norm_stats and ACTION in norm_stats:
        norm_stats = _without_gripper_normalisation(norm_stats, gripper)
    steps = make_default_policy_processor_steps(config, norm_stats)
    if config.pretrained_vlm is not None:
        tokenizer = saved_prompt_tokenizer(config.pretrained_vlm, config.tokenizer_max_length)
    elif config.tokenizer_name_or_path is None:
        tokenizer = MemoryVLAPromptTokenizerStep(
            tokenizer=build_byte_level_tokenizer(), max_length=config.tokenizer_max_length
        )
    else:
        tokenizer = MemoryVLAPromptTokenizerStep(
            tokenizer_name=config.tokenizer_name_or_path, max_length=config.tokenizer_max_length
        )
    input_steps = [
        steps.rename_observations,
        steps.add_batch_dim,
        tokenizer,
        steps.to_device,
        MemoryVLAResizeImageStep(image_key=config.camera_key, size=config.image_size),
        *([MemoryVLACenterCropStep(image_key=config.camera_key)] if config.augment_images else []),
        steps.normalize,
        *([MemoryVLANeutralPaddingStep(gripper)] if config.action_padding == "neutral" else []),
        MemoryVLAClipActionStep(),
    ]
    output_steps: list[ProcessorStep] = [MemoryVLAClipActionStep(), steps.unnormalize]
    if gripper is not None and config.binarize_gripper:
        low, high = _gripper_range(dataset_stats, gripper)
        outputs = None if config.gripper_env_values is None else list(config.gripper_env_values)
        output_steps.append(MemoryVLABinarizeGripperStep(index=gripper, low=low, high=high, outputs=outputs))
    output_steps.append(steps.to_cpu)
    return make_policy_processor_pipelines(input_steps, output_steps)


def saved_prompt_tokenizer(checkpoint: str, max_length: int) -> MemoryVLAPromptTokenizerStep:
    """The prompt tokenizer stored in a MemoryVLA checkpoint's preprocessor (folder or hub id): a
    converted VLM brings the tokenizer it was trained with."""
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
