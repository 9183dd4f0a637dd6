"""Configuration of the MemoryVLA policy (Shi et al., ICLR 2026).

Every field below is settable from the LeRobot CLIs as ``--policy.<field>=...``. Fields marked "preset"
default to ``None`` and are filled from ``presets.PRESETS`` by ``preset`` (``paper``, ``small``, ``cpu`` or ``tiny``); a
value given explicitly always wins over the preset. After ``__post_init__`` no field is ``None`` any
more, so a saved ``config.json`` rebuilds exactly the same network without knowing about presets.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from typing import Any

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.utils.constants import ACTION, OBS_IMAGE

from .presets import PRESETS

# The paper's random resized crop keeps this fraction of the image's area (aspect 1); evaluation crops the
# centre of the same area.
AUGMENT_CROP_AREA = 0.9

MEMORY_TYPES = ("both", "cognitive", "perceptual", "none")
FUSION_TYPES = ("gate", "add")
CONSOLIDATION_TYPES = ("merge", "fifo")
MEMORY_WRITE_TYPES = ("raw", "fused")
LOSS_FRAMES = ("all", "last")
LOSS_WEIGHTINGS = ("frames", "episodes")
AUGMENT_SCOPES = ("window", "frame")
ACTION_PADDINGS = ("mask", "neutral")
TIMESTEP_SPACINGS = ("trailing", "leading")
DTYPES = ("float32", "bfloat16", "float16")


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"`{name}` must be one of {choices}, got {value!r}.")


@PreTrainedConfig.register_subclass("memoryvla")
@dataclass
class MemoryVLAConfig(PreTrainedConfig):
    """MemoryVLA: VLM cognition -> Perceptual-Cognitive Memory Bank -> memory-conditioned DiT action expert.

    Size presets
        preset: "paper" (the paper's 8B model), "small" (one 24 GB GPU), "cpu" (128 px simulator cameras
            on a CPU, e.g. Mikasa-Robo) or "tiny" (CPU tests/demo).
            It fills every field documented as "preset" that is left at None.

    Vision-language cognition (section 3.2)
        dino_backbone / siglip_backbone: timm model names (with pretrained tag) of the two ViTs that run in
            parallel on the current frame; their patch tokens (second-to-last block, no final norm, prefix
            tokens dropped) are concatenated on channels. Preset.
        dino_kwargs / siglip_kwargs: extra `timm.create_model` arguments (img_size, or shrunken sizes for
            the tiny preset). Preset.
        dino_weights / siglip_weights: None = random init, "timm" = timm's published weights for the model
            name (downloaded from the hub), or a path to a local weight file with timm's key names. Only
            used when a policy is built fresh, never when loading a MemoryVLA checkpoint. Preset.
        image_size: side length the preprocessor resizes the camera image to; a backbone with another
            input size resizes again inside the model. Preset.
        image_key: the camera fed to the model (MemoryVLA uses one third-person RGB view). None = the
            first visual input feature.
        llm_config: the causal LM's architecture as a transformers config dict (with "model_type"). Stored
            in the checkpoint so that it rebuilds offline. None = read from `llm_name_or_path`. Preset.
        llm_name_or_path: hub id or local directory of the LM weights (`AutoModel.from_pretrained`);
            None = random init from `llm_config`. Used only when building a fresh policy. Preset.
        tokenizer_name_or_path: hub id or local directory of the tokenizer; None = `llm_name_or_path`, or
            the built-in byte-level tokenizer when that is None too. With `pretrained_vlm` the tokenizer
            saved in that checkpoint is used instead. The tokenizer is embedded in the
            saved preprocessor, so checkpoints never need it again.
        tokenizer_max_length: padded length of the tokenized prompt (BOS + prompt + EOS). Preset.
        perceptual_dim: channels d_p of the 256 (16x16) perceptual tokens after the SE bottleneck. Preset.
        perceptual_squeeze_dim: channels of the squeeze-excitation gate inside the bottleneck.
        freeze_vision_backbones / freeze_llm: exclude those parameters from training (the paper trains
            everything).
        pretrained_vlm: a MemoryVLA checkpoint (folder or hub id, e.g. made by ``convert openvla`` or
            ``convert cogact``) whose vision backbones, SE bottleneck, projector and LLM initialise a fresh
            policy: the paper's starting points (OpenVLA-7B for LIBERO, CogACT-Large for Bridge/Fractal;
            their conversions hold the converter's init of the SE bottleneck), or a trained MemoryVLA
            checkpoint of the same size (e.g. one trained without memory). Used only when
            a policy is built fresh, and then instead of `dino_weights`/`siglip_weights`/`llm_name_or_path`.
        pretrained_action_expert: likewise for the DiT action expert (``convert cogact``: CogACT's DiT, with
            MemoryVLA's perception attention freshly initialised).
        converted_from: set by the converter: which authors' checkpoint these weights came from
            (informational, shown in the model card).
        gradient_checkpointing: recompute the LLM's activations (per decoder layer) in the backward pass to
            save memory (the paper's setting).
        vision_gradient_checkpointing: likewise for the ViT blocks of both featurizers.

    Perceptual-Cognitive Memory Bank (section 3.3)
        memory_type: "both", "cognitive" (only the cognitive stream has memory), "perceptual" or "none"
            (the no-memory baseline: the current tokens go straight to the action expert).
        memory_length: L, the entries each stream's bank holds per env row.
        n_retrieval_layers: transformer layers of cross-attention from the current tokens to the bank.
        memory_num_heads: attention heads of those layers; 1 is the authors' single-head block.
        memory_timestep_encoding: add the sinusoidal+MLP encoding of each entry's timestep to its keys.
        memory_token_positions: add a learned embedding of each token's place among its frame's tokens
            (which image patch) to the retrieval's queries and keys, so that a query can also read an
            entry by place, not only by content and timestep. Zero at init, i.e. the authors' block.
            Not in the paper.
        memory_fusion: "gate" (x~ = g*H + (1-g)*x, g = sigmoid(W[x;H])) or "add" ((x + H) / 2).
        memory_consolidation: "merge" (average the most cosine-similar adjacent pair when the bank
            overflows; the merged entry keeps the earlier timestep) or "fifo" (drop the oldest).
        memory_write: what is stored: "raw" working-memory tokens (the authors' code) or the "fused" ones
            (the paper's text).
        memory_entry_gradient: in training, let the entries written by the window's frames carry gradient,
            so that a frame's loss also trains the encoders of the earlier frames it retrieved (False: the
            authors' detached entries; then an encoder learns to represent a cue only from frames whose
            own action chunk depends on it). Burn-in frames never carry gradient. Not in the paper.

    Training with a history window (LeRobot samples single frames in random order)
        memory_window: W frames loaded per sample through the delta indices; the bank is rebuilt through
            them in temporal order and each frame reads the entries of the frames before it.
        memory_stride: frames between two window entries. None = `n_action_steps` (1 with the action
            ensemble), so that one entry is one model call at inference, in the same timestep unit.
        memory_burn_in: older frames loaded before the window (at `memory_burn_in_stride`) that only fill
            the bank: they pass the VLM and the memory step without gradients and get no loss. None (the
            default) = `memory_length` with memory, 0 without: the window's first frame then reads a bank of
            as many entries as a mid-episode inference call does, and the training bank overflows and
            consolidates as the inference bank does once an episode is longer than L model calls. 0 = the
            window alone (the bank starts empty at the window's first frame, and a window of W <= L frames
            never consolidates): the first frames of a window are then supervised with a bank that lacks
            everything before the window, which inference never sees; on the memory suite that alone kept
            memory at 77% instead of 100% (docs/memory_suite.md, the demo). The burn-in frames cost a VLM forward each
            (no backward): `python benchmarks/train_step.py` measures the step cost. Needs a memory.
        memory_burn_in_stride: frames between two burn-in entries; None = `memory_stride`. A coarser stride
            reaches further back for the same cost.
        memory_keep_first_frame: when a sample's frames reach back past its episode's start but miss the
            episode's first frame (a sample at a frame that is not a multiple of the stride), keep that first
            frame (which LeRobot loads into the padded slots) as one entry at timestep 0, as every inference
            bank holds it from the episode's first call. False: the padded slots are dropped and such a
            bank starts at the sample's earliest real frame. Needs a memory. Not in the paper.
        loss_frames: "all" supervises the action chunk of every frame of the window (the authors' group
            loader); "last" only the current frame.
        loss_weighting: how the supervised frames of a window are weighted so that the objective does not
            depend on a frame's place in its episode (a window ends at a uniformly sampled frame, so
            without weights the first frames of an episode are supervised by W windows and the last by
            one). "frames": every frame of the dataset has the same expected weight (long episodes weigh
            more, as with single-frame policies); "episodes": every episode has the same total weight (the
            authors' group loader draws whole trajectories). Both need the episode lengths, which the policy
            reads from the dataset metadata that lerobot-train passes (`make_policy(ds_meta=...)`).
        augment_images: the paper's augmentation (random resized crop of 90% area, brightness, contrast,
            saturation, hue), training only. A model trained with it is evaluated on the centre crop of the
            same area (the authors' evaluation; the preprocessor's ``memoryvla_center_crop`` step).
        augment_scope: "window" draws one augmentation per window and applies it to all of its frames (the
            camera does not jump within a history); "frame" draws one per frame (the authors' loader).
        fps: dataset frame rate, used to turn sample timestamps into frame indices. None = taken from the
            dataset when the policy is built for training; a value other than the dataset's is an error.

    Memory-conditioned action expert (section 3.4)
        chunk_size: actions predicted per model call (T).
        n_action_steps: actions executed from each chunk before the model is called again.
        dit_hidden_size / dit_depth / dit_num_heads: DiT size. Preset.
        dit_mlp_ratio: DiT feed-forward width factor.
        perception_attention: cross-attention from the action tokens to the fused perceptual tokens in
            every block (off: the CogACT action expert, conditioned on the cognitive token only).
        num_train_timesteps / beta_schedule: diffusion noise schedule (diffusers names).
        num_inference_steps: DDIM sampling steps (eta 0).
        timestep_spacing: the DDIM timesteps (diffusers' names). "trailing": 99, 89, ..., 9 for 10 of 100
            steps, starting from the last training step (pure noise under this schedule); "leading": 90, 80,
            ..., 0, the authors' (CogACT's "ddim10" respacing). The authors' sampler is "leading" with
            `clip_sample=false`.
        clip_sample: clip each predicted clean chunk to [-1, 1], the range of normalised actions. The
            default (trailing, clipped) is stable: at t=99 1/sqrt(alpha_bar) is about 2000 under this
            schedule, so an unclipped first step amplifies any error of eps by that factor.
        repeated_diffusion_steps: noise draws per training sample.
        action_padding: chunk steps past the episode end. "mask": excluded from the loss, each chunk averaged
            over its real steps; "neutral": the authors' choice, filled with the neutral action (zero motion,
            the gripper held at its last value; meant for delta end-effector actions) by the preprocessor and
            supervised like the others (element-wise mean over all T x A values).
        cfg_dropout: probability of replacing the fused cognitive token by the learned unconditional
            embedding during training.
        cfg_scale: classifier-free guidance scale at inference; 1 skips the unconditional branch.

    Inference
        compile_model: `torch.compile` the memory streams and the DiT (in place, so checkpoints do not change);
            the first calls pay the compilation. The VLM is left to the user (e.g. `policy.model.cognition.compile()`).
        action_ensemble: CogACT's adaptive ensemble: query the model every step and average the actions that
            the last `ensemble_horizon` chunks predicted for this step, weighted by
            softmax(ensemble_alpha * cosine similarity to the newest prediction).
        ensemble_horizon / ensemble_alpha: see above (the authors use 7 on WidowX, 2 on the Google robot).

    Actions
        global_action_quantiles: normalise actions with the 1st/99th percentiles of all frames of the
            training dataset, recomputed from its data files (LeRobot's stats.json averages per-episode
            percentiles, which is narrower when episodes move differently); False uses stats.json.
        gripper_index: index of the gripper in the action vector (6 for 7-DoF arms), or None. When set the
            gripper is left unnormalised (unless `normalize_gripper`) and, with `binarize_gripper`,
            snapped on output to the nearer end of its dataset range.
        gripper_env_values: the values sent to the env for a gripper at the low / high end of the dataset
            range; None = those ends themselves. Data in the RLDS convention (0 closed, 1 open: the authors'
            checkpoints, OpenVLA's LIBERO data) evaluated in LeRobot's LIBERO env (-1 open, +1 closed)
            needs [1.0, -1.0].

    Optimisation (the paper: AdamW, lr 2e-5, no weight decay, clip 1.0, constant schedule)
        optimizer_lr / optimizer_betas / optimizer_eps / optimizer_weight_decay / optimizer_grad_clip_norm.
        vision_lr / llm_lr: separate learning rates of the vision backbones and of the LLM (None = lr).
        dtype: autocast dtype that lerobot-train hands to Accelerate ("bfloat16" for GPUs). Preset.
    """

    preset: str = "paper"

    # Vision-language cognition.
    dino_backbone: str | None = None
    dino_kwargs: dict[str, Any] | None = None
    dino_weights: str | None = None
    siglip_backbone: str | None = None
    siglip_kwargs: dict[str, Any] | None = None
    siglip_weights: str | None = None
    image_size: int | None = None
    image_key: str | None = None
    llm_config: dict[str, Any] | None = None
    llm_name_or_path: str | None = None
    tokenizer_name_or_path: str | None = None
    tokenizer_max_length: int | None = None
    perceptual_dim: int | None = None
    perceptual_squeeze_dim: int = 32
    freeze_vision_backbones: bool = False
    freeze_llm: bool = False
    pretrained_vlm: str | None = None
    pretrained_action_expert: str | None = None
    converted_from: str | None = None
    gradient_checkpointing: bool = False
    vision_gradient_checkpointing: bool = False

    # Perceptual-Cognitive Memory Bank.
    memory_type: str = "both"
    memory_length: int = 16
    n_retrieval_layers: int = 2
    memory_num_heads: int = 1
    memory_timestep_encoding: bool = True
    memory_token_positions: bool = False
    memory_fusion: str = "gate"
    memory_consolidation: str = "merge"
    memory_write: str = "raw"
    memory_entry_gradient: bool = False

    # History-window training.
    memory_window: int = 16
    memory_stride: int | None = None
    memory_burn_in: int | None = None
    memory_burn_in_stride: int | None = None
    memory_keep_first_frame: bool = False
    loss_frames: str = "all"
    loss_weighting: str = "frames"
    augment_images: bool = True
    augment_scope: str = "window"
    fps: float | None = None

    # Action expert.
    chunk_size: int = 16
    n_action_steps: int = 8
    dit_hidden_size: int | None = None
    dit_depth: int | None = None
    dit_num_heads: int | None = None
    dit_mlp_ratio: float = 4.0
    perception_attention: bool = True
    num_train_timesteps: int = 100
    beta_schedule: str = "squaredcos_cap_v2"
    num_inference_steps: int = 10
    timestep_spacing: str = "trailing"
    clip_sample: bool = True
    repeated_diffusion_steps: int = 4
    action_padding: str = "mask"
    cfg_dropout: float = 0.1
    cfg_scale: float = 1.5

    # Inference.
    compile_model: bool = False
    action_ensemble: bool = False
    ensemble_horizon: int = 7
    ensemble_alpha: float = 0.1

    # Actions.
    global_action_quantiles: bool = True
    gripper_index: int | None = None
    normalize_gripper: bool = False
    binarize_gripper: bool = True
    gripper_env_values: tuple[float, float] | None = None

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            # Each backbone normalises its own input (ImageNet for DINO, 0.5/0.5 for SigLIP).
            "VISUAL": NormalizationMode.IDENTITY,
            # MemoryVLA reads only RGB and language; the state passes through untouched.
            "STATE": NormalizationMode.IDENTITY,
            # 1st/99th percentiles -> [-1, 1], clipped by the preprocessor.
            "ACTION": NormalizationMode.QUANTILES,
        }
    )

    # Optimisation.
    optimizer_lr: float = 2e-5
    optimizer_betas: tuple[float, float] = (0.9, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0
    vision_lr: float | None = None
    llm_lr: float | None = None
    dtype: str | None = None

    push_to_hub: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("preset", self.preset, tuple(PRESETS))
        self._apply_preset()
        _check_choice("memory_type", self.memory_type, MEMORY_TYPES)
        _check_choice("memory_fusion", self.memory_fusion, FUSION_TYPES)
        _check_choice("memory_consolidation", self.memory_consolidation, CONSOLIDATION_TYPES)
        _check_choice("memory_write", self.memory_write, MEMORY_WRITE_TYPES)
        _check_choice("loss_frames", self.loss_frames, LOSS_FRAMES)
        _check_choice("loss_weighting", self.loss_weighting, LOSS_WEIGHTINGS)
        _check_choice("augment_scope", self.augment_scope, AUGMENT_SCOPES)
        _check_choice("action_padding", self.action_padding, ACTION_PADDINGS)
        _check_choice("timestep_spacing", self.timestep_spacing, TIMESTEP_SPACINGS)
        _check_choice("dtype", self.dtype, DTYPES)
        if "model_type" not in self.llm_config:
            raise ValueError(f"`llm_config` needs a 'model_type' key, got keys {sorted(self.llm_config)}.")
        positive = (
            "memory_length",
            "n_retrieval_layers",
            "memory_num_heads",
            "memory_window",
            "chunk_size",
            "n_action_steps",
            "num_inference_steps",
            "repeated_diffusion_steps",
            "ensemble_horizon",
            "image_size",
            "perceptual_dim",
            "dit_depth",
            "num_train_timesteps",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")
        if self.memory_stride is None:
            self.memory_stride = self.call_stride
        if self.memory_burn_in is None:
            self.memory_burn_in = 0 if self.memory_type == "none" else self.memory_length
        if self.memory_burn_in_stride is None:
            self.memory_burn_in_stride = self.memory_stride
        for name in ("memory_stride", "memory_burn_in_stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"`{name}` must be >= 1, got {getattr(self, name)}.")
        if self.memory_burn_in < 0:
            raise ValueError(f"`memory_burn_in` must be >= 0, got {self.memory_burn_in}.")
        if self.memory_burn_in and self.memory_type == "none":
            raise ValueError(
                f"`memory_burn_in` ({self.memory_burn_in}) only fills the memory bank, and memory_type='none' "
                "has none: set --policy.memory_burn_in=0."
            )
        if self.memory_keep_first_frame and self.memory_type == "none":
            raise ValueError(
                "`memory_keep_first_frame` keeps an entry in the memory bank, and memory_type='none' has none: "
                "set --policy.memory_keep_first_frame=false."
            )
        if self.memory_entry_gradient and self.memory_type == "none":
            raise ValueError(
                "`memory_entry_gradient` trains through memory entries, and memory_type='none' has none: "
                "set --policy.memory_entry_gradient=false."
            )
        if self.memory_token_positions and self.memory_type == "none":
            raise ValueError(
                "`memory_token_positions` acts in the memory's retrieval, and memory_type='none' has none: "
                "set --policy.memory_token_positions=false."
            )
        if self.n_action_steps > self.chunk_size:
            raise ValueError(
                f"`n_action_steps` ({self.n_action_steps}) cannot exceed `chunk_size` ({self.chunk_size})."
            )
        if self.action_ensemble and self.ensemble_horizon > self.chunk_size:
            raise ValueError(
                f"`ensemble_horizon` ({self.ensemble_horizon}) cannot exceed `chunk_size` ({self.chunk_size})."
            )
        if self.tokenizer_max_length < 3:
            raise ValueError(
                f"`tokenizer_max_length` must leave room for BOS, a prompt and EOS, got {self.tokenizer_max_length}."
            )
        if not 0.0 <= self.cfg_dropout < 1.0:
            raise ValueError(f"`cfg_dropout` must be in [0, 1), got {self.cfg_dropout}.")
        if self.cfg_scale < 0.0:
            raise ValueError(f"`cfg_scale` must be >= 0, got {self.cfg_scale}.")
        if self.dit_hidden_size % self.dit_num_heads:
            raise ValueError(
                f"`dit_hidden_size` ({self.dit_hidden_size}) must be divisible by `dit_num_heads` "
                f"({self.dit_num_heads})."
            )
        for name, dim in (("perceptual_dim", self.perceptual_dim), ("llm hidden_size", self.cognitive_dim)):
            if dim % self.memory_num_heads or dim % 4:
                raise ValueError(
                    f"{name} ({dim}) must be divisible by 4 (timestep encoding) and by "
                    f"`memory_num_heads` ({self.memory_num_heads})."
                )

    def _apply_preset(self) -> None:
        preset = PRESETS[self.preset]
        if (
            self.llm_config is None
            and self.llm_name_or_path is not None
            and (self.llm_name_or_path != preset["llm_name_or_path"])
        ):
            # A user-chosen LM: its architecture comes from its own config.json (local dir or hub).
            from transformers import AutoConfig

            from .checkpoints import load_pretrained

            self.llm_config = load_pretrained(
                AutoConfig.from_pretrained, self.llm_name_or_path, "LLM config"
            ).to_dict()
        for name, value in preset.items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        if self.tokenizer_name_or_path is None:
            self.tokenizer_name_or_path = self.llm_name_or_path

    @classmethod
    def for_camera(
        cls, camera_key: str = OBS_IMAGE, action_dim: int = 7, image_size: int | None = None, **fields
    ) -> MemoryVLAConfig:
        """A config (``fields`` as for the constructor) whose policy reads the camera ``camera_key``, rendered
        at ``image_size`` px (default: the config's ``image_size``), and predicts ``action_dim``-D actions:
        the features ``make_policy`` sets from a dataset or env, for code that builds a policy itself."""
        config = cls(**fields)
        size = image_size or config.image_size
        config.input_features = {camera_key: PolicyFeature(FeatureType.VISUAL, (3, size, size))}
        config.output_features = {ACTION: PolicyFeature(FeatureType.ACTION, (action_dim,))}
        return config

    # Derived sizes -------------------------------------------------------------------------------------

    @property
    def call_stride(self) -> int:
        """Frames between two model calls at inference: every frame with the action ensemble, else every
        ``n_action_steps``; the default ``memory_stride``, so that a memory timestep counts model calls."""
        return 1 if self.action_ensemble else self.n_action_steps

    @property
    def cognitive_dim(self) -> int:
        """d_c: the LLM hidden size, i.e. the width of the cognitive token."""
        from transformers import AutoConfig

        return int(AutoConfig.for_model(**self.llm_config).hidden_size)

    @property
    def action_dim(self) -> int:
        if self.action_feature is None:
            raise ValueError("The policy has no 'action' output feature yet (set output_features).")
        return int(self.action_feature.shape[0])

    @property
    def camera_key(self) -> str:
        if self.image_key is not None:
            return self.image_key
        if not self.image_features:
            raise ValueError("MemoryVLA needs a camera image, but input_features has no VISUAL feature.")
        return next(iter(self.image_features))

    # History window ------------------------------------------------------------------------------------

    @property
    def window_offsets(self) -> list[int]:
        """Frame offsets of the window entries relative to the sample's frame, oldest first."""
        return [-(self.memory_window - 1 - k) * self.memory_stride for k in range(self.memory_window)]

    @property
    def burn_in_offsets(self) -> list[int]:
        """Frame offsets of the burn-in entries, oldest first, ending one burn-in stride before the window."""
        first = self.window_offsets[0]
        return [
            first - (self.memory_burn_in - k) * self.memory_burn_in_stride for k in range(self.memory_burn_in)
        ]

    @property
    def supervised_offsets(self) -> list[int]:
        return self.window_offsets if self.loss_frames == "all" else [0]

    @property
    def supervised_positions(self) -> list[int]:
        """Where the supervised frames sit in the window (indices into ``window_offsets``)."""
        return [self.window_offsets.index(o) for o in self.supervised_offsets]

    @property
    def observation_delta_indices(self) -> list[int]:
        return self.burn_in_offsets + self.window_offsets

    @property
    def action_delta_indices(self) -> list[int]:
        # One chunk per supervised frame; overlapping chunks share the loaded actions.
        return sorted({o + j for o in self.supervised_offsets for j in range(self.chunk_size)})

    @property
    def reward_delta_indices(self) -> None:
        return None

    # LeRobot hooks -------------------------------------------------------------------------------------

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> None:
        return None  # the paper trains with a constant learning rate

    def validate_features(self) -> None:
        if self.image_key is not None and self.image_key not in self.image_features:
            raise ValueError(
                f"`image_key` {self.image_key!r} is not a visual input feature; available: "
                f"{sorted(self.image_features)}."
            )
        camera = self.input_features[self.camera_key]
        if len(camera.shape) != 3 or camera.shape[0] != 3:
            raise ValueError(
                f"MemoryVLA needs an RGB image (3, H, W) at {self.camera_key!r}, got {camera.shape}."
            )
        if self.action_feature is None or len(self.action_feature.shape) != 1:
            shape = None if self.action_feature is None else self.action_feature.shape
            raise ValueError(f"MemoryVLA needs a 1-D 'action' output feature, got {shape}.")
        if self.gripper_index is not None and not 0 <= self.gripper_index < self.action_dim:
            raise ValueError(
                f"`gripper_index` {self.gripper_index} is outside the action vector of size {self.action_dim}."
            )
        if self.gripper_index is None and self.action_dim == 7:
            logging.warning(
                "7-D actions with `gripper_index` unset: the last dimension is normalised like the others and "
                "never binarised. For a 7-DoF arm (xyz, rotation, gripper) set --policy.gripper_index=6."
            )
        call_stride = self.call_stride
        if self.memory_stride != call_stride:
            calls = (
                "the action ensemble calls the model every frame"
                if self.action_ensemble
                else (
                    f"n_action_steps={self.n_action_steps} calls the model every {self.n_action_steps} frames"
                )
            )
            logging.warning(
                "memory_stride=%d (the frames between two memory entries in training) but %s: at inference a "
                "memory timestep then counts %d frames instead of %d, another unit than the model was "
                "trained with.",
                self.memory_stride,
                calls,
                call_stride,
                self.memory_stride,
            )


class ConfigSpec:
    """Base of a module's settings dataclass whose fields are named as the config fields they take, so that
    the list is written once: ``Spec.from_config(config)`` copies each of them from the config."""

    @classmethod
    def from_config(cls, config: MemoryVLAConfig):
        return cls(**{item.name: getattr(config, item.name) for item in fields(cls)})
